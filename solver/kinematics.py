"""Forward kinematics and the analytic identification Jacobian, for all poses at once.

Each joint's transform is a chain of five elementary motions (docs/design.md):
  dh:  Rz(theta + q) · Tz(d) · Tx(a) · Rx(alpha) · Ry(beta)
  mdh: Rx(alpha) · Tx(a) · Ry(beta) · Rz(theta + q) · Tz(d)
Walking the chain once per batch of poses gives every point and, at each elementary motion, its
axis and origin in the tracker frame. The derivative of a point p with respect to the motion's
parameter is then ``axis`` for a translation and ``axis x (p - origin)`` for a rotation — exact,
no finite differences.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from solver import joint_errors
from solver.model import RobotModel

# (parameter, kind, local axis) in chain order; kind "R" rotation, "T" translation
CHAINS: dict[str, tuple[tuple[str, str, int], ...]] = {
    "dh": (("theta", "R", 2), ("d", "T", 2), ("a", "T", 0), ("alpha", "R", 0), ("beta", "R", 1)),
    "mdh": (("alpha", "R", 0), ("a", "T", 0), ("beta", "R", 1), ("theta", "R", 2), ("d", "T", 2)),
}


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """u x v over the last axis, broadcasting (np.cross is several times slower on these)."""
    out = np.empty(np.broadcast_shapes(u.shape, v.shape))
    out[..., 0] = u[..., 1] * v[..., 2] - u[..., 2] * v[..., 1]
    out[..., 1] = u[..., 2] * v[..., 0] - u[..., 0] * v[..., 2]
    out[..., 2] = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
    return out


def _rotate_columns(cols: tuple[np.ndarray, np.ndarray, np.ndarray], axis: int,
                    angle: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Columns of R @ Rot(axis, angle) from the columns (each (N, 3)) of R: only two mix."""
    i, j = ((1, 2), (2, 0), (0, 1))[axis]
    c, s = np.cos(angle), np.sin(angle)
    if np.ndim(angle):
        c, s = c[:, None], s[:, None]
    out = list(cols)
    out[i] = c * cols[i] + s * cols[j]
    out[j] = c * cols[j] - s * cols[i]
    return out[0], out[1], out[2]


@dataclass(frozen=True)
class ChainFrames:
    """What one walk down the chain yields for N poses (all in the tracker frame).

    Axes and origins are stored motion-major, (n, 5, N, 3), so each motion's (N, 3) block is
    contiguous for the Jacobian; ``axes`` / ``origins`` give the pose-major view (N, n, 5, 3).
    """

    flange_R: np.ndarray       # (N, 3, 3)
    flange_t: np.ndarray       # (N, 3)
    motion_axes: np.ndarray    # (n, 5, N, 3) axis of each elementary motion of each joint
    motion_origins: np.ndarray # (n, 5, N, 3) a point on that axis
    joint_origins: np.ndarray  # (N, n + 1, 3) origin of frame i (0 = robot base)
    joint_axes: np.ndarray     # (N, n, 3) axis of joint i's rotation (for gravity torques)
    joint_pivots: np.ndarray   # (N, n, 3) a point on joint i's axis
    joint_R: np.ndarray        # (N, n, 3, 3) rotation of the frame after joint i (body i)
    deflection: np.ndarray | None = None   # (N, n) rad added to the readings (joint errors)
    error_design: np.ndarray | None = None # (N, n, C) Phi of the joint errors (deflection = Phi c)

    @property
    def axes(self) -> np.ndarray:
        return np.moveaxis(self.motion_axes, 2, 0)

    @property
    def origins(self) -> np.ndarray:
        return np.moveaxis(self.motion_origins, 2, 0)


