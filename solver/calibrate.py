"""One calibration from readings to result: the pipeline every method shares.

    split off held-out poses -> register base and SMRs (no guess needed) -> identifiable set
    (pivoted QR on the method's own Jacobian) -> fit (LM, or LM then minimax SQP) -> metrics
    and 1-sigma uncertainties.

Methods are the paper's conditions: ``single-k`` (1-3), ``sum`` (4), ``minimax`` (5), ``pose`` (6).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Annotated, Any, Literal, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt, StrictStr, model_serializer
from pydantic.types import AllowInfNan

from solver.blas import one_blas_thread
from solver.compliance import compliance_for
from solver.joint_errors import backlash_for, periodic_for
from solver.identifiability import FixedParameter, Identifiability, analyse
from solver.kinematics import GridJacobian, reusing_jacobians
from solver.robust import RobustFit, robust_fit
from solver.measurements import Measurements
from solver.methods import AUTO, DEFAULT_LOSS, METHODS, PERIODIC1, RESIDUAL, model_name, parse_model
from solver.metrics import Metrics, evaluate
from solver.model import MAX_SMRS, RobotModel
from solver.objectives import point_residuals, pose_residuals
from solver.registration import locate_smrs, register
from solver.uncertainty import gram_covariance

if TYPE_CHECKING:
    from solver.residual import ResidualModel


# Number types of the reports: they are read back from calibration.yaml (``solver.calibfile``),
# so a boolean or a string is not taken for a number, nor a NaN for a measured value.
Finite = Annotated[StrictFloat, AllowInfNan(False)]
NonNegative = Annotated[Finite, Field(ge=0)]
Count = Annotated[StrictInt, Field(ge=0)]


class _Report(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", populate_by_name=True)


class DownweightedReading(_Report):
    """A reading the robust fit down-weighted (``flagged``; for the pose method: a whole pose)."""

    pose: StrictInt
    smr: Annotated[StrictInt, Field(ge=1, le=MAX_SMRS)] | None = None   # 1-based; None for a pose
    weight: Annotated[Finite, Field(ge=0, le=1)]

    @model_serializer(mode="wrap")
    def _without_smr_of_a_pose(self, handler: Any) -> dict[str, Any]:
        out = handler(self)
        if out.get("smr") is None:
            out.pop("smr", None)
        return out


class RobustReport(_Report):
    """What a robust loss (the default ``outlier``, or ``huber`` / ``cauchy``) did."""

    loss: Literal["outlier", "huber", "cauchy"]
    robust_sigma_mm: NonNegative       # the median-based per-axis sigma the weights are relative to
    outer_iterations: Count            # reweighting rounds
    downweighted: list[DownweightedReading]


class DistanceConstraintReport(_Report):
    """One distance-invariance constraint of the minimax fit at its solution."""

    smrs: Annotated[list[StrictInt], Field(min_length=2, max_length=2)]   # the pair, 1-based
    measured_mm: Finite                # mean measured distance
    tolerance_mm: NonNegative          # allowed |model - measured|
    deviation_mm: Finite               # model - measured at the solution


class MinimaxReport(_Report):
    """The minimax SQP (``solver.minimax``) at its solution."""

    sqp_iterations: Count
    qp_solver: StrictStr
    qp_iterations: Count
    qp_fallbacks: Count = 0            # QPs OSQP left unsolved that the primal-dual QP solved
    active_set: list[Annotated[StrictInt, Field(ge=1, le=MAX_SMRS)]]   # 1-based SMRs with F_i = max F
    lam: list[Finite] = Field(alias="lambda")                         # multipliers of the F_i rows
    kkt_residual: NonNegative          # relative
    distance_constraints: list[DistanceConstraintReport]


class SolverReport(_Report):
    """How the fit went: the pipeline's totals, the LM fit, and what the loss and method added."""

    iterations: Count                  # LM plus SQP iterations
    time_s: NonNegative
    converged: StrictBool
    lm_iterations: Count
    stop_reason: StrictStr | None = None   # the test that stopped the last fit (lm.BY_*, minimax.BY_*)
    robust: RobustReport | None = None     # with a robust loss
    minimax: MinimaxReport | None = None   # with the minimax method


