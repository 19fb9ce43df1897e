"""The simulated world: tracker noise statistics, keyed determinism, error magnitudes, gravity sag
and the data-set files. Real computations throughout, no mocks."""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.special import chdtri, ndtri   # chi-square / normal quantiles (light imports)

from drivers.sim.world import (JointCompliance, SimWorld, TrackerNoise, clearance_ok, make_world,
                               sampling_box, write_dataset)
from solver.kinematics import smr_positions
from solver.measurements import read_measurements
from solver.model import RobotModel
from solver.robotfile import load_robot

ROBOT = Path(__file__).resolve().parents[1] / "plans" / "robots" / "irb2600.yaml"
WORLD_SEED = 11                      # the conftest `world` fixture's seed


# ---------------------------------------------------------------------------------- (a) noise

def test_sigma_follows_the_vantage_spec() -> None:
    noise = TrackerNoise()
    pts = np.array([[0.0, 0, 0], [1000.0, 0, 0], [0, 3000.0, 0], [0, 0, -4000.0]])
    assert np.allclose(noise.sigma_mm(pts), [0.010, 0.0125, 0.0175, 0.020])


def test_noise_per_axis_std_and_mean_match_the_model(world: SimWorld) -> None:
    q = np.radians([20.0, 30.0, -20.0, 40.0, 50.0, 60.0])
    k = 4000
    xyz, sigma = world.measure_many(np.full(k, 5), np.zeros(k, int), q, attempts=np.arange(k))
    truth = world.true_points(q[None, :], [0])[0]
    expected = world.noise.sigma_mm(truth[None])[0]
    assert np.allclose(sigma, expected)
    d = np.linalg.norm(truth)
    assert expected == pytest.approx(0.010 + 2.5e-6 * d)
    err = xyz - truth
    # (k-1) s^2 / sigma^2 ~ chi2(k-1): two-sided 99.9 % band, per axis
    lo, hi = chdtri(k - 1, [0.9995, 0.0005])           # upper-tail inverse: lo, hi
    ratio = (k - 1) * err.var(axis=0, ddof=1) / expected**2
    assert np.all((lo < ratio) & (ratio < hi)), ratio / (k - 1)
    # unbiased: |mean| below the 99.9 % normal quantile of sigma / sqrt(k)
    assert np.all(np.abs(err.mean(axis=0)) < ndtri(0.9995) * expected / math.sqrt(k))
    # isotropic: axes uncorrelated
    corr = np.corrcoef(err.T)[np.triu_indices(3, 1)]
    assert np.all(np.abs(corr) < 4.0 / math.sqrt(k))


# ---------------------------------------------------------------------------- (b) determinism

def test_a_reading_depends_only_on_its_key(nominal: RobotModel) -> None:
    q = np.radians([[10.0, 20, -30, 40, -50, 60], [-60.0, 40, 10, -20, 30, 5]])
    first = make_world(nominal, seed=3)
    a, sa = first.measure(7, 1, q[0], attempt=2)
    for pose in range(20):                       # unrelated traffic in between
        first.measure(pose, pose % 3, q[1])
    b, sb = first.measure(7, 1, q[0], attempt=2)
    fresh = make_world(nominal, seed=3)          # a resumed campaign: a new process, same seed
    c, sc = fresh.measure(7, 1, q[0], attempt=2)
    assert np.array_equal(a, b) and np.array_equal(a, c) and sa == sb == sc
    other_attempt, _ = first.measure(7, 1, q[0], attempt=3)
    other_seed, _ = make_world(nominal, seed=4).measure(7, 1, q[0], attempt=2)
    assert not np.allclose(a, other_attempt, atol=1e-9)
    assert not np.allclose(a, other_seed, atol=1e-9)


def test_measure_many_equals_measure_row_by_row(world: SimWorld) -> None:
    rng = np.random.default_rng(5)
    q = world.random_configurations(12, rng)
    pose = rng.integers(0, 1000, 12)
    smr = rng.integers(0, 3, 12)
    attempt = rng.integers(0, 4, 12)
    xyz, sigma = world.measure_many(pose, smr, q, attempt)
    for m in range(12):
        one, s = world.measure(int(pose[m]), int(smr[m]), q[m], int(attempt[m]))
        assert np.array_equal(one, xyz[m]) and s == sigma[m]
    # order of the rows does not matter either
    back, _ = world.measure_many(pose[::-1], smr[::-1], q[::-1], attempt[::-1])
    assert np.array_equal(back, xyz[::-1])


