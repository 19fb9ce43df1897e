"""The residual model part and ``--model auto`` (solver.residual, solver.selection), on a simulated
UR5 (one SMR, as the real data set) whose truth is known: its geometry, and in some tests a
smooth error no physical part models, added in the robot base frame."""
from __future__ import annotations

import csv
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from support import REPO
from drivers.sim.world import SimWorld, make_world, smooth_error_mm
from solver.calibfile import load_calibration, load_forward_model
from solver.calibrate import calibrate
from solver.compensation import base_frame, compensate_joints, flange_frames
from solver.errors import InputError
from solver.measurements import Measurements, measurements_csv
from solver.model import RobotModel
from solver.methods import AUTO_CANDIDATES
from solver.residual import corrected_positions
from solver.result import write_result
from solver.robotfile import load_robot
from solver.selection import calibrate_combined, fold_pose_ids, solve

UR5 = REPO / "plans" / "robots" / "ur5.yaml"
# the smooth error no physical part models: a few tenths of a mm, the size of the UR5's residual
# after geometric calibration
SMOOTH_MM = 0.15


@pytest.fixture(scope="module")
def ur5() -> RobotModel:
    return load_robot(UR5)


@pytest.fixture(scope="module")
def world(ur5: RobotModel) -> SimWorld:
    return make_world(ur5, seed=11)


def readings(world: SimWorld, n: int, seed: int, first_pose: int, smooth: bool) -> tuple[Measurements, np.ndarray]:
    """Readings of ``n`` poses and the true positions (tracker frame), with the smooth error or not."""
    data, truth = world.dataset(n, seed, first_pose=first_pose)
    if smooth:
        shift = smooth_error_mm(data.q, SMOOTH_MM) @ world.true.base[:3, :3].T
        data, truth = replace(data, xyz=data.xyz + shift), truth + shift
    return data, truth


@pytest.fixture(scope="module")
def smooth_case(ur5: RobotModel, world: SimWorld):
    fit, _ = readings(world, 250, 1, 1, smooth=True)
    test, truth = readings(world, 80, 2, 10_001, smooth=True)
    geometric = calibrate(ur5, fit, "sum")
    with_residual = solve(ur5, fit, "sum", model="geometric+residual")
    return fit, test, truth, geometric, with_residual


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(((a - b) ** 2).sum(axis=1))))


def test_the_residual_takes_out_a_smooth_unmodelled_error_and_its_sigma_covers_what_is_left(smooth_case) -> None:
    _, test, truth, geometric, with_residual = smooth_case
    assert with_residual.model_name == "geometric+residual" and with_residual.residual is not None
    np.testing.assert_array_equal(with_residual.model.parameter_vector(), geometric.model.parameter_vector())
    before = rmse(corrected_positions(geometric.model, None, test.q, test.smr), truth)
    after = rmse(corrected_positions(with_residual.model, with_residual.residual, test.q, test.smr), truth)
    assert before > 0.1 and after < 0.4 * before
    # calibrated uncertainty: the error left against the truth, per axis, in units of the
    # predicted sigma of the correction, scatters by about one, and 2 sigma covers most of it
    _, sigma = with_residual.residual.predict(test.q)
    left = (truth - corrected_positions(with_residual.model, with_residual.residual, test.q, test.smr)) \
        @ with_residual.model.base[:3, :3]
    z = left / sigma[:, None]
    assert 0.5 < float(np.sqrt(np.mean(z ** 2))) < 2.0
    assert np.mean(np.abs(z) < 2.0) > 0.85
    # and a reading's sigma (the correction's and the noise the kernel found) covers the readings
    zr = (test.xyz - corrected_positions(with_residual.model, with_residual.residual, test.q, test.smr)) \
        @ with_residual.model.base[:3, :3] / with_residual.residual.reading_std(test.q)[:, None]
    assert 0.6 < float(np.sqrt(np.mean(zr ** 2))) < 1.6


