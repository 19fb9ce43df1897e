"""Where each configuration was approached from is data with a provenance
(``Measurements.approach_recorded``): recorded (the CSV's from_q columns, a campaign's record, a
simulation) or inferred from the row order (a CSV without from_q, the UR5 data set's layout).
The provenance survives selection and a round trip through measurements.csv."""
from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cell.campaign import measurements_of
from cell.record import messages as msg
from support import REPO
from drivers.sim.world import make_world
from solver.measurements import (Measurements, in_order_approach, measurements_csv, read_deviation_csv,
                                 read_measurements)
from solver.robotfile import load_robot

UR5 = REPO / "plans" / "robots" / "ur5.yaml"


@pytest.fixture(scope="module")
def recorded() -> Measurements:
    """A simulated campaign: measured in order, so its recorded approach is the row order's."""
    data, _ = make_world(load_robot(UR5), seed=3).dataset(6, 0)
    return data


def test_a_recorded_approach_reads_back_recorded_even_where_it_is_the_row_order(recorded: Measurements,
                                                                                 tmp_path: Path) -> None:
    assert recorded.approach_recorded
    assert np.array_equal(recorded.approach, in_order_approach(recorded.pose, recorded.q))
    text = measurements_csv(recorded)
    assert text.splitlines()[0].split(",")[-6:] == [f"from_q{i}" for i in range(1, 7)]
    (tmp_path / "m.csv").write_text(text)
    back = read_measurements(tmp_path / "m.csv")
    assert back.approach_recorded
    np.testing.assert_allclose(back.approach, recorded.approach, atol=1e-12)


def test_an_inferred_approach_keeps_the_plain_layout_and_old_files_read_as_before(recorded: Measurements,
                                                                                  tmp_path: Path) -> None:
    inferred = Measurements(recorded.pose, recorded.smr, recorded.q, recorded.xyz)
    assert not inferred.approach_recorded
    text = measurements_csv(inferred)
    assert text.splitlines()[0] == "pose,smr,q1,q2,q3,q4,q5,q6,x,y,z"
    (tmp_path / "plain.csv").write_text(text)
    back = read_measurements(tmp_path / "plain.csv")
    assert not back.approach_recorded
    np.testing.assert_allclose(back.approach, in_order_approach(back.pose, back.q), atol=0)


def test_selecting_readings_keeps_the_provenance(recorded: Measurements) -> None:
    inferred = Measurements(recorded.pose, recorded.smr, recorded.q, recorded.xyz)
    some = recorded.pose_ids()[::2]
    for data, flag in ((recorded, True), (inferred, False)):
        for part in (data.select(data.smr == 0), data.of_poses(some), data.of_smrs([1, 2]),
                     replace(data, xyz=data.xyz + 1.0)):
            assert part.approach_recorded is flag
    # an approach given with its provenance said: inferred, although given (an older record)
    assert not Measurements(recorded.pose, recorded.smr, recorded.q, recorded.xyz, recorded.approach,
                            approach_recorded=False).approach_recorded


def test_the_deviation_layout_has_no_approach(tmp_path: Path) -> None:
    path = tmp_path / "grid.csv"
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step_order", "x_t", "y_t", "z_t", "x_dif", "y_dif", "z_dif", *[f"joint_{i}" for i in range(1, 7)]])
        w.writerow([0, 100, 0, 0, 0.1, 0, 0, 0, -90, 90, 0, 90, 0])
        w.writerow([2, 0, 100, 0, 0, 0.1, 0, 10, -90, 90, 0, 90, 0])
    data = read_deviation_csv(path)
    assert not data.approach_recorded
    assert np.degrees(data.approach[1, 0]) == pytest.approx(0.0)      # the row before's, a guess


def _reading(pose: int, smr: int, t: int, approach: list[float] | None) -> msg.MeasurementMessage:
    return msg.MeasurementMessage(campaign="c", pose=pose, smr=smr, attempt=0, joints_deg=[float(pose)] * 6,
                                  xyz_mm=[100.0 * smr, 10.0 * pose, 0.0], sigma_mm=0.01, predicted_mm=[0.0] * 3,
                                  prediction_error_mm=0.0, search_radius_mm=1.0, duration_s=1.0, timestamp_ns=t,
                                  approach_deg=approach)


def test_a_campaign_record_is_recorded_unless_a_pose_has_no_recorded_approach() -> None:
    """Readings with ``approach_deg`` (what the sequencer read where the arm stood): recorded. A
    pose whose earliest reading predates the field (an older record) has only the row order's
    guess, and so has the whole data set."""
    new = [_reading(1, 1, 1, [0.0] * 6), _reading(1, 2, 2, [0.0] * 6), _reading(2, 1, 3, [1.0] * 6)]
    data = measurements_of(new)
    assert data.approach_recorded and np.degrees(data.approach[2]).tolist() == [1.0] * 6
    old_then_resumed = [_reading(1, 1, 1, None), _reading(1, 2, 5, [7.0] * 6), _reading(2, 1, 6, [1.0] * 6)]
    assert not measurements_of(old_then_resumed).approach_recorded