def test_world_is_deterministic_from_its_seed(nominal: RobotModel) -> None:
    a, b = make_world(nominal, 21), make_world(nominal, 21)
    assert np.array_equal(a.true.base, b.true.base)
    assert np.array_equal(a.true.parameter_vector(), b.true.parameter_vector())
    assert not np.array_equal(a.true.base, make_world(nominal, 22).true.base)
    da, ta = a.dataset(5, 9)
    db, tb = b.dataset(5, 9)
    assert np.array_equal(da.xyz, db.xyz) and np.array_equal(ta, tb) and np.array_equal(da.q, db.q)


# ------------------------------------------------------------------------- (c) errors, tracker

def test_true_model_differs_from_nominal_by_the_intended_amounts(nominal: RobotModel) -> None:
    lengths, angles, smrs = [], [], []
    for seed in range(10):
        w = make_world(nominal, seed)
        lengths += list(w.true.a - nominal.a) + list(w.true.d - nominal.d)
        angles += list(w.true.theta - nominal.theta) + list(w.true.alpha - nominal.alpha)
        angles += list((w.true.beta - nominal.beta)[nominal.has_beta])
        assert np.array_equal(w.true.beta[~nominal.has_beta], nominal.beta[~nominal.has_beta])
        smrs += list((w.true.smrs - nominal.smrs).ravel())
    rms = lambda v: float(np.sqrt(np.mean(np.square(v))))  # noqa: E731
    assert 0.4 < rms(lengths) < 0.6                       # 120 draws of N(0, 0.5 mm)
    assert 0.04 < math.degrees(rms(angles)) < 0.06        # 130 draws of N(0, 0.05 deg)
    assert 0.15 < rms(smrs) < 0.25                        # 90 draws of N(0, 0.2 mm)
    assert np.array_equal(w.true.limits, nominal.limits)


