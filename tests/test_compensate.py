"""``cell compensate``: corrected joint targets, shown on the simulated robot against its truth.

The must-show: calibrate on a simulated campaign, correct nominal joint targets with the
calibrated model, command the corrected targets to the simulated robot driver, and measure where
the true robot's SMRs really are. They must land where the nominal model meant them to, within
the calibrated model's own held-out accuracy, and far better than the uncorrected targets.

Points are compared in the tracker frame through the calibration's base, at the calibrated SMR
positions: the base rotation about z (j1.theta) and the flange frame's offset along and about z6
(j6.d, j6.theta, ...) are not observable from tracker data, so "the robot base frame" and "the
flange" of any calibration are defined by its base matrix and SMRs (docs/compensation.md).
"""
from __future__ import annotations

import csv
import io
import math
import shutil
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cell.cli import main
from drivers.registry import DriverContext
from drivers.sim.robot import SimRobot
from drivers.sim.scene import SimScene
from drivers.sim.world import make_world, sample_configurations
from solver.calibrate import calibrate
from solver.compensation import (TOL_MM, TOL_RAD, compensate_joints, compensate_poses, flange_frames,
                                 base_frame, singularity_margin)
from solver.kinematics import flange_poses, smr_positions
from solver.result import write_result

REPO = Path(__file__).resolve().parents[1]
ROBOT = REPO / "plans" / "robots" / "irb2600.yaml"
SEED = 11
N_TARGETS = 200
MIN_MARGIN = 50.0           # mm/rad: targets a controller would run (away from singularities)


def rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.asarray(e) ** 2)))


