"""The robot model as a Pinocchio model: an independent check of ``solver.kinematics`` and the
source of the URDF export.

Pinocchio works in metres and radians; this module converts from and to the solver's millimetres
at its boundary. Layout of the model (the URDF export in ``solver.urdf`` has the same one):

* the universe frame is the tracker frame;
* frame ``base_link`` sits at the tracker<-base matrix ``robot.base`` (folded into joint 1's
  placement, since Pinocchio's universe joint cannot carry a placement);
* joints ``joint1``..``jointN`` are revolute about their local z; the configuration ``q`` is the
  controller reading in radians (the ``theta`` offsets live in the placements);
* frame ``flange`` (on the last joint) is the flange frame of docs/design.md, and frames
  ``smr1``..``smrK`` are the SMRs in it.

Each joint transform of docs/design.md is split at its joint rotation ``Rz(q_i)``:

  dh:  T_i = Rz(theta_i) · Rz(q_i) · F_i,        F_i = Tz(d_i) · Tx(a_i) · Rx(alpha_i) · Ry(beta_i)
       placement_i = F_{i-1} · Rz(theta_i)  (F_0 = I),              flange = F_n
  mdh: T_i = M_i · Rz(q_i) · Tz(d_i),            M_i = Rx(alpha_i) · Tx(a_i) · Ry(beta_i) · Rz(theta_i)
       placement_i = Tz(d_{i-1}) · M_i       (d_0 = 0),             flange = Tz(d_n)

and placement_1 is additionally preceded by ``robot.base``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from solver.model import RobotModel

MM_PER_M = 1000.0
# Placeholders: the calibration cell never uses dynamics, but Pinocchio and URDF want bounds.
EFFORT_PLACEHOLDER = 1000.0    # N·m
VELOCITY_PLACEHOLDER = 3.0     # rad/s


def _rot(axis: int, angle: float) -> np.ndarray:
    """Homogeneous rotation (4, 4) about local ``axis`` (0 x, 1 y, 2 z) by ``angle`` rad."""
    c, s = np.cos(angle), np.sin(angle)
    out = np.eye(4)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    out[i, i] = c
    out[j, j] = c
    out[i, j] = -s
    out[j, i] = s
    return out


def _trans(axis: int, length: float) -> np.ndarray:
    """Homogeneous translation (4, 4) along local ``axis`` by ``length`` (any unit)."""
    out = np.eye(4)
    out[axis, 3] = length
    return out


@dataclass(frozen=True)
class ChainPlacements:
    """The fixed transforms of the chain, in mm (the split described in the module docstring)."""

    base: np.ndarray     # (4, 4) tracker <- base
    joints: np.ndarray   # (n, 4, 4) placement of joint i in the frame of joint i-1 (joint 0 = base)
    flange: np.ndarray   # (4, 4) flange in the frame of joint n


def chain_placements(robot: RobotModel) -> ChainPlacements:
    """Split the DH / MDH chain into joint placements so any tree-based tool can rebuild it."""
    n = robot.n_joints
    joints = np.empty((n, 4, 4))
    if robot.convention == "dh":
        prev = np.eye(4)
        for i in range(n):
            joints[i] = prev @ _rot(2, robot.theta[i])
            prev = _trans(2, robot.d[i]) @ _trans(0, robot.a[i]) @ _rot(0, robot.alpha[i]) @ _rot(1, robot.beta[i])
        flange = prev
    elif robot.convention == "mdh":
        prev_d = 0.0
        for i in range(n):
            joints[i] = (_trans(2, prev_d) @ _rot(0, robot.alpha[i]) @ _trans(0, robot.a[i])
                         @ _rot(1, robot.beta[i]) @ _rot(2, robot.theta[i]))
            prev_d = robot.d[i]
        flange = _trans(2, prev_d)
    else:
        raise ValueError(f"unknown convention {robot.convention!r}")
    return ChainPlacements(base=np.array(robot.base, dtype=float), joints=joints, flange=flange)


def to_se3_m(matrix_mm: np.ndarray) -> pin.SE3:
    """A homogeneous matrix in mm as a Pinocchio SE3 in metres."""
    matrix_mm = np.asarray(matrix_mm, dtype=float)
    return pin.SE3(matrix_mm[:3, :3].copy(), matrix_mm[:3, 3] / MM_PER_M)


def _smr_matrix(smr_mm: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, 3] = smr_mm
    return out


@dataclass(frozen=True)
class PinocchioRobot:
    """A Pinocchio model of a RobotModel with the ids of the frames the cell cares about."""

    model: pin.Model
    data: pin.Data
    flange_frame: int
    smr_frames: tuple[int, ...]

    @property
    def n_joints(self) -> int:
        return int(self.model.nq)


def build_pinocchio(robot: RobotModel) -> PinocchioRobot:
    """Build the Pinocchio model of ``robot`` (layout in the module docstring; metres inside)."""
    chain = chain_placements(robot)
    model = pin.Model()
    model.name = robot.name
    base_frame = model.addFrame(pin.Frame("base_link", 0, 0, to_se3_m(chain.base), pin.FrameType.OP_FRAME), False)
    parent_joint, parent_frame = 0, base_frame
    effort = np.array([EFFORT_PLACEHOLDER])
    velocity = np.array([VELOCITY_PLACEHOLDER])
    for i in range(robot.n_joints):
        placement = chain.joints[i] if i else chain.base @ chain.joints[0]
        lo, hi = robot.limits[i]
        parent_joint = model.addJoint(parent_joint, pin.JointModelRZ(), to_se3_m(placement), f"joint{i + 1}",
                                      effort, velocity, np.array([lo]), np.array([hi]))
        joint_frame = model.addJointFrame(parent_joint, parent_frame)
        parent_frame = model.addBodyFrame(f"link{i + 1}", parent_joint, pin.SE3.Identity(), joint_frame)
    flange = model.addFrame(pin.Frame("flange", parent_joint, parent_frame, to_se3_m(chain.flange),
                                      pin.FrameType.OP_FRAME), False)
    smrs = tuple(
        model.addFrame(pin.Frame(f"smr{k + 1}", parent_joint, flange,
                                 to_se3_m(chain.flange @ _smr_matrix(s)), pin.FrameType.OP_FRAME), False)
        for k, s in enumerate(robot.smrs))
    return PinocchioRobot(model=model, data=model.createData(), flange_frame=flange, smr_frames=smrs)


def _frame_placements(robot_pin: PinocchioRobot, q_rad: np.ndarray, frames: tuple[int, ...]) -> np.ndarray:
    """World (tracker) placements (N, len(frames), 4, 4) in mm; one FK call per pose (check path)."""
    q = np.atleast_2d(np.asarray(q_rad, dtype=float))
    if q.shape[1] != robot_pin.model.nq:
        raise ValueError(f"q has {q.shape[1]} joints, model has {robot_pin.model.nq}")
    model, data = robot_pin.model, robot_pin.data
    out = np.empty((q.shape[0], len(frames), 4, 4))
    for m, qm in enumerate(q):
        pin.forwardKinematics(model, data, qm)
        pin.updateFramePlacements(model, data)
        for j, f in enumerate(frames):
            out[m, j] = data.oMf[f].homogeneous
    out[..., :3, 3] *= MM_PER_M
    return out


def pinocchio_smr_positions(robot_pin: PinocchioRobot, q_rad: np.ndarray) -> np.ndarray:
    """Tracker-frame SMR positions (N, k, 3) in mm for joint readings ``q_rad`` (N, n) in radians."""
    return _frame_placements(robot_pin, q_rad, robot_pin.smr_frames)[..., :3, 3]


def pinocchio_flange_poses(robot_pin: PinocchioRobot, q_rad: np.ndarray) -> np.ndarray:
    """Tracker<-flange transforms (N, 4, 4), translation in mm, for ``q_rad`` (N, n) in radians."""
    return _frame_placements(robot_pin, q_rad, (robot_pin.flange_frame,))[:, 0]