# What ``--model auto`` compared (``solver.selection`` makes it): part of the result, so defined
# here, below the selection that fills it in.
RULE = "one-standard-error"


@dataclass(frozen=True)
class CandidateScore:
    """One candidate's cross-validation: RMSE per fold over its validation readings (mm)."""

    model: str
    fold_rmse_mm: np.ndarray           # (k,)
    n_parameters: int                  # identified physical parameters + residual hyperparameters
    effective_parameters: float        # identified + the residual's degrees of freedom (full set)
    time_s: float                      # fitting time over the folds

    @property
    def mean_mm(self) -> float:
        return float(self.fold_rmse_mm.mean())

    @property
    def std_mm(self) -> float:
        """The spread of the fold RMSEs (sample standard deviation)."""
        return float(self.fold_rmse_mm.std(ddof=1)) if self.fold_rmse_mm.size > 1 else 0.0

    @property
    def se_mm(self) -> float:
        """Standard error of the mean CV RMSE."""
        return self.std_mm / float(np.sqrt(self.fold_rmse_mm.size))


@dataclass(frozen=True)
class Selection:
    """What ``auto`` compared and why it chose: the candidates in order, simplest first."""

    folds: int
    n_poses: int                       # calibration poses split into the folds
    candidates: tuple[CandidateScore, ...]
    chosen: str
    reason: str
    rule: str = RULE
    time_s: float = 0.0

    def score(self, model: str) -> CandidateScore:
        return next(c for c in self.candidates if c.model == model)


@dataclass(frozen=True)
class CalibrationResult:
    """Everything calibration.yaml holds (see ``solver.result``)."""

    method: str
    model: RobotModel                  # calibrated, base filled in
    nominal: RobotModel                # nominal kinematics with the registered base and SMRs
    identified: list[str]
    fixed: tuple[FixedParameter, ...]
    std: dict[str, float]              # 1-sigma, mm / rad
    metrics: dict[str, Metrics]        # nominal, calibrated, validation (if held out)
    solver: SolverReport
    holdout_poses: list[int]
    condition_number: float
    model_name: str = "geometric"      # the combination fitted (solver.methods), auto's choice
    residual: "ResidualModel | None" = None     # the smooth residual part (solver.residual)
    selection: Selection | None = None        # --model auto's cross-validation (solver.selection)
    correlation: np.ndarray | None = None     # of the identified parameters, in ``identified`` order
    noise_mm: float | None = None             # a reading's scatter about the fit, 1-sigma per axis


def spread_indices(q: np.ndarray, count: int, allowed: np.ndarray | None = None) -> np.ndarray:
    """``count`` indices of configurations ``q`` (N, n) rad spread over joint space: greedy
    farthest-point selection (angles as points on circles: 359 deg is near 1 deg), started from
    the allowed configuration nearest the centre; ``allowed`` (N,) bool restricts the choice."""
    if count <= 0:
        return np.empty(0, dtype=int)
    pool = np.flatnonzero(np.ones(q.shape[0], bool) if allowed is None else allowed)
    if count > pool.size:
        raise ValueError(f"cannot pick {count} of {pool.size} configurations")
    x = np.c_[np.cos(q[pool]), np.sin(q[pool])]
    chosen = [int(np.argmin(((x - x.mean(axis=0)) ** 2).sum(axis=1)))]
    dist = ((x - x[chosen[0]]) ** 2).sum(axis=1)
    while len(chosen) < count:
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, ((x - x[nxt]) ** 2).sum(axis=1))
    return pool[np.asarray(chosen)]


def holdout_poses(data: Measurements, count: int) -> np.ndarray:
    """``count`` pose ids spread over the data (``spread_indices``), so the held-out set covers
    the workspace."""
    ids, q, _ = data.pose_table(int(data.smr.max()) + 1)
    if count >= len(ids) > 0:
        raise ValueError(f"cannot hold out {count} of {len(ids)} poses")
    return np.sort(ids[spread_indices(q, count)])


