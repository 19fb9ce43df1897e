"""The measurements CSV is read column by column when every row is good, and row by row when one
is not (``solver.measurements``): the two readings must agree on every file. The column reading
accepts a file only if the row reading would (else a bad reading reaches the solver), and what
it accepts it reads to the same bits; a bad file gets the row reading's message and line."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.sim.world import make_world
from solver.errors import InputError
from solver.measurements import (Measurements, _checked_rows, _columns, _rows_of, measurements_csv, pose_groups,
                                 read_measurements)
from solver.robotfile import load_robot

REPO = Path(__file__).resolve().parents[1]
ROBOT = load_robot(REPO / "plans" / "robots" / "irb2600.yaml")


@pytest.fixture(scope="module")
def readings() -> Measurements:
    return make_world(ROBOT, seed=3).dataset(8, 3)[0]


def _both(path: Path, robot=ROBOT, limits: bool = True):
    """Both readings of ``path``'s rows: (column result or None, row result or its InputError)."""
    rows = _rows_of(path, robot if limits else None)
    columns = _columns(rows)
    try:
        return columns, _checked_rows(rows)
    except InputError as err:
        return columns, err


def _rows(readings: Measurements, tmp_path: Path, recorded: bool) -> tuple[Path, list[str]]:
    assert readings.approach_recorded                  # simulated: the approach is known
    data = readings if recorded else Measurements(readings.pose, readings.smr, readings.q, readings.xyz)
    path = tmp_path / "measurements.csv"
    text = measurements_csv(data)
    path.write_text(text)
    return path, text.splitlines()


@pytest.mark.parametrize("recorded", [False, True], ids=["inferred approach", "recorded approach"])
def test_a_good_file_reads_the_same_both_ways(readings: Measurements, tmp_path: Path, recorded: bool) -> None:
    path, _ = _rows(readings, tmp_path, recorded)
    columns, checked = _both(path)
    assert columns is not None and not isinstance(checked, InputError)
    for a, b in zip(columns, checked):
        assert (a is None and b is None) or (a.dtype == b.dtype and np.array_equal(a, b))
    read = read_measurements(path, ROBOT)
    assert read.approach_recorded is recorded
    assert np.abs(read.xyz - readings.xyz).max() < 1e-6 and np.array_equal(read.pose, readings.pose)


# (line index of the data row to change, column, new text): each breaks one check of the row reading;
# a joint's new text goes on every row of the pose (the row given is its first), so only that check fails
BREAKS = {
    "not a number": (2, "x", "12,5mm"),
    "not finite": (1, "y", "nan"),
    "infinite joint": (4, "q2", "-inf"),
    "beyond any coordinate": (4, "z", "2e6"),
    "beyond any joint": (1, "q1", "20000"),
    "outside the limits": (4, "q3", "179"),
    "not a whole pose id": (1, "pose", "1.0"),
    "pose id beyond int64": (2, "pose", str(2**63)),
    "SMR that does not exist": (3, "smr", "4"),
    "SMR zero": (3, "smr", "0"),
    "one SMR twice": (2, "smr", None),            # the SMR of the row before
    "a pose's joints differ": (2, "q4", None),     # nudged by 1e-6 deg
    "a pose's approach differs": (2, "from_q1", None),
}


@pytest.mark.parametrize("case", list(BREAKS))
def test_a_bad_file_is_refused_both_ways_with_the_row_readings_message(readings: Measurements, tmp_path: Path,
                                                                      case: str) -> None:
    path, lines = _rows(readings, tmp_path, recorded=True)
    header = lines[0].split(",")
    index, column, text = BREAKS[case]
    at = header.index(column)
    row = lines[index].split(",")
    if case == "one SMR twice":
        row[at] = lines[index - 1].split(",")[at]
        assert lines[index - 1].split(",")[0] == row[0]          # the same pose
    elif text is None:
        row[at] = repr(float(row[at]) + 1e-6)
    else:
        row[at] = text
    lines[index] = ",".join(row)
    if column.startswith(("q", "from_q")) and text is not None:     # a joint: on every row of the pose
        for k, other in enumerate(lines[1:], 1):
            cells = other.split(",")
            if cells[0] == row[0]:
                cells[at] = text
                lines[k] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    columns, checked = _both(path)
    assert columns is None, f"{case}: the column reading accepted a file the row reading refuses"
    assert isinstance(checked, InputError), checked
    with pytest.raises(InputError) as err:
        read_measurements(path, ROBOT)
    assert str(err.value) == str(checked) and f":{index + 1}:" in str(err.value)


def test_without_a_robot_a_joint_beyond_any_reading_is_refused_both_ways(readings: Measurements,
                                                                        tmp_path: Path) -> None:
    path, lines = _rows(readings, tmp_path, recorded=False)
    lines[1:4] = [",".join(["1", line.split(",", 2)[1], "20000", *line.split(",")[3:]]) for line in lines[1:4]]
    path.write_text("\n".join(lines) + "\n")
    columns, checked = _both(path, limits=False)
    assert columns is None and isinstance(checked, InputError) and "beyond any real reading" in str(checked)


@pytest.mark.parametrize("pose", [
    np.repeat(np.arange(50), 3),                                 # a campaign's order: the scan
    np.array([7, 7, 9, 12, 12, 12, 40]),
    np.array([-2**63, -2**63, 0, 2**63 - 1]),                    # the int64 extremes, in order
    np.array([5]),
    np.array([3, 1, 3, 2, 1, 9, 0]),                             # out of order: np.unique's sort
    np.array([1, 1, 0, 0]),
    np.array([], dtype=np.int64),
])
def test_pose_groups_are_numpy_uniques(pose: np.ndarray) -> None:
    """``pose_groups`` skips the sort for readings in pose order and must give np.unique's first
    rows and inverse, dtype included, in every order (the fit's per-pose kinematics index by them)."""
    _, first, inverse = np.unique(pose, return_index=True, return_inverse=True)
    got_first, got_inverse = pose_groups(pose)
    assert np.array_equal(got_first, first) and np.array_equal(got_inverse, inverse.reshape(-1))
    assert got_first.dtype == first.dtype and got_inverse.dtype == inverse.dtype


def test_readings_out_of_pose_order_group_as_in_order(readings: Measurements) -> None:
    """The same readings shuffled give each pose the same joints and approach, and each reading
    its own pose's row."""
    order = np.random.default_rng(4).permutation(len(readings))
    shuffled = readings.select(order)
    q, row = readings.joints_by_pose()
    q_s, row_s = shuffled.joints_by_pose()
    assert np.array_equal(q, q_s) and np.array_equal(q_s[row_s], shuffled.q)
    assert np.array_equal(readings.approach_by_pose(), shuffled.approach_by_pose())
    assert np.array_equal(q[row], readings.q)


def test_readings_are_a_grid_only_with_every_smr_at_every_pose_in_order(readings: Measurements) -> None:
    """``Measurements.on_grid``, what lets registration and the sum fit read SMR k as every K-th
    row: a simulated campaign is one; shuffled, less one reading, SMRs swapped at a pose or
    counted with another K it is not."""
    k = ROBOT.n_smrs
    assert readings.on_grid(k)
    assert not readings.on_grid(k - 1) and not readings.on_grid(k + 1)
    assert not readings.select(np.random.default_rng(5).permutation(len(readings))).on_grid(k)
    assert not readings.select(np.arange(1, len(readings))).on_grid(k)
    swapped = np.arange(len(readings))
    swapped[[0, 1]] = swapped[[1, 0]]
    assert not readings.select(swapped).on_grid(k)
    assert readings.of_poses(readings.pose_ids()[2:5]).on_grid(k)