def test_tracker_stands_three_metres_away_looking_at_the_robot(nominal: RobotModel) -> None:
    for seed in range(5):
        w = make_world(nominal, seed)
        B = w.true.base
        R = B[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
        assert np.allclose(B[3], [0, 0, 0, 1])
        where = w.tracker_position_base()
        assert np.linalg.norm(where) == pytest.approx(3000.0, rel=1e-9)
        assert 500.0 < where[2] < 2000.0                  # about mid-workspace height
        angle = math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
        assert angle > 1.0                                # a real rotation, not identity
        # the robot base is in front of the tracker: within +-35 deg of its x axis, horizontally
        base_in_tracker = B[:3, 3]
        bearing = math.degrees(math.atan2(base_in_tracker[1], base_in_tracker[0]))
        assert abs(bearing) < 35.0
        # and the tracker is at the origin of its frame, so sigma uses tracker->SMR distance
        assert np.allclose(B[:3, :3] @ where + B[:3, 3], 0.0, atol=1e-9)


def test_random_configurations_respect_limits_and_clearance(world: SimWorld) -> None:
    q = world.random_configurations(500, np.random.default_rng(1))
    lo, hi = sampling_box(world.nominal)
    assert q.shape == (500, 6)
    assert np.all(q >= lo) and np.all(q <= hi)
    assert np.all(q[:, 3] >= -math.pi) and np.all(q[:, 3] <= math.pi)      # +-400 deg wrist clipped
    assert np.all(q[:, 1] >= math.radians(-90)) and np.all(q[:, 1] <= math.radians(150))
    assert clearance_ok(world.nominal, q).all()
    p = smr_positions(replace(world.nominal, base=np.eye(4)), q)
    assert (p[..., 2] >= 0).all()
    assert not ((np.hypot(p[..., 0], p[..., 1]) < 300) & (p[..., 2] < 445)).any()
    # the check does reject something: the wrist folded into the base column, the arm in the floor
    bad = np.radians([[0.0, -40.0, 75.0, 0.0, 90.0, 0.0], [0.0, 150.0, 0.0, 0.0, 0.0, 0.0]])
    assert not clearance_ok(world.nominal, bad).any()
    assert clearance_ok(world.nominal, np.zeros((1, 6))).all()   # the home pose is fine


def test_dataset_layout(world: SimWorld) -> None:
    data, truth = world.dataset(8, 2, smrs=[0, 2])
    assert len(data) == 16 and truth.shape == (16, 3)
    assert list(data.pose_ids()) == list(range(1, 9))
    assert list(data.smr[:4]) == [0, 2, 0, 2]
    assert np.abs(data.xyz - truth).max() < 0.2           # tracker noise only, ~20 um sigma
    assert np.allclose(truth, world.true_smr_positions(data.q)[np.arange(16), data.smr], atol=1e-9)


# ------------------------------------------------------------------------------ (d) compliance

def test_no_compliance_means_no_deflection(world: SimWorld) -> None:
    q = world.random_configurations(20, np.random.default_rng(3))
    assert world.compliance is None
    assert np.array_equal(world.joint_deflection(q), np.zeros_like(q))
    assert np.array_equal(world.true_smr_positions(q), smr_positions(world.true, q))


def test_gravity_sag_is_small_and_grows_with_reach(nominal: RobotModel) -> None:
    w = make_world(nominal, seed=11, compliance=True)
    assert isinstance(w.compliance, JointCompliance)
    outstretched = np.radians([[0.0, 90.0, -90.0, 0.0, 0.0, 0.0]])   # upper arm and forearm level
    folded = np.radians([[0.0, 0.0, -90.0, 0.0, 0.0, 0.0]])          # both pointing up
    local = replace(w.true, base=np.eye(4))
    reach = lambda q: float(np.hypot(*smr_positions(local, q)[0, 0, :2]))  # noqa: E731
    assert reach(outstretched) > 2000.0 > 500.0 > reach(folded)
    d_out = np.abs(w.joint_deflection(outstretched)[0])
    d_fold = np.abs(w.joint_deflection(folded)[0])
    assert 1e-5 < d_out.max() < 1e-3
    assert np.linalg.norm(d_out) > 2.0 * np.linalg.norm(d_fold)
    assert d_out[0] < 1e-12                                # joint 1 axis is vertical: no torque
    # over the workspace the sag stays in the realistic 0.01..0.05 deg band at its worst
    q = w.random_configurations(500, np.random.default_rng(4))
    worst = math.degrees(np.abs(w.joint_deflection(q)).max())
    assert 0.01 < worst < 0.05
    # and it reaches the tracker: the sagging arm's SMRs move by a fraction of a mm to a few mm
    rigid = smr_positions(w.true, q)
    shift = np.linalg.norm(w.true_smr_positions(q) - rigid, axis=-1)
    assert 0.05 < shift.max() < 3.0


def test_gravity_follows_the_robot_base_not_the_tracker(nominal: RobotModel) -> None:
    """The torque is a property of the arm: re-placing the tracker must not change it."""
    comp = JointCompliance()
    q = make_world(nominal, 0).random_configurations(10, np.random.default_rng(0))
    a = comp.deflection(make_world(nominal, 5).true, q)
    b = comp.deflection(make_world(nominal, 5).true.with_base(np.eye(4)), q)
    assert np.allclose(a, b, rtol=1e-9, atol=1e-15)


# ------------------------------------------------------------------------------------ (e) files

def test_write_dataset_round_trips(tmp_path: Path, nominal: RobotModel) -> None:
    w = make_world(nominal, seed=8, compliance=True)
    data, _ = w.dataset(10, 4)
    write_dataset(w, data, tmp_path / "sim")
    robot = load_robot(tmp_path / "sim" / "robot.yaml")
    truth = load_robot(tmp_path / "sim" / "truth.yaml")
    back = read_measurements(tmp_path / "sim" / "measurements.csv", robot)
    assert np.array_equal(back.pose, data.pose) and np.array_equal(back.smr, data.smr)
    assert np.allclose(back.q, data.q, rtol=0, atol=1e-12)
    assert np.allclose(back.xyz, data.xyz, rtol=0, atol=1e-6)
    assert not robot.base_given and truth.base_given
    assert np.allclose(truth.base, w.true.base, atol=1e-12)
    for key in ("a", "d", "theta", "alpha", "beta", "smrs", "limits"):
        assert np.allclose(getattr(robot, key), getattr(w.nominal, key), atol=1e-12), key
        assert np.allclose(getattr(truth, key), getattr(w.true, key), atol=1e-12), key
    assert list(robot.has_beta) == list(nominal.has_beta) == list(truth.has_beta)
    sim = truth.extra["sim"]
    assert sim["seed"] == 8 and sim["compliance"] is True
    assert sim["noise"]["constant_um"] == pytest.approx(10.0)
    assert sim["noise"]["proportional_um_per_m"] == pytest.approx(2.5)
    for name in ("robot.yaml", "truth.yaml"):
        text = (tmp_path / "sim" / name).read_text()
        assert text.startswith("# ")
        assert isinstance(yaml.safe_load(text), dict)
    assert "sim" not in robot.extra