def _objective(method: str, data: Measurements, model: RobotModel):
    if method == "pose":
        return pose_residuals(data, model.n_smrs)
    if method.startswith("single-"):
        k = int(method.split("-")[1]) - 1
        if k >= model.n_smrs:
            raise ValueError(f"{method}: the robot has {model.n_smrs} SMR(s)")
        return point_residuals(data.of_smrs([k]))
    return point_residuals(data)


def flagged(weights: np.ndarray, loss: str) -> np.ndarray:
    """Which weights mark a down-weighted reading: for ``outlier`` every weight below one (the
    reading is beyond OUTLIER_SIGMAS), for ``huber`` / ``cauchy`` (which weigh every reading
    somewhat) below one half."""
    return weights < (1.0 if loss == "outlier" else 0.5)


def _outlier_rows(fit: Measurements, used: Measurements, weights: np.ndarray, loss: str) -> np.ndarray:
    """Row indices into ``fit`` of the readings of ``used`` the robust fit down-weighted."""
    flag = flagged(weights, loss)
    low = {(int(p), int(k)) for p, k in zip(used.pose[flag], used.smr[flag])}
    # only the readings of a flagged pose are looked at in Python (all 3x10^4 of them took 20 ms)
    near = np.flatnonzero(np.isin(fit.pose, used.pose[flag]))
    return np.array([i for i in near if (int(fit.pose[i]), int(fit.smr[i])) in low], dtype=int)


def _robust_report(method: str, fit: Measurements, fitted: RobustFit, loss: str) -> RobustReport:
    """Which readings (or poses) the robust fit down-weighted, for the result file."""
    low = np.nonzero(flagged(fitted.weights, loss))[0]
    if method == "pose":
        ids, _, xyz = fit.pose_table(3)
        ids = ids[~np.isnan(xyz).any(axis=(1, 2))]          # the pose residuals' poses
        listed = [DownweightedReading(pose=int(ids[i]), weight=float(fitted.weights[i])) for i in low]
    else:
        used = fit.of_smrs([int(method[-1]) - 1]) if method.startswith("single-") else fit
        listed = [DownweightedReading(pose=int(used.pose[i]), smr=int(used.smr[i]) + 1,
                                      weight=float(fitted.weights[i])) for i in low]
    return RobustReport(loss=loss, robust_sigma_mm=float(fitted.scale),
                        outer_iterations=int(fitted.outer_iterations), downweighted=listed)


def _std(gram: np.ndarray, residuals: np.ndarray, free: np.ndarray,
         names: list[str]) -> tuple[dict[str, float], np.ndarray, float]:
    """1-sigma from sigma^2 (J^T J)^-1 on the free columns (``gram``, J^T J of the (m, len(free))
    Jacobian: LM's own), sigma^2 estimated from the residuals; with the parameters' correlation
    matrix and that sigma (a reading's scatter per axis, mm), what a prediction's 1-sigma needs
    (``solver.uncertainty.reading_sigma_mm``)."""
    cov = gram_covariance(gram, residuals)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    unit = np.where(sd > 0, sd, 1.0)
    correlation = np.clip(cov / np.outer(unit, unit), -1.0, 1.0)
    noise = float(np.sqrt(residuals @ residuals / max(residuals.size - free.size, 1)))
    return {names[j]: float(sd[c]) for c, j in enumerate(free)}, correlation, noise


