"""The ``cell`` command line, run for real: ``cell.cli.main`` in-process (and once as
``python -m cell.cli``) on data sets that ``cell simulate`` writes. No mocks.

Bad input must exit 2 with one ``error:`` line naming file, line and field, and must leave every
file it could have written exactly as it was. Good input must write what docs/design.md promises:
calibration.yaml, predictions, and the Table-3 comparison.
"""
from __future__ import annotations

import csv
import io
import math
import os
import re
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
import yaml

from cell.cli import main
from solver.calibrate import MinimaxReport, calibrate
from solver.kinematics import point_positions
from solver.measurements import read_measurements
from solver.robotfile import load_robot
from solver.result import FORMAT, load_calibrated_model, write_result

REPO = Path(__file__).resolve().parents[1]
ROBOT = REPO / "plans" / "robots" / "irb2600.yaml"
N_POSES = 48
HOLDOUT = 8
DATA_FILES = ("measurements.csv", "robot.yaml", "truth.yaml")


# ------------------------------------------------------------------------------------ helpers

def run(*argv: object) -> int:
    return main([str(a) for a in argv])


def copy_data(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for name in DATA_FILES:
        shutil.copy2(src / name, dst / name)
    return dst


def read_rows(path: Path) -> list[list[str]]:
    """CSV rows; rows[k - 1] is file line k (no quoted newlines in these files)."""
    return list(csv.reader(io.StringIO(path.read_text(encoding="utf-8"))))


def write_rows(path: Path, rows: list[list[str]]) -> None:
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerows(rows)
    path.write_text(out.getvalue(), encoding="utf-8")


def set_cell(path: Path, line: int, column: str, value: str) -> None:
    rows = read_rows(path)
    rows[line - 1][rows[0].index(column)] = value
    write_rows(path, rows)


def line_of(text: str, fragment: str) -> int:
    """1-based line of the only line of ``text`` containing ``fragment``."""
    hits = [i + 1 for i, line in enumerate(text.splitlines()) if fragment in line]
    assert len(hits) == 1, (fragment, hits)
    return hits[0]


def files_under(*roots: Path) -> dict[Path, bytes]:
    """Every file (hidden ones too, e.g. a left-over temporary) with its bytes."""
    return {p: p.read_bytes() for root in roots for p in sorted(root.rglob("*")) if p.is_file()}


def where(path: Path, line: int | str | None = None, field: str | None = None) -> str:
    """Regex for the ``file:line: field: `` head of an error (``line`` may be a regex); a YAML
    file's errors also name the column (``file:line:column:``)."""
    head = re.escape(str(path))
    if line is not None:
        head += rf":(?:{line})(?::\d+)?"
    head += ": "
    if field is not None:
        head += re.escape(field) + ": "
    return head


def expect_bad_input(capsys: pytest.CaptureFixture[str], argv: list[object], at: str,
                     roots: list[Path], *, never: list[Path] = ()) -> str:
    """Run ``cell argv``: exit 2, a single-line ``error: <at>...`` on stderr, nothing written
    under ``roots`` (no new file, no changed byte), none of ``never`` created. Returns the line."""
    capsys.readouterr()
    before = files_under(*roots)
    code = run(*argv)
    out, err = capsys.readouterr()
    assert code == 2, err
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1, err
    assert re.match("error: " + at, errors[0]), errors[0]
    assert files_under(*roots) == before
    for path in never:
        assert not path.exists()
    assert out == ""
    return errors[0]


# ----------------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small simulated campaign (``cell simulate``): measurements.csv, robot.yaml, truth.yaml."""
    out = tmp_path_factory.mktemp("sim")
    assert run("simulate", ROBOT, "--out", out, "--poses", N_POSES, "--seed", 7) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(DATA_FILES)
    return out


@pytest.fixture(scope="module")
def solved(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """``cell solve DIR --method M --holdout 8`` for sum and minimax, each in its own copy."""
    out = {}
    for method in ("sum", "minimax"):
        folder = copy_data(dataset, tmp_path_factory.mktemp(f"solve-{method}"))
        assert run("solve", folder, "--method", method, "--holdout", HOLDOUT) == 0
        out[method] = folder
    return out


@pytest.fixture()
def campaign(dataset: Path, tmp_path: Path) -> Path:
    """A private copy of the data set to spoil."""
    return copy_data(dataset, tmp_path / "campaign")


@pytest.fixture()
def prior(campaign: Path, solved: dict[str, Path]) -> bytes:
    """The campaign already holds a calibration.yaml from an earlier solve; returns its bytes."""
    shutil.copy2(solved["minimax"] / "calibration.yaml", campaign / "calibration.yaml")
    return (campaign / "calibration.yaml").read_bytes()


# ------------------------------------------------------------------- bad measurements CSV (2)

def test_missing_column(campaign: Path, capsys: pytest.CaptureFixture[str]) -> None:
    csv_path = campaign / "measurements.csv"
    rows = read_rows(csv_path)
    z = rows[0].index("z")
    write_rows(csv_path, [row[:z] + row[z + 1:] for row in rows])     # drop z
    assert "z" not in read_rows(csv_path)[0]
    msg = expect_bad_input(capsys, ["solve", campaign], where(csv_path, 1, "z"), [campaign],
                           never=[campaign / "calibration.yaml"])
    assert "missing column 'z'" in msg


def test_nan_in_a_reading(campaign: Path, prior: bytes, capsys: pytest.CaptureFixture[str]) -> None:
    csv_path = campaign / "measurements.csv"
    set_cell(csv_path, 7, "x", "nan")
    msg = expect_bad_input(capsys, ["solve", campaign, "--method", "sum"], where(csv_path, 7, "x"),
                           [campaign])
    assert "finite" in msg
    assert (campaign / "calibration.yaml").read_bytes() == prior


def test_non_numeric_joint_value(campaign: Path, capsys: pytest.CaptureFixture[str]) -> None:
    csv_path = campaign / "measurements.csv"
    set_cell(csv_path, 4, "q3", "12.5deg")
    msg = expect_bad_input(capsys, ["solve", campaign], where(csv_path, 4, "q3"), [campaign],
                           never=[campaign / "calibration.yaml"])
    assert "'12.5deg'" in msg


def test_joint_outside_its_limits(campaign: Path, prior: bytes, capsys: pytest.CaptureFixture[str]) -> None:
    csv_path = campaign / "measurements.csv"
    set_cell(csv_path, 9, "q2", "170")        # IRB 2600 axis 2: [-95, 155] deg
    msg = expect_bad_input(capsys, ["solve", campaign], where(csv_path, 9, "q2"), [campaign])
    assert "170" in msg and "[-95, 155]" in msg
    assert (campaign / "calibration.yaml").read_bytes() == prior


def test_duplicated_pose_smr_row(campaign: Path, capsys: pytest.CaptureFixture[str]) -> None:
    csv_path = campaign / "measurements.csv"
    rows = read_rows(csv_path)
    assert rows[1][:2] == ["1", "1"] and rows[3][:2] == ["1", "3"]
    rows.insert(4, list(rows[1]))             # line 5 repeats pose 1 SMR 1 of line 2
    write_rows(csv_path, rows)
    msg = expect_bad_input(capsys, ["solve", campaign], where(csv_path, 5, "smr"), [campaign],
                           never=[campaign / "calibration.yaml"])
    assert "pose 1 SMR 1" in msg and "line 2" in msg


def test_smr_index_4(campaign: Path, prior: bytes, capsys: pytest.CaptureFixture[str]) -> None:
    csv_path = campaign / "measurements.csv"
    set_cell(csv_path, 7, "smr", "4")
    msg = expect_bad_input(capsys, ["solve", campaign], where(csv_path, 7, "smr"), [campaign])
    assert "SMR 4" in msg
    assert (campaign / "calibration.yaml").read_bytes() == prior


# ------------------------------------------------------------------------ bad robot file (2)

def spoil_robot(campaign: Path, old: str, new: str) -> tuple[Path, str]:
    """The plan's robot file with ``old`` replaced by ``new``, written next to the readings."""
    text = ROBOT.read_text(encoding="utf-8")
    assert text.count(old) == 1
    path = campaign / "spoilt.yaml"
    path.write_text(text.replace(old, new), encoding="utf-8")
    return path, path.read_text(encoding="utf-8")


def solve_with(campaign: Path, robot: Path) -> list[object]:
    return ["solve", "--measurements", campaign / "measurements.csv", "--robot", robot]


def test_unknown_convention(campaign: Path, capsys: pytest.CaptureFixture[str]) -> None:
    robot, text = spoil_robot(campaign, "convention: dh", "convention: foo")
    msg = expect_bad_input(capsys, solve_with(campaign, robot),
                           where(robot, line_of(text, "convention: foo"), "convention"), [campaign],
                           never=[campaign / "calibration.yaml"])
    assert "'foo'" in msg and "dh" in msg and "mdh" in msg


def test_robot_file_that_is_not_yaml(campaign: Path, prior: bytes, capsys: pytest.CaptureFixture[str]) -> None:
    robot = campaign / "broken.yaml"
    robot.write_text("joints: [1, 2\n", encoding="utf-8")
    msg = expect_bad_input(capsys, solve_with(campaign, robot), where(robot, r"[12]"), [campaign])
    assert "not valid YAML" in msg
    assert (campaign / "calibration.yaml").read_bytes() == prior


def test_robot_joint_without_d(campaign: Path, capsys: pytest.CaptureFixture[str]) -> None:
    robot, text = spoil_robot(campaign, "{a: 150, d: 0,   theta: 0,   alpha: -90, limits: [-180, 75]}",
                              "{a: 150, theta: 0,   alpha: -90, limits: [-180, 75]}")
    msg = expect_bad_input(capsys, solve_with(campaign, robot),
                           where(robot, line_of(text, "limits: [-180, 75]"), "joints.3.d"), [campaign],
                           never=[campaign / "calibration.yaml"])
    assert msg.endswith("missing")


def test_robot_value_that_is_not_a_number(campaign: Path, prior: bytes,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    robot, text = spoil_robot(campaign, "{a: 900, d: 0", "{a: 9OO, d: 0")   # letter O for zero
    msg = expect_bad_input(capsys, solve_with(campaign, robot),
                           where(robot, line_of(text, "a: 9OO"), "joints.2.a"), [campaign])
    assert "number" in msg and "'9OO'" in msg
    assert (campaign / "calibration.yaml").read_bytes() == prior


def test_robot_base_that_is_not_rigid(campaign: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = "base: {matrix: [[1, 0, 0, 2500], [0, 1.1, 0, 0], [0, 0, 1, -1400], [0, 0, 0, 1]]}\n"
    text = ROBOT.read_text(encoding="utf-8") + base
    robot = campaign / "sheared.yaml"
    robot.write_text(text, encoding="utf-8")
    msg = expect_bad_input(capsys, solve_with(campaign, robot),
                           where(robot, line_of(text, "base: {matrix:"), "base.matrix"), [campaign],
                           never=[campaign / "calibration.yaml"])
    assert "rigid" in msg


# ------------------------------------------------------------------- predict, files, holdout

def test_predict_on_a_file_that_is_not_a_calibration(campaign: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    out = campaign / "predicted.csv"
    out.write_text("an earlier prediction\n", encoding="utf-8")
    robot = campaign / "robot.yaml"
    msg = expect_bad_input(capsys, ["predict", robot, "--measurements", campaign / "measurements.csv",
                                    "--out", out], where(robot, r"\d+", "format"), [campaign])
    assert "not a calibration result" in msg and FORMAT in msg
    assert out.read_text(encoding="utf-8") == "an earlier prediction\n"


def test_predict_on_bad_readings_keeps_the_output(campaign: Path, solved: dict[str, Path],
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = campaign / "predicted.csv"
    out.write_text("an earlier prediction\n", encoding="utf-8")
    csv_path = campaign / "measurements.csv"
    set_cell(csv_path, 3, "q5", "-150")       # axis 5: [-120, 120] deg
    expect_bad_input(capsys, ["predict", solved["minimax"] / "calibration.yaml", "--measurements", csv_path,
                              "--out", out], where(csv_path, 3, "q5"), [campaign])
    assert out.read_text(encoding="utf-8") == "an earlier prediction\n"


@pytest.mark.parametrize("case", ["csv", "robot", "dir-without-csv", "no-dir", "calibration"])
def test_missing_file(case: str, campaign: Path, capsys: pytest.CaptureFixture[str]) -> None:
    csv_path, robot = campaign / "measurements.csv", campaign / "robot.yaml"
    if case == "csv":
        gone = campaign / "elsewhere.csv"
        argv: list[object] = ["solve", "--measurements", gone, "--robot", robot]
    elif case == "robot":
        gone = campaign / "irb2600.yaml"
        argv = ["solve", "--measurements", csv_path, "--robot", gone]
    elif case == "dir-without-csv":
        csv_path.unlink()
        gone, argv = csv_path, ["solve", campaign]
    elif case == "no-dir":
        gone = campaign / "no-such-campaign"
        argv = ["compare", gone]
    else:
        gone = campaign / "calibration.yaml"
        argv = ["predict", gone, "--measurements", csv_path]
    msg = expect_bad_input(capsys, argv, where(gone), [campaign], never=[campaign / "calibration.yaml"])
    assert "no such" in msg


@pytest.mark.parametrize("holdout", [N_POSES, 100, -1])
def test_holdout_out_of_range(holdout: int, campaign: Path, prior: bytes,
                              capsys: pytest.CaptureFixture[str]) -> None:
    csv_path = campaign / "measurements.csv"
    msg = expect_bad_input(capsys, ["solve", campaign, "--holdout", holdout], where(csv_path), [campaign])
    assert f"--holdout {holdout}" in msg and f"{N_POSES} poses" in msg
    assert (campaign / "calibration.yaml").read_bytes() == prior


def test_compare_holdout_out_of_range_keeps_the_table(campaign: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "table"
    out.mkdir()
    (out / "compare.csv").write_text("earlier\n", encoding="utf-8")
    expect_bad_input(capsys, ["compare", campaign, "--holdout", N_POSES + 1, "--out", out],
                     where(campaign / "measurements.csv"), [campaign, out])
    assert sorted(p.name for p in out.iterdir()) == ["compare.csv"]


def test_unknown_method_is_a_usage_error(campaign: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        run("solve", campaign, "--method", "best")
    assert exc.value.code == 2
    assert "best" in capsys.readouterr().err
    assert not (campaign / "calibration.yaml").exists()


# ------------------------------------------------------------------------------ solve (0)

@pytest.mark.parametrize("method", ["sum", "minimax"])
def test_solve_writes_calibration_yaml(method: str, solved: dict[str, Path], dataset: Path) -> None:
    path = solved[method] / "calibration.yaml"
    doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    assert doc["format"] == FORMAT == "kincell.calibration/1"
    assert doc["method"] == method

    # the calibrated robot re-loads, carries a base, and moved off nominal where identified
    model = load_calibrated_model(path)
    nominal = load_robot(dataset / "robot.yaml")
    assert model.base_given and not nominal.base_given
    identified = doc["identified"]
    assert isinstance(identified, list) and len(identified) > 20
    assert set(identified) <= set(model.parameter_names())
    moved = []
    for i in range(model.n_joints):
        for key in ("a", "d", "theta", "alpha", "beta"):
            name = f"j{i + 1}.{key}"
            if key == "beta" and not nominal.has_beta[i]:
                continue
            delta = model.joint_value(i, key) - nominal.joint_value(i, key)
            if name in identified:
                moved.append(abs(delta))
            else:                                 # held at nominal, exactly
                assert abs(delta) < 1e-12, name
    assert len(moved) > 10 and max(moved) > 0.05  # mm or rad; true errors ~0.5 mm / 0.05 deg
    assert np.allclose(model.limits, nominal.limits, atol=1e-12)

    std = doc["std"]
    assert list(std) == identified
    assert all(isinstance(v, float) and math.isfinite(v) and v > 0 for v in std.values())

    metrics = doc["metrics"]
    assert set(metrics) == {"nominal", "calibrated", "validation"}
    for name in ("nominal", "calibrated"):
        assert metrics[name]["n_poses"] == N_POSES - HOLDOUT
    assert metrics["validation"]["n_poses"] == HOLDOUT
    assert len(doc["holdout_poses"]) == HOLDOUT
    for block in metrics.values():
        assert len(block["F_mm2"]) == 3
        for key in ("rmse_mm", "max_mm", "rmse_phi_mm", "orient_rms_rad", "orient_max_rad"):
            assert math.isfinite(block[key]) and block[key] >= 0
        assert block["rmse_phi_mm"] == pytest.approx(math.sqrt(max(block["F_mm2"]) / block["n_poses"]))
    nominal_rmse, calibrated_rmse = metrics["nominal"]["rmse_mm"], metrics["calibrated"]["rmse_mm"]
    assert nominal_rmse > 0.5                      # the robot file is mm off the real arm
    assert calibrated_rmse < nominal_rmse / 20 and calibrated_rmse < 0.1
    assert metrics["validation"]["rmse_mm"] < 0.1  # and it holds on poses it never saw

    solver = doc["solver"]
    assert isinstance(solver["iterations"], int) and solver["iterations"] >= 1
    assert math.isfinite(solver["time_s"]) and solver["time_s"] > 0
    assert solver["converged"] is True
    if method == "minimax":
        active = solver["active_set"]
        assert active and set(active) <= {1, 2, 3}
        assert math.isfinite(solver["kkt_residual"]) and 0 <= solver["kkt_residual"] < 1e-6
    else:
        assert "active_set" not in solver


def test_minimax_lowers_the_worst_smr(solved: dict[str, Path]) -> None:
    def worst(method: str) -> float:
        doc = yaml.safe_load((solved[method] / "calibration.yaml").read_text(encoding="utf-8"))
        return max(doc["metrics"]["calibrated"]["F_mm2"])
    assert worst("minimax") <= worst("sum") * (1 + 1e-9)


def test_solve_with_explicit_files_and_out(dataset: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "results" / "minimax-pd.yaml"
    assert run("solve", "--measurements", dataset / "measurements.csv", "--robot", dataset / "robot.yaml",
               "--qp", "primal-dual", "--out", out) == 0
    assert str(out) in capsys.readouterr().err
    doc = yaml.safe_load(out.read_text(encoding="utf-8"))
    assert doc["method"] == "minimax" and doc["solver"]["qp_solver"] == "primal-dual"
    assert set(doc["metrics"]) == {"nominal", "calibrated"}        # nothing held out
    assert doc["metrics"]["calibrated"]["n_poses"] == N_POSES
    assert not (dataset / "calibration.yaml").exists()            # --out, not next to the data


def test_solve_writes_a_urdf_that_reproduces_the_calibration(dataset: Path, tmp_path: Path) -> None:
    import pinocchio as pin
    out, urdf = tmp_path / "calibration.yaml", tmp_path / "robot.urdf"
    assert run("solve", dataset, "--method", "sum", "--out", out, "--urdf", urdf) == 0
    model = load_calibrated_model(out)
    data = read_measurements(dataset / "measurements.csv", model)
    pm = pin.buildModelFromXML(urdf.read_text(encoding="utf-8"))
    pdata = pm.createData()
    frames = [pm.getFrameId(f"smr{k + 1}", pin.FrameType.BODY) for k in range(3)]
    q_pose, rows = data.joints_by_pose()
    got = np.empty((len(q_pose), 3, 3))
    for m, q in enumerate(q_pose):
        pin.framesForwardKinematics(pm, pdata, q)
        got[m] = [pdata.oMf[f].translation * 1000.0 for f in frames]
    expected = point_positions(model, data.q, data.smr)
    assert np.abs(got[rows, data.smr] - expected).max() < 1e-6


def test_solve_refuses_fewer_coordinates_than_parameters(campaign: Path, capsys) -> None:
    # One pose left to fit: 9 coordinates for 40 parameters is bad input, not a "result".
    assert run("solve", campaign, "--holdout", N_POSES - 1) == 2
    err = capsys.readouterr().err
    assert "measurements.csv" in err and "too few" in err
    assert not (campaign / "calibration.yaml").exists()


def test_calibration_yaml_takes_numpy_scalars(dataset: Path, tmp_path: Path) -> None:
    robot = load_robot(dataset / "robot.yaml")
    result = calibrate(robot, read_measurements(dataset / "measurements.csv", robot), "sum")
    minimax = MinimaxReport(sqp_iterations=1, qp_solver="osqp", qp_iterations=1, active_set=[1], lam=[1.0],
                            kkt_residual=0.0, distance_constraints=[])
    minimax = minimax.model_copy(update={"kkt_residual": np.float32(0.25), "active_set": np.array([1, 3])})
    odd = replace(result, solver=result.solver.model_copy(update={
        "iterations": np.int64(3), "converged": np.bool_(False), "time_s": np.float64(0.5), "minimax": minimax}))
    write_result(odd, tmp_path / "calibration.yaml")
    solver = yaml.safe_load((tmp_path / "calibration.yaml").read_text(encoding="utf-8"))["solver"]
    assert solver["iterations"] == 3 and solver["converged"] is False and solver["time_s"] == 0.5
    assert solver["kkt_residual"] == 0.25 and solver["active_set"] == [1, 3]


# ---------------------------------------------------------------------------- predict (0)

def predicted_xyz(path: Path) -> tuple[list[list[str]], np.ndarray]:
    rows = read_rows(path)
    at = rows[0].index("x")
    return rows, np.array([[float(v) for v in row[at:at + 3]] for row in rows[1:]])


def test_predict_writes_the_models_positions(solved: dict[str, Path], dataset: Path, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    calibration = solved["minimax"] / "calibration.yaml"
    csv_path = dataset / "measurements.csv"
    out = tmp_path / "predicted.csv"
    assert run("predict", calibration, "--measurements", csv_path, "--out", out) == 0
    captured = capsys.readouterr()
    assert captured.out == "" and str(out) in captured.err

    rows, xyz = predicted_xyz(out)
    given = read_rows(csv_path)
    assert given[0] == ["pose", "smr", "q1", "q2", "q3", "q4", "q5", "q6", "x", "y", "z",
                        *[f"from_q{i}" for i in range(1, 7)]]     # a simulation records its approach
    assert rows[0] == given[0] + ["sigma_mm"]          # a reading's 1-sigma about the prediction
    assert len(rows) == len(given)
    for mine, theirs in zip(rows[1:], given[1:]):
        assert mine[:2] == theirs[:2]
        assert np.allclose([float(v) for v in mine[2:8]], [float(v) for v in theirs[2:8]], rtol=0, atol=1e-9)

    model = load_calibrated_model(calibration)
    data = read_measurements(csv_path, model)
    expected = point_positions(model, data.q, data.smr)
    assert np.abs(xyz - expected).max() < 1e-5
    fit = np.sqrt(((xyz - data.xyz) ** 2).sum(axis=1).mean())
    assert fit < 0.1                                       # calibrated: near the readings

    # to standard output: the same CSV, and nothing else on stdout
    assert run("predict", calibration, "--measurements", csv_path) == 0
    assert capsys.readouterr().out == out.read_text(encoding="utf-8")


def test_predict_with_the_true_robot_is_off_by_the_noise(solved: dict[str, Path], dataset: Path,
                                                          tmp_path: Path) -> None:
    truth = yaml.safe_load((dataset / "truth.yaml").read_text(encoding="utf-8"))
    assert "matrix" in truth["base"]
    wrapped = tmp_path / "truth-calibration.yaml"
    wrapped.write_text(yaml.safe_dump({"format": FORMAT, "method": "truth", "robot": truth}), encoding="utf-8")
    csv_path = dataset / "measurements.csv"
    assert run("predict", wrapped, "--measurements", csv_path, "--out", tmp_path / "truth.csv") == 0
    _, true_xyz = predicted_xyz(tmp_path / "truth.csv")
    measured = read_measurements(csv_path).xyz
    noise = np.sqrt(((true_xyz - measured) ** 2).sum(axis=1).mean())
    assert 0.005 < noise < 0.1                            # ~10 um + 2.5 um/m per axis at ~3 m

    # the calibration found (close to) the true robot, not just a fit of the readings
    assert run("predict", solved["minimax"] / "calibration.yaml", "--measurements", csv_path,
               "--out", tmp_path / "calibrated.csv") == 0
    _, calibrated_xyz = predicted_xyz(tmp_path / "calibrated.csv")
    assert np.sqrt(((calibrated_xyz - true_xyz) ** 2).sum(axis=1).mean()) < 0.1


# ---------------------------------------------------------------------------- compare (0)

@pytest.fixture(scope="module")
def compared(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("compare") / "report" / "table3"     # created by the command
    assert run("compare", dataset, "--holdout", HOLDOUT, "--out", out) == 0
    return out


def compare_table(folder: Path) -> tuple[list[str], dict[str, list[float | None]]]:
    rows = read_rows(folder / "compare.csv")
    return rows[0], {row[0]: [None if v == "" else float(v) for v in row[1:]] for row in rows[1:]}


def test_compare_writes_table_3(compared: Path, dataset: Path) -> None:
    assert {p.name for p in compared.iterdir()} == {"compare.csv", "compare.md", "compare.png"}
    assert not (dataset / "compare.csv").exists()
    assert (compared / "compare.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    header, table = compare_table(compared)
    assert header == ["quantity", "0 nominal", "1 single-1", "2 single-2", "3 single-3", "4 sum",
                      "5 minimax", "6 pose"]
    names = list(table)
    assert names[:4] == ["F1 / mm^2", "F2 / mm^2", "F3 / mm^2", "RMSE(phi) / mm"]
    assert "held-out RMSE / mm" in names and "held-out max / mm" in names
    for name in ("F1 / mm^2", "F2 / mm^2", "F3 / mm^2", "RMSE(phi) / mm"):
        assert all(v is not None and math.isfinite(v) and v >= 0 for v in table[name]), name
    held = table["held-out RMSE / mm"]
    assert held[0] is None and all(v is not None and 0 < v < 0.5 for v in held[1:])

    worst = [max(table[f"F{i} / mm^2"][c] for i in (1, 2, 3)) for c in range(7)]
    nominal, sum_, minimax = worst[0], worst[4], worst[5]
    assert minimax <= sum_ * (1 + 1e-9)
    assert minimax < nominal / 100
    # RMSE(phi) = sqrt(max F_i / m) with m the fitted poses
    assert table["RMSE(phi) / mm"][5] == pytest.approx(math.sqrt(minimax / (N_POSES - HOLDOUT)))

    md = (compared / "compare.md").read_text(encoding="utf-8").splitlines()
    assert md[0].startswith("| quantity | 0 nominal |") and "6 pose" in md[0]
    assert any(line.startswith("| F3 / mm^2 |") for line in md)


def test_compare_agrees_with_solve(compared: Path, solved: dict[str, Path]) -> None:
    _, table = compare_table(compared)
    for column, method in ((4, "sum"), (5, "minimax")):
        doc = yaml.safe_load((solved[method] / "calibration.yaml").read_text(encoding="utf-8"))
        F = [table[f"F{i} / mm^2"][column] for i in (1, 2, 3)]
        assert F == pytest.approx(doc["metrics"]["calibrated"]["F_mm2"], rel=1e-6)
        assert table["held-out RMSE / mm"][column] == pytest.approx(doc["metrics"]["validation"]["rmse_mm"],
                                                                    rel=1e-6)
    nominal_F = [table[f"F{i} / mm^2"][0] for i in (1, 2, 3)]
    assert nominal_F == pytest.approx(doc["metrics"]["nominal"]["F_mm2"], rel=1e-6)


# ------------------------------------------------------------------- the console entry point

def test_python_dash_m_cell_end_to_end(campaign: Path, tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES", "KINCELL_DEBUG")}
    cmd = [sys.executable, "-m", "cell.cli"]
    out = tmp_path / "calibration.yaml"
    ok = subprocess.run([*cmd, "solve", str(campaign), "--method", "sum", "--out", str(out)],
                        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert yaml.safe_load(out.read_text(encoding="utf-8"))["format"] == FORMAT

    # bad input through a pipe (no terminal, rich's 80 columns): exit 2, one unbroken error line
    csv_path = campaign / "measurements.csv"
    set_cell(csv_path, 6, "y", "")
    before = out.read_bytes()
    bad = subprocess.run([*cmd, "solve", str(campaign), "--method", "sum", "--out", str(out)],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2, bad.stderr
    assert len(f"error: {csv_path}:6: y: ") > 60        # long enough that wrapping would break it
    assert re.search("^error: " + where(csv_path, 6, "y") + ".*number", bad.stderr, re.MULTILINE), bad.stderr
    assert out.read_bytes() == before


# ------------------------------------------------------------------------------------ the parser and its docs

def every_parser(parser=None, path=()):
    """(the words that reach it, parser) for the command line and every sub-command."""
    import argparse
    from cell.cli import _parser
    parser = parser or _parser()
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                yield from every_parser(child, (*path, name))


def test_no_option_can_be_abbreviated(capsys: pytest.CaptureFixture[str]) -> None:
    """`--time-scal 0.05` once ran a full-speed campaign: every parser refuses a prefix."""
    parsers = list(every_parser())
    assert len(parsers) > 15
    for path, parser in parsers:
        assert parser.allow_abbrev is False, f"cell {' '.join(path)} accepts abbreviated options"
    plan = str(REPO / "plans" / "irb2600-quick.yaml")
    for argv in (["run", plan, "--time-scal", "0.05"], ["ctl", "status", "--tim", "3"],
                 ["solve", "x", "--meth", "sum"], ["fleet", "status", "--js"]):
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        err = capsys.readouterr().err
        assert exit_.value.code == 2 and f"unrecognized arguments: {argv[-2] if argv[-1][0] != '-' else argv[-1]}" in err, (argv, err)


def test_the_parser_of_one_command_is_the_full_parser_s(capsys: pytest.CaptureFixture[str]) -> None:
    """`main` builds only the named command's parser (argparse's ~10 ms over all of them is what
    the solver takes on 100 poses): its help and errors are the full parser's, and the top-level
    usage line an error prints still names every command."""
    import argparse
    from cell.cli import COMMANDS, _parser
    full = {" ".join(path): p for path, p in every_parser()}
    def built(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> Iterator[tuple[str, argparse.ArgumentParser]]:
        yield " ".join(path), parser
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, child in action.choices.items():
                    if isinstance(child, argparse.ArgumentParser):       # not the stand-in of the others
                        yield from built(child, (*path, name))

    for name in COMMANDS:
        alone = dict(built(_parser(name)))
        assert set(alone) == {""} | {k for k in full if k.split(" ")[0] == name}, name     # that command's alone
        assert alone[""].format_usage() == full[""].format_usage()        # the line an error prints
        for words, parser in alone.items():
            if words:                        # `cell -h` names no command: the full parser's
                assert parser.format_help() == full[words].format_help(), words
    for argv in (["solve", "x", "--meth", "sum"], ["fleet", "status", "--js"], ["ctl", "nope"], ["mcap"]):
        outcome = []
        for parser in (_parser(), _parser(argv[0])):
            with pytest.raises(SystemExit) as exit_:
                parser.parse_args(argv)
            outcome.append((exit_.value.code, capsys.readouterr()))
        assert outcome[0] == outcome[1], argv


def test_design_md_cli_section_is_the_parsers_and_the_exit_table() -> None:
    """docs/design.md's usage lines and exit-code table are generated (tools/cli_usage.py):
    stale ones fail here. The option table has one row per command, naming only real options."""
    proc = subprocess.run([sys.executable, str(REPO / "tools" / "cli_usage.py"), "--check"], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    design = (REPO / "docs" / "design.md").read_text(encoding="utf-8")
    section = design[design.index("\n## CLI"):design.index("\n## Security")]
    rows = [line for line in section.splitlines() if line.startswith("| `")]
    commands = [r.split("|")[1].strip().strip("`").split()[0] for r in rows]
    words = [" ".join(w for w in r.split("|")[1].strip().strip("`").split() if w.islower()) for r in rows]
    assert len(words) == len(set(words)), f"a command has two rows: {sorted(w for w in words if words.count(w) > 1)}"
    parsers = {" ".join(path): p for path, p in every_parser() if path}
    for row, name in zip(rows, words):
        assert name in parsers, f"no command {name!r}"
        options = {o for a in parsers[name]._actions for o in a.option_strings if o.startswith("--")} - {"--help"}
        named = set(re.findall(r"`(--[a-z][a-z-]*)", row.split("|", 3)[3]))
        assert named <= options, f"{name}: the table names {sorted(named - options)}, which it does not take"
    assert commands


def test_readme_names_the_exit_codes_of_the_one_table() -> None:
    from cell.exits import ExitCode, summary
    readme = " ".join((REPO / "README.md").read_text(encoding="utf-8").split())
    assert f"Exit codes (one table, `cell/exits.py`; what each means: docs/design.md, CLI): {summary()}." in readme
    assert [int(c) for c in ExitCode] == [0, 1, 2, 3, 4, 5]
    assert all(c.__doc__ and c.__doc__ != ExitCode.__doc__ for c in ExitCode), "each code has its own docstring"
