"""How well the parameters, and the positions they predict, are known."""
from __future__ import annotations

import numpy as np

from solver.kinematics import identification_jacobian
from solver.measurements import Measurements
from solver.model import RobotModel


def covariance(jacobian: np.ndarray, residuals: np.ndarray | None = None,
               sigma: np.ndarray | None = None) -> np.ndarray:
    """Parameter covariance from the Jacobian (rows, p) of the fitted parameters.

    With per-row noise ``sigma`` (rows,): the Cramér–Rao bound (J^T W J)^-1, W = diag(1/sigma^2).
    Otherwise sigma^2 (J^T J)^-1 with sigma^2 estimated from ``residuals`` (rows - p dof).
    """
    if sigma is not None:
        w = 1.0 / np.asarray(sigma, dtype=float) ** 2
        return np.linalg.pinv((jacobian * w[:, None]).T @ jacobian)
    if residuals is None:
        raise ValueError("give residuals or sigma")
    dof = max(jacobian.shape[0] - jacobian.shape[1], 1)
    return float(residuals @ residuals) / dof * np.linalg.pinv(jacobian.T @ jacobian)


def predicted_rms_mm(model: RobotModel, free: np.ndarray, cov: np.ndarray, data: Measurements) -> float:
    """RMS position error the parameter covariance implies at the readings of ``data``:
    sqrt(mean over readings of trace(J_m cov J_m^T))."""
    q_pose, rows = data.joints_by_pose()
    _, J = identification_jacobian(model, q_pose, data.smr, rows, data.approach_by_pose())
    Jf = J[:, :, free]
    return float(np.sqrt(np.einsum("mip,pq,miq->", Jf, cov, Jf) / len(data)))


def cramer_rao_rms_mm(model: RobotModel, identified: list[str], fit: Measurements, sigma_mm: np.ndarray,
                      held: Measurements) -> float:
    """RMS error at the readings of ``held`` that tracker noise alone (1-sigma ``sigma_mm`` per
    reading of ``fit``) allows a fit of the ``identified`` parameters: the Cramér–Rao floor an
    accuracy study compares a calibration's error against the truth with."""
    free = np.array([model.parameter_names().index(n) for n in identified])
    q_pose, rows = fit.joints_by_pose()
    _, J = identification_jacobian(model, q_pose, fit.smr, rows, fit.approach_by_pose())
    crb = covariance(J[:, :, free].reshape(-1, free.size), sigma=np.repeat(np.asarray(sigma_mm, dtype=float), 3))
    return predicted_rms_mm(model, free, crb, held)
