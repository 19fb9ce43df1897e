"""calibration.yaml: one schema, one writer, one reader (solver.calibfile), with the typed solver
reports. Written from real calibrations of the simulated IRB 2600, read back, and spoilt one field
at a time: every bad file is an InputError at the offending line and field, and exit 2 through
the commands that read it (``cell recalibrate --baseline``, ``cell report``)."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from cell.cli import main
from drivers.sim.world import TrackerNoise, make_world
from solver.calibfile import FORMAT, load_calibrated_model, load_calibration, write_calibration
from solver.calibrate import CalibrationResult, MinimaxReport, RobustReport, calibrate
from solver.errors import InputError
from solver.robotfile import load_robot
from solver.result import write_result

REPO = Path(__file__).resolve().parents[1]
ROBOT = REPO / "plans" / "robots" / "irb2600.yaml"
PLAN = REPO / "plans" / "irb2600-quick.yaml"


@pytest.fixture(scope="module")
def results() -> dict[str, CalibrationResult]:
    """minimax with a huber loss (both typed parts), pose with cauchy (whole poses down-weighted),
    sum with the compliance model (comp.* parameters and their units)."""
    nominal = load_robot(ROBOT)
    world = make_world(nominal, seed=8, noise=TrackerNoise(mislock_rate=0.05))
    data, _ = world.dataset(40, 8)
    return {"minimax": calibrate(nominal, data, "minimax", holdout=4, loss="huber"),
            "pose": calibrate(nominal, data, "pose", loss="cauchy"),
            "compliance": calibrate(nominal, data, "sum", model="compliance")}


@pytest.fixture(scope="module")
def written(results, tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("calibfile")
    paths = {}
    for name, result in results.items():
        paths[name] = out / f"{name}.yaml"
        write_result(result, paths[name])
    return paths


def line_of(text: str, fragment: str) -> int:
    """1-based line of the only line (comments aside) holding ``fragment``."""
    hits = [i + 1 for i, line in enumerate(text.splitlines()) if fragment in line and not line.startswith("#")]
    assert len(hits) == 1, (fragment, hits)
    return hits[0]


# ---------------------------------------------------------------------------------- round trip

@pytest.mark.parametrize("name", ["minimax", "pose", "compliance"])
def test_round_trip(name: str, results, written) -> None:
    result, path = results[name], written[name]
    cal = load_calibration(path)
    layout = result.model.layout
    assert cal.path == path and cal.format == FORMAT and cal.method == result.method
    assert cal.identified == result.identified
    assert cal.fixed == {f.name: f.reason for f in result.fixed}
    assert cal.std == {n: layout.file_value(n, v) for n, v in result.std.items()}
    assert cal.metrics == result.metrics
    assert cal.holdout_poses == result.holdout_poses
    assert cal.solver.robust == result.solver.robust and cal.solver.minimax == result.solver.minimax
    for key in ("iterations", "time_s", "converged", "lm_iterations"):
        assert getattr(cal.solver, key) == getattr(result.solver, key)
    assert cal.solver.condition_number == result.condition_number
    assert cal.model.layout is layout
    assert np.allclose(cal.model.parameter_vector(), result.model.parameter_vector(), rtol=0, atol=1e-12)
    assert np.allclose(cal.model.base, result.model.base, rtol=0, atol=1e-12)
    assert np.array_equal(load_calibrated_model(path).parameter_vector(), cal.model.parameter_vector())


@pytest.mark.parametrize("name", ["minimax", "pose", "compliance"])
def test_read_then_write_gives_the_same_file(name: str, written, tmp_path: Path) -> None:
    again = tmp_path / "again.yaml"
    write_calibration(load_calibration(written[name]), again)
    assert again.read_bytes() == written[name].read_bytes()


def test_typed_parts_are_written_flat_as_before(results, written) -> None:
    """The solver block keeps the keys docs/solver.md lists, with the typed parts flat in it."""
    doc = yaml.safe_load(written["minimax"].read_text(encoding="utf-8"))
    solver = doc["solver"]
    assert list(solver)[:5] == ["iterations", "time_s", "converged", "condition_number", "lm_iterations"]
    robust, minimax = results["minimax"].solver.robust, results["minimax"].solver.minimax
    assert isinstance(robust, RobustReport) and isinstance(minimax, MinimaxReport)
    assert solver["loss"] == "huber" and solver["robust_sigma_mm"] == robust.robust_sigma_mm
    assert solver["downweighted"] == [{"pose": d.pose, "smr": d.smr, "weight": d.weight} for d in robust.downweighted]
    assert len(robust.downweighted) >= 1                        # the mis-locked readings
    assert solver["active_set"] == minimax.active_set and solver["lambda"] == minimax.lam
    assert solver["qp_solver"] == "osqp" and solver["kkt_residual"] == minimax.kkt_residual
    assert [c["smrs"] for c in solver["distance_constraints"]] == [[1, 2], [2, 3], [3, 1]]
    assert "robust" not in solver and "minimax" not in solver
    # the pose method weighs whole poses: no smr key, and it reads back as None
    pose = yaml.safe_load(written["pose"].read_text(encoding="utf-8"))["solver"]
    assert pose["downweighted"] and all(set(d) == {"pose", "weight"} for d in pose["downweighted"])
    assert all(d.smr is None for d in load_calibration(written["pose"]).solver.robust.downweighted)
    assert "active_set" not in pose and load_calibration(written["pose"]).solver.minimax is None
    # compliance coefficients are identified and their 1-sigma is written as it is (no unit)
    comp = yaml.safe_load(written["compliance"].read_text(encoding="utf-8"))
    comp_std = {n: v for n, v in comp["std"].items() if n.startswith("comp.")}
    assert comp_std and all(v == results["compliance"].std[n] for n, v in comp_std.items())


def test_unknown_keys_are_ignored(written, tmp_path: Path) -> None:
    """A newer writer may add keys; this reader still reads the file."""
    text = written["minimax"].read_text(encoding="utf-8")
    path = tmp_path / "newer.yaml"
    path.write_text(text.replace("solver:\n", "solver:\n  gpu: none\n", 1) + "provenance: {tool: x}\n",
                    encoding="utf-8")
    assert load_calibration(path).solver == load_calibration(written["minimax"]).solver


# ----------------------------------------------------------------------------------- bad files

def spoil(text: str, old: str, new: str) -> str:
    assert text.count(old) >= 1, old
    return text.replace(old, new, 1)


def std_line(text: str, name: str) -> str:
    return next(line for line in text.splitlines() if line.startswith(f"  {name}: ") and "std" not in line)


BAD = {
    # case: (edit of the minimax file, fragment of the line the error names, field, words in the message)
    "format": (lambda t: spoil(t, f"format: {FORMAT}", "format: kincell.robot/1"), "format:", "format",
               "not a calibration result"),
    "no robot": (lambda t: spoil(t, "robot:\n", "robot: 3\nrobot_was:\n"), "robot: 3", "robot", "missing"),
    "method": (lambda t: spoil(t, "method: minimax", "method: best"), "method: best", "method", "unknown method 'best'"),
    "identified not a list": (lambda t: spoil(t, "identified:\n", "identified: 3\nx:\n"), "identified: 3",
                              "identified", "list"),
    "identified unknown": (lambda t: spoil(t, "- j1.a\n", "- j9.a\n"), "- j9.a", "identified.1", "unknown parameter 'j9.a'"),
    "std missing": (lambda t: t.replace(std_line(t, "j2.theta") + "\n", ""), "std:", "std", "j2.theta"),
    "std negative": (lambda t: t.replace(std_line(t, "j2.a"), "  j2.a: -0.5"), "  j2.a: -0.5", "std.j2.a",
                     "greater than or equal to 0"),
    "std text": (lambda t: t.replace(std_line(t, "j2.a"), "  j2.a: small"), "  j2.a: small", "std.j2.a", "number"),
    "std nan": (lambda t: t.replace(std_line(t, "j2.a"), "  j2.a: .nan"), "  j2.a: .nan", "std.j2.a", "finite"),
    "metrics without calibrated": (lambda t: spoil(t, "  calibrated:\n", "  fitted:\n"), "metrics:", "metrics",
                                   "calibrated"),
    "metric a bool": (lambda t: spoil(t, "  calibrated:\n    n_poses: 36", "  calibrated:\n    n_poses: true"),
                      "n_poses: true", "metrics.calibrated.n_poses", "whole number"),
    "metric nan": (lambda t: re.sub(r"    rmse_mm: .*", "    rmse_mm: .nan", t, count=1), "    rmse_mm: .nan",
                   "metrics.nominal.rmse_mm", "finite"),
    "kkt a word": (lambda t: re.sub(r"kkt_residual: .*", "kkt_residual: tiny", t), "kkt_residual: tiny",
                   "solver.kkt_residual", "number"),
    "minimax key missing": (lambda t: re.sub(r"  qp_solver: .*\n", "", t), "solver:", "solver.qp_solver", "missing"),
    "converged a word": (lambda t: spoil(t, "converged: ", "converged: 'yes' #"), "converged: 'yes'",
                         "solver.converged", "true or false"),
    "loss unknown": (lambda t: spoil(t, "loss: huber", "loss: l2"), "loss: l2", "solver.loss", "huber"),
    "weight above one": (lambda t: re.sub(r"weight: .*", "weight: 2.5", t, count=1), "weight: 2.5",
                         "solver.downweighted.1.weight", "1"),
    "solver not a mapping": (lambda t: spoil(t, "solver:\n", "solver: 3\nsolver_was:\n"), "solver: 3", "solver",
                             "mapping"),
    "holdout text": (lambda t: re.sub(r"holdout_poses:\n- (\d+)", r"holdout_poses:\n- first", t), "- first",
                     "holdout_poses.1", "whole number"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_file_names_line_and_field(case: str, written, tmp_path: Path) -> None:
    edit, fragment, field, words = BAD[case]
    text = edit(written["minimax"].read_text(encoding="utf-8"))
    path = tmp_path / "calibration.yaml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(InputError) as err:
        load_calibration(path)
    assert (err.value.path, err.value.line, err.value.field) == (str(path), line_of(text, fragment), field), str(err.value)
    assert words in err.value.message, str(err.value)


def test_fixed_and_identified_must_not_overlap(written, tmp_path: Path) -> None:
    doc = yaml.safe_load(written["minimax"].read_text(encoding="utf-8"))
    name = doc["identified"][0]
    doc["fixed"] = {name: "held", **doc["fixed"]}
    path = tmp_path / "both.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    with pytest.raises(InputError, match="identified or fixed") as err:
        load_calibration(path)
    assert err.value.field == f"fixed.{name}"


def test_predict_needs_only_format_and_robot(written, tmp_path: Path) -> None:
    """``cell predict`` scores any model, so only format and robot are required there."""
    doc = yaml.safe_load(written["minimax"].read_text(encoding="utf-8"))
    path = tmp_path / "bare.yaml"
    path.write_text(yaml.safe_dump({"format": FORMAT, "method": "by hand", "robot": doc["robot"]}), encoding="utf-8")
    assert np.array_equal(load_calibrated_model(path).parameter_vector(),
                          load_calibrated_model(written["minimax"]).parameter_vector())
    with pytest.raises(InputError, match="missing"):      # identified, std, metrics, solver, ...
        load_calibration(path)


def test_bad_baseline_exits_2_before_anything_exists(written, tmp_path: Path, capfd) -> None:
    text = written["minimax"].read_text(encoding="utf-8")
    bad = tmp_path / "baseline.yaml"
    bad.write_text(re.sub(r"kkt_residual: .*", "kkt_residual: -1.0", text), encoding="utf-8")
    campaign = tmp_path / "never"
    assert main(["recalibrate", "--plan", str(PLAN), "--baseline", str(bad), "--campaign", str(campaign)]) == 2
    err = capfd.readouterr().err
    assert re.search(rf"{re.escape(str(bad))}:{line_of(bad.read_text(), 'kkt_residual:')}(:\d+)?: solver\.kkt_residual: ", err), err
    assert not campaign.exists()


def test_solve_prints_and_writes_the_typed_reports(tmp_path: Path, capsys) -> None:
    """``cell solve --loss huber`` (minimax): the console says what each typed part holds, and
    calibration.yaml reads back to the same parts."""
    nominal = load_robot(ROBOT)
    data, _ = make_world(nominal, seed=9, noise=TrackerNoise(mislock_rate=0.05)).dataset(30, 9)
    from solver.measurements import measurements_csv
    (tmp_path / "measurements.csv").write_text(measurements_csv(data), encoding="utf-8")
    (tmp_path / "robot.yaml").write_text(ROBOT.read_text(encoding="utf-8"), encoding="utf-8")
    capsys.readouterr()
    assert main(["solve", str(tmp_path), "--loss", "huber"]) == 0
    out = " ".join(capsys.readouterr().err.split())          # rich may wrap the lines
    cal = load_calibration(tmp_path / "calibration.yaml")
    robust, minimax = cal.solver.robust, cal.solver.minimax
    assert robust is not None and minimax is not None and robust.downweighted
    assert (f"huber loss: {len(robust.downweighted)} reading(s) down-weighted "
            f"(robust sigma {robust.robust_sigma_mm * 1e3:.1f} um)") in out
    assert (f"minimax: active SMRs {minimax.active_set}, KKT residual {minimax.kkt_residual:.2e} "
            f"({minimax.sqp_iterations} SQP iterations, osqp)") in out