def test_the_residual_jacobian_is_the_derivative_of_its_mean(smooth_case) -> None:
    residual = smooth_case[4].residual
    q = smooth_case[1].q[:5]
    h = 1e-6
    numeric = np.stack([(residual.mean(q + h * np.eye(6)[j]) - residual.mean(q - h * np.eye(6)[j])) / (2 * h)
                        for j in range(6)], axis=2)
    np.testing.assert_allclose(residual.jacobian(q), numeric, rtol=1e-5, atol=1e-9)


def test_metrics_of_a_residual_model_are_of_the_whole_model(ur5: RobotModel, smooth_case) -> None:
    fit, _, _, geometric, _ = smooth_case
    held = fit.pose_ids()[:30]
    result = solve(ur5, fit, "sum", holdout=held, model="geometric+residual")
    assert sorted(result.holdout_poses) == sorted(int(p) for p in held)
    assert result.residual is not None and result.residual.inputs_rad.shape[0] == len(fit.pose_ids()) - 30
    val = fit.of_poses(held)
    assert result.metrics["validation"].rmse_mm == pytest.approx(
        rmse(corrected_positions(result.model, result.residual, val.q, val.smr), val.xyz), rel=1e-9)
    assert result.metrics["validation"].rmse_mm < 0.6 * geometric.metrics["calibrated"].rmse_mm


def test_a_calibration_file_with_a_residual_is_enough_to_predict(smooth_case, tmp_path: Path) -> None:
    _, test, _, _, with_residual = smooth_case
    path = tmp_path / "calibration.yaml"
    write_result(with_residual, path)
    back = load_calibration(path)
    assert back.combination == "geometric+residual" and back.residual is not None
    model, residual = load_forward_model(path)
    assert residual is not None and residual.kernel == "rbf-ard"
    a_mean, a_sigma = with_residual.residual.predict(test.q)
    b_mean, b_sigma = residual.predict(test.q)
    np.testing.assert_allclose(b_mean, a_mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b_sigma, a_sigma, rtol=0, atol=1e-9)
    np.testing.assert_allclose(corrected_positions(model, residual, test.q, test.smr),
                               corrected_positions(with_residual.model, with_residual.residual, test.q, test.smr),
                               rtol=0, atol=1e-6)
    # a file without the residual part reads as before, with none
    write_result(smooth_case[3], tmp_path / "geometric.yaml")
    assert load_forward_model(tmp_path / "geometric.yaml")[1] is None
    assert load_calibration(tmp_path / "geometric.yaml").residual is None


def test_the_residual_block_is_written_as_yaml_would_write_it(smooth_case, tmp_path: Path) -> None:
    """The training poses' rows are formatted by calibfile itself (yaml's Python representer was
    most of writing the file): the text is the one yaml's flow style gives, edge values included
    (an exponent without a decimal point, which YAML 1.1 would read as a string)."""
    import yaml
    from solver.calibfile import ResidualBlock, _yaml_float
    with_residual = smooth_case[4]
    path = tmp_path / "calibration.yaml"
    write_result(with_residual, path)
    text = path.read_text()
    block = {"residual": ResidualBlock.of(with_residual.residual).model_dump(mode="json")}
    dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
    expected = yaml.dump(block, Dumper=dumper, sort_keys=False, allow_unicode=True, width=200, default_flow_style=None)
    assert expected in text
    for value in (1e-05, 1e17, -0.0, 0.0, 3.0, -2.5e-300, 123456789.123):
        assert _yaml_float(value) == yaml.dump(value, Dumper=dumper).split("\n")[0], value
        assert yaml.safe_load(_yaml_float(value)) == value


