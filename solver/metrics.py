"""Accuracy of a model on a data set, with the paper's definitions (docs/design.md, Metric definitions)."""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from pydantic import StrictFloat, StrictInt

from solver.kinematics import point_positions, smr_positions
from solver.measurements import Measurements
from solver.model import RobotModel
from solver.orientation import euler_deviation, log_angle, triangle_frames
from solver.schema import NonNegative


@dataclass(frozen=True)
class Metrics:
    """One model on one data set. (StrictInt and StrictFloat are int and float; they only keep a
    boolean or a string from being read back from calibration.yaml as a number.)"""

    n_poses: StrictInt
    n_readings: StrictInt
    rmse_mm: NonNegative                 # over all SMR readings (finite: a file's NaN is refused)
    max_mm: NonNegative
    smr_rmse_mm: list[StrictFloat]       # per SMR (NaN for an SMR without readings)
    smr_max_mm: list[StrictFloat]
    F_mm2: list[StrictFloat]             # F_i = sum over poses of SMR i's squared error
    rmse_phi_mm: NonNegative             # sqrt(max_i F_i / m)
    orient_rms_rad: NonNegative | None   # log-map angle |log(R_m^T R_c)| (paper eq. 5)
    orient_max_rad: NonNegative | None
    euler_rms_rad: list[StrictFloat] | None   # ISO 9283 deviations |a|, |b|, |c| (paper eq. 4)
    euler_max_rad: list[StrictFloat] | None

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class PoseErrors:
    """Errors of every reading and pose, in data order — what plots and tables are made of."""

    position_mm: np.ndarray        # (N,) |model - measured| per reading
    orient_rad: np.ndarray         # (P3,) log-map angle per complete pose
    euler_rad: np.ndarray          # (P3, 3)
    complete_pose_ids: np.ndarray  # (P3,)


def pose_errors(model: RobotModel, data: Measurements) -> PoseErrors:
    err = np.linalg.norm(point_positions(model, data.q, data.smr, data.approach) - data.xyz, axis=1)
    if model.n_smrs != 3:
        return PoseErrors(err, np.empty(0), np.empty((0, 3)), np.empty(0, dtype=int))
    ids, q, measured = data.pose_table(3)
    full = ~np.isnan(measured).any(axis=(1, 2))
    if not full.any():
        return PoseErrors(err, np.empty(0), np.empty((0, 3)), np.empty(0, dtype=int))
    R_m = triangle_frames(measured[full])
    R_c = triangle_frames(smr_positions(model, q[full], data.approach_table()[full]))
    return PoseErrors(err, log_angle(R_m, R_c), euler_deviation(R_m, R_c), ids[full])


def evaluate(model: RobotModel, data: Measurements) -> Metrics:
    e = pose_errors(model, data)
    k = model.n_smrs
    F = [float((e.position_mm[data.smr == i] ** 2).sum()) for i in range(k)]
    smr_rmse = [float(np.sqrt(np.mean(e.position_mm[data.smr == i] ** 2))) if (data.smr == i).any()
                else float("nan") for i in range(k)]
    smr_max = [float(e.position_mm[data.smr == i].max()) if (data.smr == i).any() else float("nan")
               for i in range(k)]
    m = len(data.pose_ids())
    have_orient = e.orient_rad.size > 0
    return Metrics(
        n_poses=m, n_readings=len(data),
        rmse_mm=float(np.sqrt(np.mean(e.position_mm ** 2))), max_mm=float(e.position_mm.max()),
        smr_rmse_mm=smr_rmse, smr_max_mm=smr_max, F_mm2=F, rmse_phi_mm=float(np.sqrt(max(F) / m)),
        orient_rms_rad=float(np.sqrt(np.mean(e.orient_rad ** 2))) if have_orient else None,
        orient_max_rad=float(e.orient_rad.max()) if have_orient else None,
        euler_rms_rad=[float(v) for v in np.sqrt(np.mean(e.euler_rad ** 2, axis=0))] if have_orient else None,
        euler_max_rad=[float(v) for v in e.euler_rad.max(axis=0)] if have_orient else None,
    )
