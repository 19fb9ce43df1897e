"""Robust identification: iteratively reweighted least squares against gross errors.

A tracker that locks on the wrong return (a reflection, an SMR's rim) reports a point that is off
by millimetres, not micrometres; one such reading among hundreds is enough to bend a least-squares
fit. Each reading (or, for the pose method, each pose) gets a weight from its residual size
relative to a robust scale — the median residual, which gross errors barely move — and LM is
rerun on the weighted residuals until the weights settle.

- ``outlier`` (the default): least squares on every reading within OUTLIER_SIGMAS robust sigmas
  (weight exactly 1, so a clean campaign's fit is the plain least-squares fit), and a weight
  (k / u)^2 beyond, which bounds what a far reading can contribute to a few sigma^2: a
  mis-lock millimetres off counts for nothing while a borderline reading still counts.
- ``huber``: weight 1 up to ``k`` scales, then k / (e / scale): outliers count linearly.
- ``cauchy``: weight 1 / (1 + (e / (c scale))^2): outliers fade out.
- ``linear``: plain least squares, no reweighting.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from solver.kinematics import GridJacobian
from solver.lm import LMResult, ResidualFn, levenberg_marquardt
from solver.methods import LOSSES
from solver.model import RobotModel

HUBER_K = 3.0
CAUCHY_C = 3.0
# 6 per-axis sigmas on a 3-D reading's residual norm (a clean reading is that far once in ~10^7),
# in the units of ``loss_weights``: norm / (sigma sqrt(3))
OUTLIER_SIGMAS = 6.0
OUTLIER_K = OUTLIER_SIGMAS / np.sqrt(3.0)
CHI3_MEDIAN = 1.5382       # median of |x| for x ~ N(0, I_3): converts a median norm to a sigma


@dataclass(frozen=True)
class RobustFit:
    lm: LMResult                 # the final LM fit (on weighted residuals)
    weights: np.ndarray          # (groups,) final weights, 1 = fully trusted
    scale: float                 # robust per-axis sigma of the residuals, mm
    outer_iterations: int
    lm_iterations: int           # LM iterations of every round together


def loss_weights(norms: np.ndarray, scale: float, loss: str) -> np.ndarray:
    u = norms / max(scale, 1e-12)
    if loss == "huber":
        return np.where(u <= HUBER_K, 1.0, HUBER_K / np.maximum(u, 1e-300))
    if loss == "cauchy":
        return 1.0 / (1.0 + (u / CAUCHY_C) ** 2)
    if loss == "outlier":
        return np.where(u <= OUTLIER_K, 1.0, (OUTLIER_K / np.maximum(u, 1e-300)) ** 2)
    return np.ones_like(norms)


def row_norms(r: np.ndarray) -> np.ndarray:
    """|r_i| of each row of ``r`` (n, group), as ``np.linalg.norm(r, axis=1)`` sums it (x^2 + y^2
    + z^2 in that order: the same bits) but a component at a time: numpy's reduction along rows
    three long ran a loop per row, 0.7 ms at 3 x 10^4 readings where this takes 0.1."""
    columns = r.T
    sq = np.square(columns[0])
    for c in columns[1:]:
        sq += np.square(c)
    return np.sqrt(sq, out=sq)


def robust_fit(model: RobotModel, residuals: ResidualFn, free: np.ndarray, group: int, loss: str,
               max_outer: int = 25, tol: float = 1e-4,
               start: list[tuple[np.ndarray, np.ndarray | GridJacobian]] | None = None,
               gram: np.ndarray | None = None) -> RobustFit:
    """Fit with ``loss``; residual rows come in groups of ``group`` (a reading's x y z).
    ``start``: ``[residuals(model)]`` if evaluated already, handed over, and ``gram`` its
    Jacobian's J^T J if known (``levenberg_marquardt``)."""
    if loss not in LOSSES:
        raise ValueError(f"unknown loss {loss!r}; expected one of {', '.join(LOSSES)}")
    weights: np.ndarray | None = None
    lm = levenberg_marquardt(model, residuals, free, start=start, gram=gram)
    lm_iterations = lm.iterations
    outer = 1
    for outer in range(1, max_outer + 1):
        # the first fit's own residuals are these (unweighted); a reweighted fit's are weighted
        r = (lm.residuals if weights is None else residuals(lm.model)[0]).reshape(-1, group)
        norms = row_norms(r)
        # a per-axis sigma from the median residual norm (chi distribution with `group` dof)
        scale = float(np.median(norms)) / (CHI3_MEDIAN if group == 3 else np.sqrt(group - 0.5))
        new = loss_weights(norms, scale * np.sqrt(group), loss)
        settled = weights is not None and np.abs(new - weights).max() < tol
        if loss == "linear" or settled or (weights is None and (new == 1.0).all()):
            weights = new
            break
        weights = new
        root = np.repeat(np.sqrt(weights), group)

        def weighted(m: RobotModel, columns: np.ndarray | None = None,
                     root: np.ndarray = root) -> tuple[np.ndarray, np.ndarray]:
            r_, J_ = residuals(m, columns)
            J_ *= root[:, None]         # in place: a ResidualFn returns fresh arrays (solver.lm)
            return r_ * root, J_
        lm = levenberg_marquardt(lm.model, weighted, free)
        lm_iterations += lm.iterations
    assert weights is not None
    return RobustFit(lm, weights, scale, outer, lm_iterations)
