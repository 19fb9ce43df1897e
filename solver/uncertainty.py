"""How well the parameters, and the positions they predict, are known."""
from __future__ import annotations

from dataclasses import dataclass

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
    return gram_covariance(jacobian.T @ jacobian, residuals)


def gram_covariance(gram: np.ndarray, residuals: np.ndarray) -> np.ndarray:
    """``covariance`` from J^T J (``gram``) and the residuals, sigma^2 (J^T J)^-1 with sigma^2
    from the residuals (rows - p dof): what a fit that has the normal equations needs, no J."""
    dof = max(residuals.size - gram.shape[0], 1)
    return float(residuals @ residuals) / dof * np.linalg.pinv(gram)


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


# Fractions of a normal variable within 1 and 2 standard deviations.
NORMAL_WITHIN = (0.682689, 0.954500)


@dataclass(frozen=True)
class Coverage:
    """How often held-out errors fall within 1 and 2 of their predicted 1-sigma, per axis: the
    test that a sigma means what it says (a normal error: 68.3 % and 95.4 %)."""

    within_1: float                  # fraction of axis errors with |e| <= sigma
    within_2: float                  # ... <= 2 sigma
    count: int                       # axis errors (3 per reading)
    inflation: float                 # the factor sigma needs for 68.3 % within 1 sigma

    def line(self) -> str:
        return (f"within 1σ: {100 * self.within_1:.1f} %, within 2σ: {100 * self.within_2:.1f} % "
                f"(normal: {100 * NORMAL_WITHIN[0]:.1f} / {100 * NORMAL_WITHIN[1]:.2f}; "
                f"{self.count} axis errors; σ would need ×{self.inflation:.2f})")


def coverage(errors_mm: np.ndarray, sigma_mm: np.ndarray) -> Coverage:
    """``errors_mm`` (N, 3) measured - predicted against the 1-sigma per axis ``sigma_mm`` (N,)."""
    z = (np.abs(np.asarray(errors_mm, dtype=float)) / np.asarray(sigma_mm, dtype=float)[:, None]).ravel()
    return Coverage(within_1=float(np.mean(z <= 1.0)), within_2=float(np.mean(z <= 2.0)), count=int(z.size),
                    inflation=float(np.quantile(z, NORMAL_WITHIN[0])) if z.size else float("nan"))


def reading_sigma_mm(model: RobotModel, identified: list[str], std: dict[str, float], correlation: np.ndarray,
                     noise_mm: float, q: np.ndarray, smr: np.ndarray, approach: np.ndarray | None = None,
                     residual_std_mm: np.ndarray | None = None) -> np.ndarray:
    """1-sigma per axis (N,) mm of a new reading's error about the model's prediction for SMR
    ``smr`` at joints ``q`` (N, n) rad.

    A physical model: the identified parameters' uncertainty carried to the point (covariance
    diag(std) R diag(std), ``std`` mm / rad, R ``correlation``; RMS over the three axes) and a
    reading's own scatter about the fit, ``noise_mm``. With a residual part, its
    ``reading_std`` (``residual_std_mm``: its correction's uncertainty and the noise its kernel
    found) alone: the residual is trained on what the physical fit leaves, so the physical
    parameters' error, a smooth function of the joints, is part of what it models and its
    posterior covers; adding their covariance, scaled by a fit scatter that holds the unmodelled
    error too, counted it twice (held-out coverage 75 / 98 % instead of 71 / 96 % on a simulated
    UR5 with a smooth 0.15 mm error, docs/solver.md)."""
    if residual_std_mm is not None:
        return np.asarray(residual_std_mm, dtype=float)
    free = np.array([model.layout.index[n] for n in identified], dtype=int)
    s = np.array([std[n] for n in identified])
    cov = correlation * np.outer(s, s)
    _, J = identification_jacobian(model, q, smr, None, approach)
    Jf = J[:, :, free]
    param_var = np.einsum("mip,pq,miq->m", Jf, cov, Jf) / 3.0
    return np.sqrt(param_var + noise_mm ** 2)