def test_a_damaged_residual_block_is_bad_input_at_its_line(smooth_case, tmp_path: Path) -> None:
    path = tmp_path / "calibration.yaml"
    write_result(smooth_case[4], path)
    text = path.read_text()
    lines = text.splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("  length_scales_deg: ["))
    scales = lines[at].split("[")[1].rstrip("]").split(", ")
    lines[at] = f"  length_scales_deg: [{scales[0]}, -1.0, {', '.join(scales[2:])}]"   # the second one
    bad = tmp_path / "bad.yaml"
    bad.write_text("\n".join(lines) + "\n")
    for load in (load_forward_model, load_calibration):
        with pytest.raises(InputError) as err:
            load(bad)
        assert err.value.line == at + 1 and "residual.length_scales_deg" in str(err.value.field)
    # naming the residual part without its block is refused too
    (tmp_path / "named.yaml").write_text(text.split("\nresidual:")[0] + "\n")
    with pytest.raises(InputError) as err:
        load_calibration(tmp_path / "named.yaml")
    assert "residual" in str(err.value)


def test_cell_predict_uses_the_residual_and_reports_its_sigma(smooth_case, tmp_path: Path) -> None:
    from cell.cli import main
    _, test, truth, _, with_residual = smooth_case
    cal = tmp_path / "calibration.yaml"
    write_result(with_residual, cal)
    (tmp_path / "m.csv").write_text(measurements_csv(test))
    assert main(["predict", str(cal), "--measurements", str(tmp_path / "m.csv"), "--out", str(tmp_path / "p.csv")]) == 0
    with (tmp_path / "p.csv").open() as f:
        rows = list(csv.DictReader(f))
    xyz = np.array([[float(r[a]) for a in "xyz"] for r in rows])
    sigma = np.array([float(r["sigma_mm"]) for r in rows])
    np.testing.assert_allclose(xyz, corrected_positions(with_residual.model, with_residual.residual, test.q, test.smr),
                               atol=1e-5)
    # a reading's 1-sigma about the prediction: the residual's, its correction's and the noise
    # its kernel found (solver.uncertainty.reading_sigma_mm)
    np.testing.assert_allclose(sigma, with_residual.residual.reading_std(test.q), rtol=1e-12)
    assert rmse(xyz, truth) < 0.4 * rmse(corrected_positions(with_residual.model, None, test.q, test.smr), truth)


def test_compensation_inverts_the_residual_too(ur5: RobotModel, world: SimWorld, smooth_case) -> None:
    """Corrected joints put the true SMR (true geometry + the smooth error) nearer the nominal
    target with the residual in the forward model than without it. The target is compared where
    it is measurable: the SMR in the tracker frame, the nominal flange pose placed by the
    calibration's base and SMR."""
    _, test, _, geometric, with_residual = smooth_case
    q = test.q[:40]
    plain = compensate_joints(ur5, geometric.model, q)
    ok = plain.converged & plain.within_limits          # a random UR5 pose may sit at a singularity
    assert ok.sum() >= 35
    q, plain = q[ok], compensate_joints(ur5, geometric.model, q[ok])
    full = compensate_joints(ur5, with_residual.model, q, with_residual.residual)
    assert full.converged.all() and full.within_limits.all()
    R_goal, t_goal, _ = flange_frames(base_frame(ur5), q)
    B = geometric.model.base
    target = (np.einsum("nij,j->ni", R_goal, geometric.model.smrs[0]) + t_goal) @ B[:3, :3].T + B[:3, 3]

    def true_smr(q_star: np.ndarray) -> np.ndarray:
        return world.true_points(q_star, np.zeros(len(q_star), dtype=int)) \
            + smooth_error_mm(q_star, SMOOTH_MM) @ world.true.base[:3, :3].T

    err_plain = np.linalg.norm(true_smr(plain.q) - target, axis=1)
    err_full = np.linalg.norm(true_smr(full.q) - target, axis=1)
    assert np.sqrt(np.mean(err_full ** 2)) < 0.5 * np.sqrt(np.mean(err_plain ** 2))
    # the IK reaches the target on the whole model: physical flange + residual mean = goal
    reached = flange_frames(base_frame(with_residual.model), full.q)[1] + with_residual.residual.mean(full.q)
    np.testing.assert_allclose(reached, t_goal, atol=1e-6)


