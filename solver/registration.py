"""Starting values the solver needs and the user should not have to give: the tracker<-base frame
and the SMR positions on the flange, found from the data by rigid registration."""
from __future__ import annotations

import numpy as np

from solver.kinematics import chain_frames, flange_poses
from solver.measurements import Measurements
from solver.model import RobotModel


def kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rigid transform T (4, 4) minimising sum |dst - T src|^2 over point pairs (M, 3)."""
    src_c, dst_c = src.mean(axis=0), dst.mean(axis=0)
    return _kabsch(src_c, dst_c, (src - src_c).T @ (dst - dst_c))


def _kabsch(src_c: np.ndarray, dst_c: np.ndarray, H: np.ndarray) -> np.ndarray:
    """``kabsch`` from the point sets' means and their cross-covariance H = sum (src - src_c)
    (dst - dst_c)^T: what registration's rounds update without touching every point again."""
    U, _, Vt = np.linalg.svd(H)
    fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ fix @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = dst_c - R @ src_c
    return T


def _flange_per_reading(model: RobotModel, data: Measurements) -> np.ndarray:
    """Flange frames (N, 4, 4) of the readings, the chain walked once per pose (a pose's SMRs
    share it; the values are those of a walk per reading, bit for bit)."""
    q_pose, pose_of_row = data.joints_by_pose()
    return flange_poses(model, q_pose)[pose_of_row]


def locate_smrs(model: RobotModel, data: Measurements, smrs: list[int] | None = None) -> RobotModel:
    """``model`` with the flange positions of ``smrs`` (default all) fitted to ``data`` with the
    kinematics and base held: y = B (R s + t) is linear in s, so s is a mean in the flange frame."""
    flange = _flange_per_reading(model, data)          # tracker <- flange, per reading
    R, t = flange[:, :3, :3], flange[:, :3, 3]
    s_each = np.einsum("mji,mj->mi", R, data.xyz - t)
    located = model.smrs.copy()
    for k in range(model.n_smrs) if smrs is None else smrs:
        rows = data.smr == k
        if rows.any():
            located[k] = s_each[rows].mean(axis=0)
    return model.with_smrs(located)


def register(model: RobotModel, data: Measurements, rounds: int = 8) -> RobotModel:
    """``model`` with its base frame and SMR positions fitted to ``data`` (kinematics unchanged).

    First the nominal SMR predictions are registered to the readings (Kabsch), then SMR positions
    (``locate_smrs``) and base (Kabsch) are refined in turn; a few rounds bring both to the best
    the nominal kinematics allow, a start LM then finishes from.
    """
    q_pose, pose_of_row = data.joints_by_pose()
    frames = chain_frames(model.with_base(np.eye(4)), q_pose, full=False)   # base <- flange, per pose
    # The kinematics stay, only the base B and the SMRs s_k move, and a reading's point in the
    # base frame, t + R s_k, is linear in s_k: so each round's Kabsch (means, cross-covariance
    # with the readings) and SMR means (of R^T (B^-1 x - t)) are sums over the readings formed
    # once here, and the rounds are 3x3 algebra (they were 8 passes over every reading: 50 ms
    # at 10^4 poses). The readings are centred first (x = xbar + xc): no sum of ~3 m squares.
    # sums over the readings by einsum: numpy's reductions along the first axis of an (N, 3) array
    # run loops three long (0.6 ms for a mean of 3 x 10^4 points; einsum's, in the same order, 0.1)
    n = len(data)
    xbar = np.einsum("mi->i", data.xyz) / n
    xc = data.xyz - xbar
    n_smr = model.n_smrs
    # the usual campaign: every SMR at every pose, pose by pose; SMR k's readings are then every
    # n_smr-th row (a view; a boolean gather of each was 0.2 ms)
    grid = data.on_grid(n_smr)
    sum_t, t_xc = np.zeros(3), np.zeros((3, 3))
    sums: list[tuple[int, np.ndarray, np.ndarray, np.ndarray] | None] = []   # per SMR: count, sum R,
    # sum R^T t, sum R_ia xc_j (i, a, j); None without readings
    every = np.arange(q_pose.shape[0])
    of_all: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None     # the sums over every pose
    for k in range(model.n_smrs):
        rows: slice | np.ndarray = slice(k, None, n_smr) if grid else data.smr == k
        poses = pose_of_row[rows]
        if poses.size:
            xk = xc[rows]
            if poses.size == every.size and np.array_equal(poses, every):
                # read at every pose, in pose order (the usual campaign): the frames as they are,
                # no gather, and their sums, the same for each such SMR, formed once
                Rk, tk = frames.flange_R, frames.flange_t
                if of_all is None:
                    of_all = np.einsum("mi->i", tk), np.einsum("mia->ia", Rk), np.einsum("mia,mi->a", Rk, tk)
                sum_tk, sum_Rk, sum_Rt_t = of_all
            else:
                Rk, tk = frames.flange_R[poses], frames.flange_t[poses]
                sum_tk, sum_Rk, sum_Rt_t = np.einsum("mi->i", tk), np.einsum("mia->ia", Rk), np.einsum("mia,mi->a", Rk, tk)
            sum_t += sum_tk
            t_xc += tk.T @ xk
            sums.append((int(poses.size), sum_Rk, sum_Rt_t, (Rk.reshape(-1, 9).T @ xk).reshape(3, 3, 3)))
        else:
            sums.append(None)
    located = model.smrs.copy()
    for _ in range(rounds):
        src_c, H = sum_t.copy(), t_xc.copy()        # of t + R s_k over the readings
        for k, moments in enumerate(sums):
            if moments is not None:
                _, sum_R, _, R_xc = moments
                src_c += sum_R @ located[k]
                H += np.einsum("a,iaj->ij", located[k], R_xc)
        B = _kabsch(src_c / n, xbar, H)
        BR, Bt = B[:3, :3], B[:3, 3]
        for k, moments in enumerate(sums):
            if moments is not None:
                count, sum_R, sum_Rt_t, R_xc = moments
                # sum over SMR k's readings of R^T (BR^T (xc + xbar - Bt) - t)
                located[k] = (np.einsum("ji,iaj->a", BR, R_xc) + sum_R.T @ (BR.T @ (xbar - Bt)) - sum_Rt_t) / count
    return model.with_base(B).with_smrs(located) if rounds > 0 else model
