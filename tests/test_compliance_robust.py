"""Beyond the paper: gravity compliance and robust identification, against a simulated truth."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from drivers.sim.world import OFF_AXIS_TOOL_MASSES, JointCompliance, TrackerNoise, make_world
from solver.calibrate import calibrate
from solver.compliance import compliance_for
from solver.kinematics import identification_jacobian, point_positions
from solver.uncertainty import cramer_rao_rms_mm
from solver.metrics import evaluate
from solver.model import se3_exp
from solver.robotfile import load_robot, robot_from_yaml
from solver.result import load_calibrated_model, write_result
from solver.robust import row_norms
from solver.yamlio import load_located
from support import floor_mm

ROBOT = Path(__file__).resolve().parents[1] / "plans" / "robots" / "irb2600.yaml"


def test_compliance_columns_of_the_jacobian_are_exact(nominal) -> None:
    rng = np.random.default_rng(4)
    model = replace(nominal, compliance=compliance_for(nominal))
    assert model.compliance.joints == (1, 2)                  # IRB 2600: shoulder and elbow
    model = model.retract(rng.normal(0, 1e-2, len(model.parameter_names())) * model.parameter_scale() * 1e3)
    model = model.with_base(se3_exp(np.array([0.1, 0.2, 1.0]), np.array([3000.0, 200.0, -500.0])))
    q = rng.uniform(-2, 2, (30, 6))
    smr = rng.integers(0, 3, 30)
    _, J = identification_jacobian(model, q, smr)
    names = model.parameter_names()
    for c in (i for i, n in enumerate(names) if n.startswith("comp.")):
        step = np.zeros(len(names))
        step[c] = 1e-3 * model.parameter_scale()[c]
        fd = (point_positions(model.retract(step), q, smr) - point_positions(model.retract(-step), q, smr)) / (2 * step[c])
        # deflection is linear in the coefficients: central differences are exact up to rounding
        assert np.abs(fd - J[:, :, c]).max() <= 1e-6 * max(np.abs(J[:, :, c]).max(), 1e-12), names[c]


def test_compliance_model_cuts_held_out_error_at_least_twofold(nominal) -> None:
    ratios = []
    for seed in (0, 1):
        world = make_world(nominal, seed=seed, compliance=True)
        fit, _ = world.dataset(100, seed)
        held, _ = world.dataset(300, seed + 50, first_pose=10_001)
        geometric = evaluate(calibrate(nominal, fit, "sum").model, held).rmse_mm
        compliant = evaluate(calibrate(nominal, fit, "sum", model="compliance").model, held).rmse_mm
        ratios.append(geometric / compliant)
        assert compliant < 0.05                                # back near the tracker's noise
    assert min(ratios) >= 2.0, ratios


BENDS_2_TO_6 = JointCompliance(masses=OFF_AXIS_TOOL_MASSES)      # an IRB 2600 whose joints 2-6 bend




def test_default_compliant_joints_from_the_readings_reach_the_noise_floor(nominal) -> None:
    """Joints 2-6 bend: the default choice (from the readings) takes them all and its error
    against truth is the Cramér–Rao floor; the old default, shoulder and elbow, is >= 3x off."""
    for seed in (0, 1):
        world = make_world(nominal, seed=seed, compliance=BENDS_2_TO_6)
        fit, true_fit = world.dataset(100, seed)
        held, true_held = world.dataset(300, seed + 50, first_pose=10_001)
        assert (world.joint_deflection(fit.q)[:, 1:].std(axis=0) > 2e-5).all()   # all of 2-6 bend
        errors = {}
        for label, robot in (("default", nominal),
                             ("shoulder+elbow", replace(nominal, extra={**nominal.extra,
                                                                        "compliant_joints": [2, 3]}))):
            result = calibrate(robot, fit, "sum", model="compliance")
            errors[label] = float(np.sqrt(np.mean(np.sum(
                (point_positions(result.model, held.q, held.smr) - true_held) ** 2, axis=1))))
            if label == "default":
                assert result.model.compliance.joints == (1, 2, 3, 4, 5)
                floor = cramer_rao(world, result, fit, true_fit, held)
        assert errors["default"] <= 1.2 * floor, (errors, floor)
        assert errors["shoulder+elbow"] >= 3 * errors["default"], errors


def test_link_mass_model_from_the_robot_file(nominal, tmp_path: Path) -> None:
    """With masses in the robot file one compliance per joint is identified instead."""
    world = make_world(nominal, seed=2, compliance=True)
    text = ROBOT.read_text() + "links:\n" + "".join(
        f"  - {{mass: {m}, com: [0, 0, 0]}}\n" for m in (70, 30, 25, 12, 5, 3))
    path = tmp_path / "irb2600-masses.yaml"
    path.write_text(text)
    with_masses = load_robot(path)
    assert compliance_for(with_masses).kind == "masses"
    fit, _ = world.dataset(100, 2)
    held, _ = world.dataset(300, 60, first_pose=10_001)
    result = calibrate(with_masses, fit, "sum", model="compliance")
    assert result.model.compliance.kind == "masses"
    assert {"comp.j2", "comp.j3"} <= set(result.identified)
    geometric = evaluate(calibrate(nominal, fit, "sum").model, held).rmse_mm
    assert evaluate(result.model, held).rmse_mm < geometric / 2


def test_calibrated_compliance_round_trips_through_calibration_yaml(nominal, tmp_path: Path) -> None:
    world = make_world(nominal, seed=3, compliance=True)
    fit, _ = world.dataset(60, 3)
    result = calibrate(nominal, fit, "sum", model="compliance")
    write_result(result, tmp_path / "calibration.yaml")
    loaded = load_calibrated_model(tmp_path / "calibration.yaml")
    assert loaded.compliance is not None and loaded.compliance.kind == "lumped"
    expected = point_positions(result.model, fit.q, fit.smr)
    assert np.abs(point_positions(loaded, fit.q, fit.smr) - expected).max() < 1e-9
    doc = yaml.safe_load((tmp_path / "calibration.yaml").read_text())
    assert doc["robot"]["compliance"]["joints"] == [2, 3, 4, 5, 6]     # chosen from the readings


def test_bad_compliance_block_names_its_line(nominal, tmp_path: Path) -> None:
    path = tmp_path / "robot.yaml"
    path.write_text(ROBOT.read_text() + "compliance: {model: lumped, joints: [2], coefficients: {nope: 1}}\n")
    with pytest.raises(Exception) as err:
        robot_from_yaml(load_located(path))
    assert f"{path}:" in str(err.value) and "nope" in str(err.value)


@pytest.mark.parametrize("loss", ["outlier", "huber", "cauchy"])
def test_robust_loss_keeps_the_noise_floor_under_mislocks(nominal, loss: str) -> None:
    """2 % of readings mis-locked by a few mm: least squares is pulled >= 3x above the noise
    floor on held-out poses; the robust loss stays within 1.5x and names the bad readings."""
    for seed in (0, 1):
        world = make_world(nominal, seed=seed, noise=TrackerNoise(mislock_rate=0.02))
        clean = make_world(nominal, seed=seed)
        fit, true_fit = world.dataset(100, seed)
        held, _ = clean.dataset(300, seed + 50, first_pose=10_001)      # judged on clean readings
        floor = floor_mm(clean, true_fit, 33)
        plain = evaluate(calibrate(nominal, fit, "sum", loss="linear").model, held).rmse_mm
        robust = calibrate(nominal, fit, "sum", loss=loss)
        assert plain >= 3 * floor, (plain, floor)
        assert evaluate(robust.model, held).rmse_mm <= 1.5 * floor
        gross = np.linalg.norm(fit.xyz - true_fit, axis=1) > 0.5
        flagged = {(d.pose, d.smr - 1) for d in robust.solver.robust.downweighted}
        assert {(int(p), int(s)) for p, s in zip(fit.pose[gross], fit.smr[gross])} <= flagged
        assert len(flagged) <= 2 * gross.sum() + 2


def test_robust_minimax_runs_on_the_trusted_readings(nominal) -> None:
    world = make_world(nominal, seed=5, noise=TrackerNoise(mislock_rate=0.02))
    fit, _ = world.dataset(100, 5)
    held, _ = make_world(nominal, seed=5).dataset(300, 55, first_pose=10_001)
    result = calibrate(nominal, fit, "minimax", loss="cauchy")
    plain = calibrate(nominal, fit, "minimax", loss="linear")
    assert result.solver.converged and len(result.solver.minimax.active_set) >= 1
    # the fit metrics still count the mis-locked readings; on clean held-out poses it is good
    assert evaluate(result.model, held).rmse_mm < 0.05 < evaluate(plain.model, held).rmse_mm


def cramer_rao(world, result, fit, true_fit, held) -> float:
    """The Cramér–Rao floor of ``result`` on ``held`` under ``world``'s tracker noise."""
    return cramer_rao_rms_mm(result.model, result.identified, fit, world.noise.sigma_mm(true_fit), held)


@pytest.mark.parametrize("group", [1, 3, 6])
def test_row_norms_are_numpys_to_the_bit(group: int) -> None:
    """The robust weights compare these norms with a cut-off: they are np.linalg.norm's, bit for bit."""
    rng = np.random.default_rng(group)
    r = rng.normal(size=(5000, group)) * rng.uniform(1e-4, 1e2, size=(5000, 1))
    assert np.array_equal(row_norms(r), np.linalg.norm(r, axis=1))