def calibrate(nominal: RobotModel, data: Measurements, method: str = "minimax",
              holdout: int | Sequence[int] = 0, qp: str = "osqp",
              distance_tol_mm: float | None = None, loss: str = DEFAULT_LOSS,
              model: str = "geometric") -> CalibrationResult:
    """Calibrate ``nominal`` on ``data`` with ``method``. ``holdout``: a number of poses to keep
    out of the fit for validation (chosen spread over the data), or the pose ids to keep out.
    ``loss``: ``outlier`` (least squares with readings far outside the robust spread
    down-weighted and listed; the default), ``linear`` (plain least squares, the paper's) or
    ``huber`` / ``cauchy``; minimax then runs on the readings the robust fit did not flag. ``model``: ``geometric``
    (the kinematic parameters) plus any parts of ``solver.methods.MODEL_PARTS`` joined by "+"
    (``compliance``: gravity deflection, ``periodic``: harmonic joint errors, ``backlash``:
    per-joint hysteresis, all ``solver.joint_errors``; ``residual``: a smooth correction over the
    joints fitted on what the physical parts leave, ``solver.residual``), e.g.
    ``compliance+periodic``. ``residual`` and ``auto`` (cross-validation picks) are fitted one layer
    up, by ``solver.selection.solve``, which calls this for each physical fit: this module never
    imports the selection (no circle)."""
    if model == AUTO or RESIDUAL in parse_model(model):
        raise ValueError(f"model {model!r}: the residual and auto are fitted by solver.selection.solve")
    # minimax's QP is scipy's; the sum fit is numpy's alone (solver.blas)
    with one_blas_thread(uses_scipy=method == "minimax"):
        nominal = with_model(nominal, data, parse_model(model), holdout)
        return replace(_calibrate(nominal, data, method, holdout, qp, distance_tol_mm, loss),
                       model_name=model_name(parse_model(model)))


def model_of(model: RobotModel) -> str:
    """The model combination (``solver.methods.model_name``) of the joint-error terms ``model``
    has: what re-identifying a calibrated model's structure needs."""
    periodic = None if model.periodic is None else (
        PERIODIC1 if getattr(model.periodic, "harmonics", 2) == 1 else "periodic")
    return model_name([part for part, term in zip(("compliance", periodic, "backlash"),
                                                  (model.compliance, model.periodic, model.backlash))
                       if term is not None and part is not None])


def nominal_like(nominal: RobotModel, calibrated: RobotModel) -> RobotModel:
    """``nominal`` with ``calibrated``'s joint-error terms at zero: the nominal of the same
    parameter layout, which tables and reports set a calibration against."""
    def zero(term: Any) -> Any:
        return None if term is None else term.with_coefficients(np.zeros_like(term.coefficients))
    return replace(nominal, compliance=zero(calibrated.compliance), periodic=zero(calibrated.periodic),
                   backlash=zero(calibrated.backlash))


def with_model(nominal: RobotModel, data: Measurements, parts: tuple[str, ...],
               holdout: int | Sequence[int] = 0) -> RobotModel:
    """``nominal`` with a zero term for each of the model ``parts`` it does not have yet (a
    calibrated model keeps its identified terms); the compliant joints are chosen from the
    configurations the fit sees, held-out poses excluded."""
    if "compliance" in parts and nominal.compliance is None:
        seen = data.select(~np.isin(data.pose, held_out(data, holdout)))
        nominal = replace(nominal, compliance=compliance_for(nominal, seen.q))
    if ("periodic" in parts or PERIODIC1 in parts) and nominal.periodic is None:
        nominal = replace(nominal, periodic=periodic_for(nominal, 1 if PERIODIC1 in parts else 2))
    if "backlash" in parts and nominal.backlash is None:
        nominal = replace(nominal, backlash=backlash_for(nominal))
    return nominal


def held_out(data: Measurements, holdout: int | Sequence[int]) -> np.ndarray:
    """The pose ids ``holdout`` keeps out of the fit: a number spread over the data, or ids."""
    if isinstance(holdout, (int, np.integer)):
        return holdout_poses(data, int(holdout))
    return np.intersect1d(np.asarray(list(holdout), dtype=int), data.pose)


