"""What each calibration method minimises, as residuals with their analytic Jacobian.

- points: the SMR position errors model - measured (the paper's F_i, summed over chosen SMRs);
- pose: per pose, the position error of the SMR triangle's centroid and its orientation error
  log(R_m^T R_c), weighted by the triangle's radius so that a rotation counts as the
  displacement it causes at the SMRs (the paper's condition 6, "minimize pose errors").
"""
from __future__ import annotations

import numpy as np

from solver.kinematics import identification_jacobian
from solver.lm import ResidualFn
from solver.measurements import Measurements
from solver.model import RobotModel
from solver.orientation import frame_rotation_jacobian, log_vector, triangle_frames


def point_residuals(data: Measurements) -> ResidualFn:
    q_pose, pose_of_row = data.joints_by_pose()
    approach = data.approach_by_pose()

    def fn(model: RobotModel, columns: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        p, J = identification_jacobian(model, q_pose, data.smr, pose_of_row, approach, columns)
        return (p - data.xyz).ravel(), J.reshape(-1, J.shape[2])
    return fn


def complete_poses(data: Measurements, n_smrs: int) -> tuple[np.ndarray, np.ndarray]:
    """Joints (N, n) and measured SMRs (N, n_smrs, 3) of the poses where every SMR was read."""
    _, q, xyz = data.pose_table(n_smrs)
    full = ~np.isnan(xyz).any(axis=(1, 2))
    return q[full], xyz[full]


def complete_approach(data: Measurements, n_smrs: int) -> np.ndarray:
    """The approach (N, n) of the poses ``complete_poses`` gives, in its order."""
    _, _, xyz = data.pose_table(n_smrs)
    return data.approach_table()[~np.isnan(xyz).any(axis=(1, 2))]


def pose_residuals(data: Measurements, n_smrs: int) -> ResidualFn:
    q, measured = complete_poses(data, n_smrs)
    if n_smrs != 3 or q.shape[0] == 0:
        raise ValueError("the pose method needs three SMRs read together at some poses")
    R_measured = triangle_frames(measured)
    approach = complete_approach(data, n_smrs)
    smr = np.tile(np.arange(3), q.shape[0])
    pose_of_row = np.repeat(np.arange(q.shape[0]), 3)

    def fn(model: RobotModel, columns: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        p, J = identification_jacobian(model, q, smr, pose_of_row, approach, columns)
        P = p.reshape(-1, 3, 3)
        Jp = J.reshape(-1, 9, J.shape[2])                      # (N, 9, P)
        weight = np.sqrt(((model.smrs - model.smrs.mean(axis=0)) ** 2).sum(axis=1).mean())
        R_model = triangle_frames(P)
        r_pos = P.mean(axis=1) - measured.mean(axis=1)
        r_rot = weight * log_vector(R_measured, R_model)
        J_pos = Jp.reshape(-1, 3, 3, J.shape[2]).mean(axis=1)
        J_rot = weight * np.einsum("nji,njk,nkp->nip", R_model, frame_rotation_jacobian(P), Jp)
        r = np.concatenate([r_pos, r_rot], axis=1).ravel()
        return r, np.concatenate([J_pos, J_rot], axis=1).reshape(-1, J.shape[2])
    return fn