def chain_frames(model: RobotModel, q: np.ndarray, approach: np.ndarray | None = None) -> ChainFrames:
    """Walk the kinematic chain for joint readings ``q`` (N, n) in radians, each approached from
    ``approach`` (N, n) (None: from itself; only backlash reads it). A model with joint errors
    (``solver.joint_errors``) walks it at the readings plus their deflection dq = Phi c, and
    first at the readings alone when a term (compliance) needs those frames; ``deflection`` and
    ``error_design`` record dq and Phi."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    if q.shape[1] != model.n_joints:
        raise ValueError(f"q has {q.shape[1]} joints, model has {model.n_joints}")
    terms = model.joint_errors
    if not terms:
        return _walk(model, q)
    if approach is not None:
        approach = np.atleast_2d(np.asarray(approach, dtype=float))
    phi = joint_errors.design(model, q, approach, _walk(model, q) if any(t.needs_frames for t in terms) else None)
    dq = phi @ np.concatenate([t.coefficients for t in terms])
    return replace(_walk(model, q + dq), deflection=dq, error_design=phi)


def _walk(model: RobotModel, q: np.ndarray) -> ChainFrames:
    n_pose, n = q.shape
    # columns of the running rotation, each (N, 3); arrays are never modified in place, so the
    # lists below can hold references instead of copies
    cols = (np.broadcast_to(model.base[:3, 0], (n_pose, 3)), np.broadcast_to(model.base[:3, 1], (n_pose, 3)),
            np.broadcast_to(model.base[:3, 2], (n_pose, 3)))
    t = np.broadcast_to(model.base[:3, 3], (n_pose, 3))
    axes, origins, joint_origins, joint_axes, pivots, rotations = [], [], [t], [], [], []
    chain = CHAINS[model.convention]
    for i in range(n):
        for key, kind, ax in chain:
            axes.append(cols[ax])
            origins.append(t)
            value = getattr(model, key)[i]
            if kind == "T":
                t = t + cols[ax] * value
            elif key == "theta":
                joint_axes.append(cols[ax])
                pivots.append(t)
                cols = _rotate_columns(cols, ax, value + q[:, i])
            else:
                cols = _rotate_columns(cols, ax, value)
        joint_origins.append(t)
        rotations.append(np.stack(cols, axis=2))
    shape = (n, len(chain), n_pose, 3)
    return ChainFrames(rotations[-1], np.ascontiguousarray(t),
                       np.stack(axes).reshape(shape), np.stack(origins).reshape(shape),
                       np.stack(joint_origins, axis=1), np.stack(joint_axes, axis=1),
                       np.stack(pivots, axis=1), np.stack(rotations, axis=1))


def flange_poses(model: RobotModel, q: np.ndarray, approach: np.ndarray | None = None) -> np.ndarray:
    """Tracker<-flange transforms (N, 4, 4) for joint readings ``q`` (N, n) in radians."""
    f = chain_frames(model, q, approach)
    out = np.zeros((f.flange_t.shape[0], 4, 4))
    out[:, :3, :3] = f.flange_R
    out[:, :3, 3] = f.flange_t
    out[:, 3, 3] = 1.0
    return out


def smr_positions(model: RobotModel, q: np.ndarray, approach: np.ndarray | None = None) -> np.ndarray:
    """Tracker-frame position of every SMR at every pose, (N, k, 3) mm."""
    f = chain_frames(model, q, approach)
    return f.flange_t[:, None, :] + np.einsum("nij,kj->nki", f.flange_R, model.smrs)


def point_positions(model: RobotModel, q: np.ndarray, smr: np.ndarray,
                    approach: np.ndarray | None = None) -> np.ndarray:
    """Position (M, 3) of SMR ``smr[m]`` (0-based) at joint readings ``q[m]`` (approached from
    ``approach[m]``, see ``chain_frames``)."""
    f = chain_frames(model, q, approach)
    return f.flange_t + np.einsum("mij,mj->mi", f.flange_R, model.smrs[np.asarray(smr)])


def identification_jacobian(model: RobotModel, q: np.ndarray, smr: np.ndarray,
                            pose_of_row: np.ndarray | None = None,
                            approach: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Points (M, 3) and their Jacobian (M, 3, P), columns in ``model.layout`` order.

    Row m is SMR ``smr[m]`` (0-based) at joint readings ``q[m]`` (radians), or at
    ``q[pose_of_row[m]]`` when given (the chain is then walked once per pose, not per reading);
    ``approach`` (like ``q``): where each configuration was approached from (backlash).
    Base columns are for the right perturbation B · [Exp(r) | t] that ``RobotModel.retract`` applies.
    """
    smr = np.asarray(smr)
    if pose_of_row is None:
        pose_of_row = np.arange(smr.shape[0])
    f = chain_frames(model, q, approach)
    n_pose, n_smr = f.flange_t.shape[0], model.n_smrs
    # everything on the (pose, SMR) grid, parameter-major; the readings are picked at the end
    p = f.flange_t[:, None, :] + np.einsum("pij,kj->pki", f.flange_R, model.smrs)     # (P, K, 3)
    layout = model.layout
    Jt = np.zeros((layout.size, n_pose, n_smr, 3))
    chain = CHAINS[model.convention]
    rot_cols, rot_motions, trans_cols, trans_motions = [], [], [], []
    for m, (key, kind, _) in enumerate(chain):
        cols, motions = layout.joint_columns[key], layout.joint_rows[key] * len(chain) + m
        if kind == "T":
            trans_cols.append(cols); trans_motions.append(motions)
        else:
            rot_cols.append(cols); rot_motions.append(motions)
    trans_c, trans_m = np.concatenate(trans_cols), np.concatenate(trans_motions)
    rot_c, rot_m = np.concatenate(rot_cols), np.concatenate(rot_motions)
    axes = f.motion_axes.reshape(-1, n_pose, 3)
    origins = f.motion_origins.reshape(-1, n_pose, 3)
    Jt[trans_c] = axes[trans_m][:, :, None, :]
    Jt[rot_c] = _cross(axes[rot_m][:, :, None, :], p[None] - origins[rot_m][:, :, None, :])
    base_R, base_t = model.base[:3, :3], model.base[:3, 3]
    Jt[layout.base_translation] = base_R.T[:, None, None, :]                           # d p / d t
    Jt[layout.base_rotation] = _cross(base_R.T[:, None, None, :], (p - base_t)[None])   # d p / d r
    for k, block in enumerate(layout.smr_blocks):
        Jt[block, :, k, :] = f.flange_R.transpose(2, 0, 1)                             # d p / d s_k
    if f.error_design is not None:
        # dq_i = Phi_i(q) c: d p / d c = (d p / d q_i) Phi_i, and d p / d q_i is joint i's theta column
        Jt[layout.joint_errors] = np.einsum("ipkx,pic->cpkx", Jt[layout.joint_columns["theta"]], f.error_design)
    rows = (pose_of_row, smr)
    return p[rows], np.moveaxis(Jt, 0, -1)[rows]


def smr_view_angles(model: RobotModel, q: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Angle (N, k) rad between each SMR's normal (``normals`` (k, 3), flange frame) and the line
    from the SMR to the tracker, which sits at the tracker-frame origin. An SMR can be measured
    only while this is within its acceptance angle."""
    f = chain_frames(model, q)
    p = f.flange_t[:, None, :] + np.einsum("nij,kj->nki", f.flange_R, model.smrs)
    n = np.einsum("nij,kj->nki", f.flange_R, normals / np.linalg.norm(normals, axis=1, keepdims=True))
    to_tracker = -p / np.linalg.norm(p, axis=2, keepdims=True)
    return np.arccos(np.clip(np.sum(n * to_tracker, axis=2), -1.0, 1.0))