def _calibrate(nominal: RobotModel, data: Measurements, method: str, holdout: int | Sequence[int],
               qp: str, distance_tol_mm: float | None, loss: str) -> CalibrationResult:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    if not (np.isfinite(data.q).all() and np.isfinite(data.approach).all() and np.isfinite(data.xyz).all()):
        # NaN or inf would reach LAPACK (registration's SVD), which may never return on them
        raise ValueError("the readings hold NaN or infinite values")
    held = held_out(data, holdout)
    fit = data.select(~np.isin(data.pose, held))
    start = time.perf_counter()
    # within: the start Jacobian's memory serves LM's second trial, and every walk of the chain,
    # registration's first, takes the readings' cosines and sines from the first
    with reusing_jacobians():
        initial = register(nominal, fit)
        names = initial.parameter_names()
        objective = _objective(method, fit, initial)      # minimax starts from the sum fit
        group = 6 if method == "pose" else 3        # residual rows per weighted unit
        # the identifiability test's and LM's start: its normal equations and products where the
        # objective has them (the sum's, on a full grid: no 90,000 x 40 J at 10^4 poses), else J
        grid = getattr(objective, "grid", None)
        at_start = grid(initial) if grid is not None else None
        first: list[tuple[np.ndarray, np.ndarray | GridJacobian]] = [
            objective(initial) if at_start is None else (at_start.residuals, at_start)]
        del at_start
        ident: Identifiability = analyse(first[0][1], initial.parameter_scale(), names,
                                         preference=initial.layout.preference,
                                         dense=lambda: objective(initial)[1])
        free = ident.identified
        fitted = robust_fit(initial, objective, free, group, loss, start=first,    # empties ``first``
                            gram=ident.gram)
    lm = fitted.lm
    model, gram, res = lm.model, lm.gram, lm.residuals             # gram: of the free columns
    if method.startswith("single-") or method == "pose":
        # These fits cannot place every SMR: single-k sees one, pose sees only the triangle's
        # centroid and orientation. The SMRs they cannot see are then located on the calibrated
        # arm (kinematics and base held), so every F_i tells how well the fitted kinematics serve
        # each point of the tool, as the paper's Table 3 compares them.
        unseen = [j for j in range(model.n_smrs) if method == "pose" or j != int(method[-1]) - 1]
        model = locate_smrs(model, fit, unseen)
    iterations, converged, reason = fitted.lm_iterations, lm.converged, lm.reason
    trusted = fit
    robust = minimax = None
    if loss != "linear":
        robust = _robust_report(method, fit, fitted, loss)
        if group == 3 and method == "minimax":     # the readings the SQP runs on
            trusted = fit.select(~np.isin(np.arange(len(fit)), _outlier_rows(fit, fit, fitted.weights, loss)))
    if method == "minimax":
        from solver.minimax import DistanceConstraints, minimax_sqp   # here: only minimax needs its QP stack
        cons = DistanceConstraints.from_data(trusted, model.n_smrs, tau_mm=distance_tol_mm)
        mm = minimax_sqp(model, trusted, free, cons, qp_solver=qp)
        model, res = mm.model, mm.residuals
        iterations += mm.iterations
        converged = converged and mm.converged
        reason = mm.reason
        minimax = MinimaxReport(
            sqp_iterations=int(mm.iterations), qp_solver=qp, qp_iterations=int(mm.qp_iterations),
            qp_fallbacks=int(mm.qp_fallbacks),
            active_set=[int(i) + 1 for i in mm.active], lam=[float(v) for v in mm.lam],
            kkt_residual=float(mm.kkt_residual),
            distance_constraints=[
                DistanceConstraintReport(smrs=[int(a) + 1, int(b) + 1], measured_mm=float(dm),
                                         tolerance_mm=float(t), deviation_mm=float(dev))
                for (a, b), dm, t, dev in zip(cons.pairs, cons.measured_mm, cons.tau_mm,
                                              mm.constraint_deviation_mm)])
    elapsed = time.perf_counter() - start
    metrics = {"nominal": evaluate(initial, fit), "calibrated": evaluate(model, fit)}
    if held.size:
        metrics["validation"] = evaluate(model, data.of_poses(held))
    if minimax is not None:         # its Jacobian has every column
        jf = mm.jacobian[:, free]
        gram = jf.T @ jf
    std, correlation, noise = _std(gram, res, free, names)
    return CalibrationResult(
        method=method, model=model, nominal=initial, identified=[names[j] for j in free],
        fixed=ident.fixed, std=std, correlation=correlation, noise_mm=noise, metrics=metrics,
        solver=SolverReport(iterations=int(iterations), time_s=elapsed, converged=bool(converged),
                            lm_iterations=int(fitted.lm_iterations), stop_reason=reason,
                            robust=robust, minimax=minimax),
        holdout_poses=[int(p) for p in held], condition_number=ident.condition_number,
    )