def test_folds_split_the_calibration_poses_only(ur5: RobotModel, world: SimWorld) -> None:
    ids = np.arange(100, 160)
    folds = fold_pose_ids(ids, 5)
    assert sorted(np.concatenate(folds).tolist()) == ids.tolist()
    assert all(abs(len(f) - 12) <= 1 for f in folds)
    # held-out poses never reach a fold: with them held out, or with them not in the data at all,
    # the cross-validation is the same number for number, even when they are wildly wrong
    data, _ = readings(world, 80, 4, 1, smooth=False)
    held = data.pose_ids()[::8]
    wild = replace(data, xyz=data.xyz + 50.0 * np.isin(data.pose, held)[:, None])
    candidates = ("geometric", "geometric+residual")
    with_held = calibrate_combined(ur5, wild, "auto", method="sum", holdout=held, candidates=candidates)
    without = calibrate_combined(ur5, wild.select(~np.isin(wild.pose, held)), "auto", method="sum",
                                 candidates=candidates)
    assert with_held.selection is not None and without.selection is not None
    for a, b in zip(with_held.selection.candidates, without.selection.candidates):
        np.testing.assert_array_equal(a.fold_rmse_mm, b.fold_rmse_mm)
    assert with_held.metrics["validation"].rmse_mm > 40           # the wild poses judge, never choose


def test_auto_keeps_geometric_when_geometry_is_the_truth(ur5: RobotModel, world: SimWorld) -> None:
    data, _ = readings(world, 200, 5, 1, smooth=False)
    result = solve(ur5, data, "sum", model="auto")
    sel = result.selection
    assert sel is not None
    # every physical candidate is scored, the residual ones where they can matter; list order
    names = [c.model for c in sel.candidates]
    assert names == [n for n in AUTO_CANDIDATES if n in names]
    assert {n for n in AUTO_CANDIDATES if not n.endswith("+residual")} <= set(names) and "geometric+residual" in names
    assert sel.chosen == "geometric" == result.model_name and result.residual is None
    assert "within one standard error" in sel.reason or "simplest" in sel.reason
    # with nothing smooth to find, the residual is noise: it does not interpolate the readings
    # (which would make the calibrated RMSE ~0 and tell nothing about new poses)
    forced = solve(ur5, data, "sum", model="geometric+residual")
    assert forced.residual is not None and forced.residual.effective_parameters < 1.0
    assert forced.metrics["calibrated"].rmse_mm > 0.95 * result.metrics["calibrated"].rmse_mm


def test_auto_adds_the_residual_for_a_smooth_unmodelled_error(ur5: RobotModel, smooth_case) -> None:
    fit = smooth_case[0]
    result = solve(ur5, fit, "sum", model="auto")
    sel = result.selection
    assert sel is not None and sel.chosen.endswith("+residual") and result.residual is not None
    best_physical = min(sel.score("geometric").mean_mm, sel.score("compliance").mean_mm)
    assert sel.score(sel.chosen).mean_mm < 0.6 * best_physical
    assert sel.score(sel.chosen).n_parameters == len(result.identified) + 8


