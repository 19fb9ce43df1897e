"""What each calibration method minimises, as residuals with their analytic Jacobian.

- points: the SMR position errors model - measured (the paper's F_i, summed over chosen SMRs);
- pose: per pose, the position error of the SMR triangle's centroid and its orientation error
  log(R_m^T R_c), weighted by the triangle's radius so that a rotation counts as the
  displacement it causes at the SMRs (the paper's condition 6, "minimize pose errors").
"""
from __future__ import annotations

import numpy as np

from solver.kinematics import GridJacobian, grid_jacobian, identification_jacobian
from solver.lm import ResidualFn
from solver.measurements import Measurements
from solver.model import RobotModel
from solver.orientation import frame_rotation_jacobian, log_vector, triangle_frames


class _PointResiduals:
    """``point_residuals``' function, with ``normal_equations`` for LM's trials (``solver.lm``)."""

    def __init__(self, data: Measurements) -> None:
        self.data = data
        self.q_pose, self.pose_of_row = data.joints_by_pose()
        self.approach = data.approach_by_pose()
        self._grid: dict[int, np.ndarray | None] = {}    # SMR count -> the readings as a grid, or None

    def __call__(self, model: RobotModel, columns: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        p, J = identification_jacobian(model, self.q_pose, self.data.smr, self.pose_of_row, self.approach, columns)
        return (p - self.data.xyz).ravel(), J.reshape(-1, J.shape[2])

    def grid(self, model: RobotModel, columns: np.ndarray | None = None,
             products: bool = True) -> GridJacobian | None:
        """The residuals (as ``self(model, columns)``'s) with J^T J, J^T r and the products of
        the ``columns``' Jacobian, J never formed (``kinematics.grid_jacobian``), or None where
        that does not cover the case: a model with joint errors, or readings that are not every
        SMR at every pose in pose order."""
        if model.joint_errors:
            return None
        k = model.n_smrs
        if k not in self._grid:
            d = self.data
            self._grid[k] = d.xyz.reshape(self.q_pose.shape[0], k, 3) if d.on_grid(k) else None
        target = self._grid[k]
        return None if target is None else grid_jacobian(model, self.q_pose, target, columns, products)

    def normal_equations(self, model: RobotModel, columns: np.ndarray | None = None
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``grid``'s residuals, J^T J and J^T r (``solver.lm.NormalEquationsFn``), or None."""
        g = self.grid(model, columns, products=False)
        return None if g is None else (g.residuals, g.gram, g.gradient)


def point_residuals(data: Measurements) -> ResidualFn:
    return _PointResiduals(data)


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