def well_conditioned(model, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` random in-limit configurations with a singularity margin of at least MIN_MARGIN."""
    q = sample_configurations(model, 3 * n, rng)
    q = q[singularity_margin(model, q) >= MIN_MARGIN]
    assert len(q) >= n
    return q[:n]


@pytest.fixture(scope="module")
def calibrated_world(nominal):
    """A simulated robot, and its calibration from a 100-pose campaign (sum method)."""
    world = make_world(nominal, SEED)
    data, _ = world.dataset(100, SEED)
    return world, calibrate(nominal, data, "sum")


def write_csv(path: Path, header: list[str], rows: list[list[object]]) -> Path:
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    path.write_text(out.getvalue(), encoding="utf-8")
    return path


def read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    rows = list(csv.reader(io.StringIO(path.read_text(encoding="utf-8"))))
    return rows[0], np.array([[float(v) for v in r] for r in rows[1:]])


# --------------------------------------------------------------------------------- must show

def test_corrected_targets_reach_the_desired_points_on_the_simulated_robot(nominal, calibrated_world):
    world, result = calibrated_world
    cal = result.model
    q = well_conditioned(nominal, N_TARGETS, np.random.default_rng(100 + SEED))
    start = time.perf_counter()
    sol = compensate_joints(nominal, cal, q)
    solve_s = time.perf_counter() - start
    assert sol.converged.all() and sol.within_limits.all()
    assert sol.position_error_mm.max() <= TOL_MM and sol.rotation_error_rad.max() <= TOL_RAD
    # the calibrated flange frame now is where the nominal model puts it, to ~1e-9 mm
    F_cal = flange_poses(base_frame(cal), sol.q)
    F_nom = flange_poses(base_frame(nominal), q)
    assert np.abs(F_cal - F_nom).max() < 1e-8

    # command the corrected targets to the simulated robot driver; see where the SMRs truly are
    robot = SimRobot(DriverContext(robot=nominal, scene=SimScene(world)))
    robot.connect()
    readings = np.array([robot.move_to(np.degrees(row), timeout_s=600.0) for row in sol.q])
    robot.close()
    reached = world.true_smr_positions(np.radians(readings))           # (N, 3, 3) tracker frame
    desired = smr_positions(replace(nominal, base=cal.base, smrs=cal.smrs), q)
    uncorrected = world.true_smr_positions(q)
    # the calibrated model's own accuracy vs truth on held-out poses of the same kind
    q_held = well_conditioned(nominal, 300, np.random.default_rng(200 + SEED))
    held = np.linalg.norm(smr_positions(cal, q_held) - world.true_smr_positions(q_held), axis=2)

    e_corr = np.linalg.norm(reached - desired, axis=2)
    e_unc = np.linalg.norm(uncorrected - desired, axis=2)
    print(f"\ncompensation: {N_TARGETS} targets solved in {solve_s * 1e3:.0f} ms ({sol.iterations} iterations), "
          f"largest correction {np.degrees(np.abs(sol.q - q)).max():.3f} deg\n"
          f"  corrected targets on the sim robot: RMS {rms(e_corr) * 1e3:.1f} um, max {e_corr.max() * 1e3:.1f} um\n"
          f"  calibrated model, held-out poses:  RMS {rms(held) * 1e3:.1f} um, max {held.max() * 1e3:.1f} um "
          f"(ratio {rms(e_corr) / rms(held):.2f})\n"
          f"  uncorrected nominal targets:       RMS {rms(e_unc) * 1e3:.0f} um, max {e_unc.max() * 1e3:.0f} um "
          f"({rms(e_unc) / rms(e_corr):.0f}x worse)")
    assert rms(e_corr) <= 1.5 * rms(held)
    assert rms(e_unc) >= 20.0 * rms(e_corr)


def test_compliance_models_are_compensated_too(nominal):
    """A calibration that identified gravity compliance is inverted with its deflection."""
    world = make_world(nominal, SEED, compliance=True)
    data, _ = world.dataset(100, SEED)
    cal = calibrate(nominal, data, "sum", model="compliance").model
    q = well_conditioned(nominal, 100, np.random.default_rng(300 + SEED))
    sol = compensate_joints(nominal, cal, q)
    assert sol.converged.all()
    desired = smr_positions(replace(nominal, base=cal.base, smrs=cal.smrs), q)
    q_held = well_conditioned(nominal, 200, np.random.default_rng(400 + SEED))
    held = np.linalg.norm(smr_positions(cal, q_held) - world.true_smr_positions(q_held), axis=2)
    e_corr = np.linalg.norm(world.true_smr_positions(sol.q) - desired, axis=2)
    assert rms(e_corr) <= 1.5 * rms(held)


def test_poses_give_the_same_joints_as_the_nominal_targets(nominal, calibrated_world):
    _, result = calibrated_world
    q = well_conditioned(nominal, 50, np.random.default_rng(500 + SEED))
    by_joints = compensate_joints(nominal, result.model, q)
    by_poses = compensate_poses(result.model, flange_poses(base_frame(nominal), q), q)
    assert by_poses.converged.all()
    assert np.abs(by_poses.q - by_joints.q).max() < 1e-9


def test_jacobian_is_the_derivative_of_the_flange_frame(nominal):
    """The analytic joint Jacobian against central differences (position and spatial rotation)."""
    q = sample_configurations(nominal, 5, np.random.default_rng(1))
    R, t, J = flange_frames(nominal, q)
    h = 1e-6
    for i in range(nominal.n_joints):
        dq = np.zeros_like(q)
        dq[:, i] = h
        Rp, tp, _ = flange_frames(nominal, q + dq)
        Rm, tm, _ = flange_frames(nominal, q - dq)
        assert np.abs((tp - tm) / (2 * h) - J[:, :3, i]).max() < 1e-4
        W = np.einsum("nij,nkj->nik", Rp, Rm) / (2 * h)          # ~ I/(2h) + [w]x
        w = np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], axis=1)
        assert np.abs(w - J[:, 3:, i]).max() < 1e-6


# ---------------------------------------------------------------------------------------- CLI

@pytest.fixture()
def cal_dir(tmp_path, nominal, calibrated_world):
    """A data directory: calibration.yaml with the nominal robot.yaml beside it."""
    _, result = calibrated_world
    d = tmp_path / "data"
    d.mkdir()
    shutil.copy2(ROBOT, d / "robot.yaml")
    write_result(result, d / "calibration.yaml")
    return d


def test_cli_joints_and_poses(tmp_path, cal_dir, nominal, calibrated_world):
    _, result = calibrated_world
    q = well_conditioned(nominal, 20, np.random.default_rng(600 + SEED))
    joints = write_csv(tmp_path / "targets.csv", ["id", *[f"q{i + 1}" for i in range(6)]],
                       [[f"P{k}", *(repr(float(v)) for v in np.degrees(row))] for k, row in enumerate(q)])
    out = tmp_path / "corrected.csv"
    assert main(["compensate", str(cal_dir / "calibration.yaml"), "--joints", str(joints), "--out", str(out)]) == 0
    rows = list(csv.reader(io.StringIO(out.read_text(encoding="utf-8"))))
    assert rows[0] == ["id", "q1", "q2", "q3", "q4", "q5", "q6", "correction_deg", "position_error_mm",
                       "rotation_error_rad"]
    assert [r[0] for r in rows[1:]] == [f"P{k}" for k in range(len(q))]
    q_star = np.radians(np.array([[float(v) for v in r[1:7]] for r in rows[1:]]))
    expected = compensate_joints(nominal, result.model, np.radians(np.degrees(q)))
    assert np.abs(q_star - expected.q).max() < 1e-12
    assert max(float(r[8]) for r in rows[1:]) <= TOL_MM

    # the same targets as Cartesian flange poses, seeded with the nominal joints
    F = flange_poses(base_frame(nominal), q)
    from scipy.spatial.transform import Rotation
    rxyz = Rotation.from_matrix(F[:, :3, :3]).as_euler("xyz", degrees=True)
    poses = write_csv(tmp_path / "poses.csv", ["x", "y", "z", "rx", "ry", "rz", *[f"q{i + 1}" for i in range(6)]],
                      [[*(repr(float(v)) for v in F[k, :3, 3]), *(repr(float(v)) for v in rxyz[k]),
                        *(repr(float(v)) for v in np.degrees(q[k]))] for k in range(len(q))])
    out2 = tmp_path / "corrected-poses.csv"
    assert main(["compensate", str(cal_dir / "calibration.yaml"), "--poses", str(poses), "--out", str(out2)]) == 0
    _, table = read_csv(out2)
    assert np.abs(np.radians(table[:, 1:7]) - q_star).max() < 1e-9
    assert table[:, 0].tolist() == list(range(1, len(q) + 1))          # ids default to row numbers


def test_unreachable_target_is_bad_input_and_nothing_is_written(tmp_path, cal_dir, nominal, calibrated_world,
                                                                  capsys):
    """A target whose correction would need a joint past its limit is reported, never clipped."""
    _, result = calibrated_world
    lo, hi = np.degrees(nominal.limits[:, 0]), np.degrees(nominal.limits[:, 1])
    base_q = np.radians([20.0, 30.0, 10.0, 40.0, 60.0, 30.0])
    bad = None
    for i, bound in ((1, hi[1]), (1, lo[1]), (2, hi[2]), (4, hi[4]), (4, lo[4])):
        q = base_q.copy()
        q[i] = math.radians(bound)
        if not compensate_joints(nominal, result.model, q[None]).within_limits[0]:
            bad = (q, i)
            break
    assert bad is not None, "no target at a limit needs a correction past it"
    path = write_csv(tmp_path / "t.csv", [f"q{i + 1}" for i in range(6)],
                     [[repr(float(v)) for v in np.degrees(r)] for r in (base_q, bad[0])])
    bad = (3, bad[1])                                # file line 3: header, the good row, the bad one
    out = tmp_path / "out.csv"
    assert main(["compensate", str(cal_dir / "calibration.yaml"), "--joints", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{path}:{bad[0]}: q{bad[1] + 1}:" in err and "outside its limits" in err
    assert not out.exists()


@pytest.mark.parametrize("case", ["missing-column", "not-a-number", "outside-limits", "extra-joint"])
def test_bad_targets_name_file_line_and_column(tmp_path, cal_dir, capsys, case):
    header = [f"q{i + 1}" for i in range(6)]
    good = ["10", "20", "30", "40", "50", "60"]
    rows = [good, good[:]]
    line, field = 3, None
    if case == "missing-column":
        header, rows, line, field = header[:5], [r[:5] for r in rows], 1, "q6"
    elif case == "not-a-number":
        rows[1][2], field = "abc", "q3"
    elif case == "outside-limits":
        rows[1][2], field = "80", "q3"
    else:
        header, rows, line, field = header + ["q7"], [r + ["0"] for r in rows], 1, "q7"
    path = write_csv(tmp_path / "t.csv", header, rows)
    out = tmp_path / "out.csv"
    assert main(["compensate", str(cal_dir / "calibration.yaml"), "--joints", str(path), "--out", str(out)]) == 2
    assert f"{path}:{line}: {field}:" in capsys.readouterr().err
    assert not out.exists()


def test_nominal_model_is_required_and_checked(tmp_path, cal_dir, capsys):
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy2(cal_dir / "calibration.yaml", alone / "calibration.yaml")
    targets = write_csv(tmp_path / "t.csv", [f"q{i + 1}" for i in range(6)], [["10", "20", "30", "40", "50", "60"]])
    out = tmp_path / "out.csv"
    assert main(["compensate", str(alone / "calibration.yaml"), "--joints", str(targets), "--out", str(out)]) == 2
    assert "--nominal" in capsys.readouterr().err
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text(ROBOT.read_text(encoding="utf-8").replace("a: 900", "a: 1200"), encoding="utf-8")
    assert main(["compensate", str(alone / "calibration.yaml"), "--joints", str(targets), "--out", str(out),
                 "--nominal", str(wrong)]) == 2
    assert "joint 2 a differs" in capsys.readouterr().err
    assert main(["compensate", str(alone / "calibration.yaml"), "--joints", str(targets), "--out", str(out),
                 "--nominal", str(ROBOT)]) == 0
    assert out.exists()