def test_cell_solve_model_auto_writes_the_choice(ur5: RobotModel, smooth_case, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    from cell.cli import main
    fit = smooth_case[0]
    (tmp_path / "measurements.csv").write_text(measurements_csv(fit))
    (tmp_path / "robot.yaml").write_text(UR5.read_text())
    assert main(["solve", str(tmp_path), "--method", "sum", "--model", "auto", "--holdout", "20"]) == 0
    out = "".join(capsys.readouterr())
    assert "cross-validation" in out and "chose " in out
    cal = load_calibration(tmp_path / "calibration.yaml")
    assert cal.selection is not None and cal.combination == cal.selection.chosen
    assert cal.combination.endswith("+residual") and cal.residual is not None
    scored = {c.model: c for c in cal.selection.candidates}
    assert all(len(scored[n].fold_rmse_mm) == 5 for n in AUTO_CANDIDATES if not n.endswith("+residual"))
    assert len(scored[cal.selection.chosen].fold_rmse_mm) == 5 and set(scored) <= set(AUTO_CANDIDATES)
    assert len(cal.residual.inputs_deg) == len(fit.pose_ids()) - 20 == len(cal.holdout_poses) + len(fit.pose_ids()) - 40
    assert cal.selection.poses == len(fit.pose_ids()) - 20


def test_accuracy_real_lists_every_model_and_auto(tmp_path: Path) -> None:
    """The tool's per-model table on a stand-in of the UR5 data set's shape (smooth error added)."""
    import subprocess
    ur5 = load_robot(UR5)
    world = make_world(ur5, seed=12)
    for name, n, seed, first in (("3D_UR5_uncalibrated_grid_cleaned.csv", 200, 1, 1),
                                 ("3D_UR5_uncalibrated_random_cleaned.csv", 20, 2, 5001)):
        data, _ = readings(world, n, seed, first, smooth=True)
        R, t = world.true.base[:3, :3], world.true.base[:3, 3]
        measured = (data.xyz - t) @ R                              # robot base frame, as the data set
        target = measured - 0.5
        with (tmp_path / name).open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["step_order", "x_t", "y_t", "z_t", "x_dif", "y_dif", "z_dif", *[f"joint_{i}" for i in range(1, 7)]])
            for k in range(len(data)):
                w.writerow([k, *target[k], *(measured[k] - target[k]), *np.degrees(data.q[k])])
    out = subprocess.run([sys.executable, str(REPO / "tools" / "accuracy_real.py"), str(tmp_path)],
                         capture_output=True, text=True, cwd=REPO, timeout=300)
    assert out.returncode == 0, out.stderr
    rows: dict[str, list[str]] = {}
    for c in ([x.strip() for x in line.strip("│").split("│")] for line in out.stdout.splitlines()
              if line.startswith("│")):
        rows.setdefault(c[0], c)       # a long auto label wraps: its second line is no model's row
    for model in ("geometric", "compliance", "geometric+residual"):
        assert model in rows and "±" in rows[model][1]
    assert "compliance+residual" in rows           # scored, or said not to be
    auto = next(v for k, v in rows.items() if k.startswith("auto ->"))
    assert out.stdout.split("auto chose ", 1)[1].split()[0].endswith("+residual")
    assert float(auto[2]) < 0.6 * float(rows["geometric"][2])        # held-out RMSE
    assert int(rows["geometric+residual"][5]) == int(rows["geometric"][5]) + 8     # + the kernel's 8



def test_the_report_shows_the_cross_validation_and_scores_the_whole_model(ur5: RobotModel, smooth_case,
                                                                         tmp_path: Path) -> None:
    from solver.report import write_outputs
    fit = smooth_case[0]
    held = fit.pose_ids()[:20]
    result = solve(ur5, fit, "sum", holdout=held, model="auto")
    write_result(result, tmp_path / "calibration.yaml")
    write_outputs(tmp_path, ur5, fit, load_calibration(tmp_path / "calibration.yaml"))
    page = (tmp_path / "report" / "index.html").read_text()
    section = page[page.index('<section id="model">'):page.index('<section id="parameters">')]
    assert f"Model: {result.model_name}" in section and "Cross-validation" in section
    for c in result.selection.candidates:
        assert f"<td class=\"l\">{c.model}" in section or f'<span class="best">{c.model}</span>' in section
        assert f"{c.mean_mm:.4f}" in section
    assert "What each part contributes" in section and "Residual part" in section
    assert result.selection.reason.split(";")[0].replace("(", "").split()[0] in section
    # the held-out card is the whole model's (physical + residual), as calibrate scored it
    assert f"{result.metrics['validation'].rmse_mm:.3g} mm" in page


def test_campaign_requests_take_every_model_choice() -> None:
    """``cell run/resume/ctl --model`` go through RunRequest: auto and +residual are accepted
    there as by ``cell solve``, anything else is refused naming the option."""
    from cell.intent import RunRequest
    from solver.methods import MODEL_CHOICES
    for name in MODEL_CHOICES:
        assert RunRequest.of({"model": name}).model == name
    with pytest.raises(InputError) as err:
        RunRequest.of({"model": "geometric+periodic+bogus"})
    assert err.value.field == "--model"
