"""The measurements CSV reader is bounded: what it cannot read it refuses at once, with exit 2 and
the file (and line), through ``cell solve --measurements CSV --robot ROBOT``. And what it accepts
cannot make the solver spin: NaN never reaches it, and garbage within the bounds is solved (badly)
in seconds."""
from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cell.cli import main
from drivers.sim.world import make_world
from solver.calibrate import calibrate
from solver.fileio import MAX_INPUT_BYTES, MAX_LINE_CHARS
from solver.lm import levenberg_marquardt
from solver.measurements import MAX_COORDINATE_MM, Measurements, measurements_csv, read_measurements
from solver.robotfile import load_robot

REPO = Path(__file__).resolve().parents[1]
ROBOT = REPO / "plans" / "robots" / "irb2600.yaml"


@pytest.fixture(scope="module")
def readings() -> Measurements:
    return make_world(load_robot(ROBOT), seed=12).dataset(30, 12)[0]


@pytest.fixture()
def csv_path(readings: Measurements, tmp_path: Path) -> Path:
    path = tmp_path / "measurements.csv"
    path.write_text(measurements_csv(readings), encoding="utf-8")
    return path


def set_field(path: Path, line: int, column: str, value: str) -> None:
    lines = path.read_text(encoding="utf-8").splitlines()
    header = lines[0].split(",")
    cells = lines[line - 1].split(",")
    cells[header.index(column)] = value
    lines[line - 1] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def solve_refuses(capsys: pytest.CaptureFixture[str], csv: Path, head: str) -> str:
    """``cell solve --measurements csv --robot ROBOT`` exits 2 with one error line starting with
    ``head`` and writes nothing; returns that line."""
    out = csv.parent / "calibration.yaml"
    capsys.readouterr()
    assert main(["solve", "--measurements", str(csv), "--robot", str(ROBOT), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and errors[0].startswith("error: " + head), err
    assert not out.exists()
    return errors[0]


def test_byte_order_mark_is_accepted(readings: Measurements, csv_path: Path, tmp_path: Path) -> None:
    bom = tmp_path / "excel.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + csv_path.read_bytes())
    got = read_measurements(bom, load_robot(ROBOT))
    want = read_measurements(csv_path, load_robot(ROBOT))
    for key in ("pose", "smr", "q", "xyz"):
        assert np.array_equal(getattr(got, key), getattr(want, key))
    assert main(["solve", "--measurements", str(bom), "--robot", str(ROBOT), "--method", "sum",
                 "--out", str(tmp_path / "calibration.yaml")]) == 0


def test_pose_id_beyond_int64(csv_path: Path, capsys) -> None:
    set_field(csv_path, 4, "pose", str(2**63))
    msg = solve_refuses(capsys, csv_path, f"{csv_path}:4: pose: ")
    assert "64-bit" in msg


def test_pose_id_at_the_int64_limits_is_read(csv_path: Path) -> None:
    set_field(csv_path, 2, "pose", str(2**63 - 1))     # pose 1 has lines 2-4: give all of them the id
    set_field(csv_path, 3, "pose", str(2**63 - 1))
    set_field(csv_path, 4, "pose", str(2**63 - 1))
    set_field(csv_path, 5, "pose", str(-2**63))
    data = read_measurements(csv_path)
    assert data.pose.dtype == np.int64 and data.pose[0] == 2**63 - 1 and data.pose[3] == -2**63


def test_a_200k_character_field(csv_path: Path, capsys) -> None:
    set_field(csv_path, 6, "x", "1" * 200_000)
    msg = solve_refuses(capsys, csv_path, f"{csv_path}:6: ")
    assert f"{MAX_LINE_CHARS:,}" in msg


@pytest.mark.parametrize("value", ["1.7e308", "-2e6", "1e309"])
def test_absurd_coordinates(value: str, csv_path: Path, capsys) -> None:
    set_field(csv_path, 7, "x", value)
    started = time.perf_counter()
    msg = solve_refuses(capsys, csv_path, f"{csv_path}:7: x: ")
    assert time.perf_counter() - started < 10
    assert ("finite" if value == "1e309" else f"{MAX_COORDINATE_MM:g} mm") in msg


def test_absurd_joint_reading_without_a_robot(csv_path: Path) -> None:
    set_field(csv_path, 3, "q4", "3.6e5")
    with pytest.raises(Exception) as err:
        read_measurements(csv_path)
    assert str(err.value).startswith(f"{csv_path}:3: q4: ") and "deg" in str(err.value)


def test_one_smr_read_twice(csv_path: Path, capsys) -> None:
    lines = csv_path.read_text(encoding="utf-8").splitlines()
    first = lines[1].split(",")
    second = lines[2].split(",")
    for c in (lines[0].split(",").index(a) for a in "xyz"):
        second[c] = first[c]                           # SMR 2 of pose 1 where SMR 1 is
    lines[2] = ",".join(second)
    csv_path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    msg = solve_refuses(capsys, csv_path, f"{csv_path}:3: x: ")
    assert "SMR 2" in msg and "SMR 1 (line 2)" in msg


def test_three_smrs_on_one_line(csv_path: Path, capsys) -> None:
    for k, line in enumerate((5, 6, 7)):              # pose 2
        set_field(csv_path, line, "x", str(1000.0 + 100.0 * k))
        set_field(csv_path, line, "y", "200.0")
        set_field(csv_path, line, "z", "300.0")
    msg = solve_refuses(capsys, csv_path, f"{csv_path}:7: x: ")
    assert "one line" in msg


@pytest.mark.parametrize("row", [b"1,1,0\x00,0,0,0,0,0,1,2,3", b"1,1,\xff", b'1,1,"0,0'])
def test_nul_byte_not_utf8_or_broken_quotes(row: bytes, tmp_path: Path, capsys) -> None:
    path = tmp_path / "broken.csv"
    path.write_bytes(b"pose,smr,q1,q2,q3,q4,q5,q6,x,y,z\n" + row + b"\n")
    solve_refuses(capsys, path, f"{path}:2: ")


def test_a_directory(tmp_path: Path, capsys) -> None:
    folder = tmp_path / "measurements.csv"
    folder.mkdir()
    assert "directory" in solve_refuses(capsys, folder, f"{folder}: ")


def test_larger_than_the_limit(tmp_path: Path, capsys) -> None:
    path = tmp_path / "huge.csv"
    with open(path, "wb") as fh:                       # sparse: no 16 MiB written
        fh.truncate(MAX_INPUT_BYTES + 1)
    assert f"{MAX_INPUT_BYTES:,} bytes" in solve_refuses(capsys, path, f"{path}: ")


def _cell(*argv: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """The CLI in its own process, so a reader that blocks fails the test instead of hanging it."""
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "KINCELL_DEBUG")}
    return subprocess.run([sys.executable, "-m", "cell.cli", *argv], capture_output=True, text=True,
                          timeout=timeout, env=env)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs here")
def test_a_fifo_is_refused_not_waited_on(tmp_path: Path) -> None:
    fifo = tmp_path / "measurements.csv"
    os.mkfifo(fifo)
    run = _cell("solve", "--measurements", str(fifo), "--robot", str(ROBOT), "--out", str(tmp_path / "c.yaml"))
    assert run.returncode == 2, run.stderr
    assert re.search(rf"^error: {re.escape(str(fifo))}: .*FIFO", run.stderr, re.MULTILINE), run.stderr


@pytest.mark.skipif(not Path("/dev/zero").exists(), reason="no /dev/zero here")
def test_dev_zero_is_refused_not_read_forever(tmp_path: Path) -> None:
    run = _cell("solve", "--measurements", "/dev/zero", "--robot", str(ROBOT), "--out", str(tmp_path / "c.yaml"))
    assert run.returncode == 2, run.stderr
    assert re.search(r"^error: /dev/zero: .*character device", run.stderr, re.MULTILINE), run.stderr
    assert not (tmp_path / "c.yaml").exists()


# ------------------------------------------------------------------------ the solver's own bounds

def test_garbage_within_the_bounds_is_solved_in_seconds(readings: Measurements, tmp_path: Path, capsys) -> None:
    """Every coordinate random within +-MAX_COORDINATE_MM: nothing to calibrate, but the pipeline's
    loops are bounded (LM, IRLS, SQP): it ends, says it did not converge, and takes seconds."""
    rng = np.random.default_rng(0)
    garbage = Measurements(readings.pose, readings.smr, readings.q,
                           rng.uniform(-MAX_COORDINATE_MM, MAX_COORDINATE_MM, readings.xyz.shape))
    path = tmp_path / "measurements.csv"
    path.write_text(measurements_csv(garbage), encoding="utf-8")
    for extra in ([], ["--loss", "cauchy"]):
        started = time.perf_counter()
        assert main(["solve", "--measurements", str(path), "--robot", str(ROBOT), *extra,
                     "--out", str(tmp_path / "calibration.yaml")]) == 0
        assert time.perf_counter() - started < 60
        assert "converged=False" in capsys.readouterr().err


def test_calibrate_refuses_non_finite_readings(readings: Measurements) -> None:
    xyz = readings.xyz.copy()
    xyz[4, 1] = np.inf
    with pytest.raises(ValueError, match="NaN or infinite"):
        calibrate(load_robot(ROBOT), Measurements(readings.pose, readings.smr, readings.q, xyz), "sum")


def test_lm_refuses_non_finite_residuals() -> None:
    model = load_robot(ROBOT)

    def residuals(m, columns=None):
        return np.full(6, np.nan), np.ones((6, m.layout.size))[:, slice(None) if columns is None else columns]
    with pytest.raises(ValueError, match="not finite"):
        levenberg_marquardt(model, residuals, np.arange(3))


def test_lm_rejects_a_step_to_a_non_finite_jacobian() -> None:
    """A trial that lowers the cost but whose Jacobian is not finite is not taken: the fit keeps a
    finite Jacobian (the 1-sigmas are computed from it) and stops after a bounded number of tries."""
    model = load_robot(ROBOT)
    calls = []

    def residuals(m, columns=None):    # a function of the model, as every objective (LM may ask twice)
        calls.append(1)
        if np.array_equal(m.parameter_vector(), model.parameter_vector()):
            return np.ones(6), np.eye(6, m.layout.size)[:, slice(None) if columns is None else columns]
        return np.full(6, 0.5), np.full((6, m.layout.size), np.nan)[:, slice(None) if columns is None else columns]
    result = levenberg_marquardt(model, residuals, np.arange(6))
    assert np.isfinite(result.jacobian).all() and np.array_equal(result.residuals, np.ones(6))
    assert len(calls) <= 100
