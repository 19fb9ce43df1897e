"""The Pinocchio model and the URDF export reproduce solver.kinematics exactly.

Pinocchio is an independent implementation of the chain, so agreement to 1e-9 mm checks both the
DH / MDH split into joint placements and the solver's own forward kinematics. Robots are perturbed
so that every parameter (and every beta, declared or not) is nonzero and off nominal; the nominal
robot is checked too because its joint 2 placement sits exactly at the rpy singularity (pitch -90°).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from solver import kinematics
from solver.model import RobotModel, se3_exp
from solver.robotfile import load_robot
from solver.pinocchio_model import build_pinocchio, pinocchio_flange_poses, pinocchio_smr_positions
from solver.urdf import robot_to_urdf, write_urdf

ROBOT_FILE = Path(__file__).resolve().parents[1] / "plans" / "robots" / "irb2600.yaml"
N_POSES = 200


def perturbed(convention: str, n_smrs: int, seed: int) -> RobotModel:
    """IRB 2600 ~3 m from the tracker, rotated, with every parameter moved off nominal."""
    rng = np.random.default_rng(seed)
    robot = load_robot(ROBOT_FILE)
    robot = dataclasses.replace(robot, convention=convention).with_smrs(robot.smrs[:n_smrs])
    robot = robot.with_base(se3_exp(np.array([0.4, -0.7, 2.1]), np.array([2400.0, -1500.0, 900.0])))
    robot = robot.retract(rng.normal(0.0, 1e-2, len(robot.parameter_names())))
    # beta on every joint, not only the declared one, exercises the whole elementary chain
    return dataclasses.replace(robot, beta=robot.beta + rng.normal(0.0, 1e-2, robot.n_joints))


def joint_samples(robot: RobotModel, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(robot.limits[:, 0], robot.limits[:, 1], (N_POSES, robot.n_joints))


def urdf_smr_positions(urdf: str, n_smrs: int, q: np.ndarray) -> np.ndarray:
    """SMR positions (N, k, 3) in mm from a URDF loaded by Pinocchio's own parser."""
    model = pin.buildModelFromXML(urdf)
    data = model.createData()
    ids = [model.getFrameId(f"smr{k + 1}", pin.FrameType.BODY) for k in range(n_smrs)]
    assert all(i < model.nframes for i in ids)
    out = np.empty((q.shape[0], n_smrs, 3))
    for m, qm in enumerate(q):
        pin.framesForwardKinematics(model, data, qm)
        out[m] = [data.oMf[i].translation for i in ids]
    return out * 1000.0


CASES = [pytest.param(c, k, id=f"{c}-{k}smr") for c in ("dh", "mdh") for k in (1, 3)]


@pytest.mark.parametrize("convention,n_smrs", CASES)
def test_pinocchio_model_matches_kinematics(convention: str, n_smrs: int) -> None:
    robot = perturbed(convention, n_smrs, seed=1)
    assert np.all(robot.a != 0) and np.all(robot.d != 0) and np.all(robot.beta != 0)
    q = joint_samples(robot, seed=2)
    rp = build_pinocchio(robot)
    assert rp.model.nq == robot.n_joints and len(rp.smr_frames) == n_smrs
    np.testing.assert_allclose(pinocchio_smr_positions(rp, q), kinematics.smr_positions(robot, q),
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose(pinocchio_flange_poses(rp, q), kinematics.flange_poses(robot, q),
                               rtol=0, atol=1e-9)
    np.testing.assert_array_equal(rp.model.lowerPositionLimit, robot.limits[:, 0])
    np.testing.assert_array_equal(rp.model.upperPositionLimit, robot.limits[:, 1])


@pytest.mark.parametrize("convention,n_smrs", CASES)
def test_urdf_round_trip(convention: str, n_smrs: int) -> None:
    robot = perturbed(convention, n_smrs, seed=3)
    q = joint_samples(robot, seed=4)
    urdf = robot_to_urdf(robot)
    np.testing.assert_allclose(urdf_smr_positions(urdf, n_smrs, q), kinematics.smr_positions(robot, q),
                               rtol=0, atol=1e-6)
    model = pin.buildModelFromXML(urdf)
    assert [model.names[j] for j in range(1, model.njoints)] == [f"joint{i + 1}" for i in range(robot.n_joints)]
    np.testing.assert_array_equal(model.lowerPositionLimit, robot.limits[:, 0])
    np.testing.assert_array_equal(model.upperPositionLimit, robot.limits[:, 1])


@pytest.mark.parametrize("convention", ["dh", "mdh"])
def test_urdf_nominal_robot_at_rpy_singularity(convention: str) -> None:
    robot = dataclasses.replace(load_robot(ROBOT_FILE), convention=convention)
    q = joint_samples(robot, seed=5)
    got = urdf_smr_positions(robot_to_urdf(robot), robot.n_smrs, q)
    np.testing.assert_allclose(got, kinematics.smr_positions(robot, q), rtol=0, atol=1e-6)


def test_urdf_without_tracker_is_in_base_frame(tmp_path: Path) -> None:
    robot = perturbed("dh", 3, seed=6)
    q = joint_samples(robot, seed=7)
    path = write_urdf(robot, tmp_path / "robot.urdf", include_tracker=False)
    urdf = path.read_text(encoding="utf-8")
    assert "tracker" not in urdf
    in_base = urdf_smr_positions(urdf, robot.n_smrs, q)
    in_tracker = in_base @ robot.base[:3, :3].T + robot.base[:3, 3]
    np.testing.assert_allclose(in_tracker, kinematics.smr_positions(robot, q), rtol=0, atol=1e-6)
