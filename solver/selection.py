"""``--model auto``: k-fold cross-validation on the calibration poses picks the model combination.

Folds are by pose (every SMR reading of a pose falls in one fold: readings of one pose share its
configuration and would tell a validation fold what its own pose looks like), drawn from the
calibration poses only: the held-out poses are taken out before anything here sees the data,
so they judge the chosen model and never the choice.

Honest folds: everything a fold's score depends on is fitted on that fold's training poses only,
the residual's hyperparameters included (nested cross-validation): hyperparameters found once on
all calibration poses and reused by the folds had seen every fold's test poses, and on a small
smooth error (0.02-0.03 mm) that made ``+residual`` win where fold-clean scores keep
``geometric``. Within a fold, the residual candidates share one kernel shape: its hyperparameters
are fitted cold to the fold's geometric residual (the most smooth signal, so the likelihood's
smooth maximum rather than its white one), and every other residual candidate of the fold keeps
those length scales (where in joint space the arm's unmodelled error varies) with its own
maximum-likelihood amplitude and noise, exact and nearly free from one eigendecomposition of the
fold's kernel (``solver.residual.LengthScaleBasis``): what the folds can share without a test pose
leaking in. The final fit on all calibration poses comes after the folds are scored, every
hyperparameter free, started from the chosen candidate's last fold.

The search (least-squares methods, ``sum`` and one-SMR ``minimax``, whose answer is the sum's,
with the ``outlier`` or ``linear`` loss; other methods and losses score every candidate on every
fold by ``solver.calibrate``, as before):

1. Per fold, one geometric fit on the training poses (``solver.calibrate``: registration,
   identifiable set, robust LM) is the linearisation point; at it, the identification Jacobian
   of every term any candidate uses (the superset) is computed once for the fold's training
   poses and QR-factored once (and once more at the registered nominal, where
   ``solver.calibrate`` decides the identifiable set). Each physical candidate is then its
   columns of these factors: pivoted QR of a small (P x p) block decides its identifiable set
   (the tall Jacobian's R: the same decision), chord Gauss-Newton steps with the fixed factor
   (the first from the fold's projected residual at the geometric fit, where every candidate
   starts), each residual evaluated exactly at the new parameters, bring it near its own least-squares
   fit, and a step with the Jacobian at the point closes what the fixed Jacobian leaves. A test
   compares every fold's RMSE with a full LM fit's (within 0.2 %, the compliance Jacobian being
   approximate; 1e-5 without compliance). A robust fit that would down-weight other readings
   than the geometric one did is made by ``solver.calibrate`` instead.
2. Every residual candidate is scored on every fold, with the fold's kernel: such a candidate
   costs one Cholesky factorisation per fold, so neither a shortlist (the residual only on the
   physical candidates tied with the best and those nested in them) nor early stopping
   (successive halving over folds) is worth what it risks: stopping saved ~0.15 s on the UR5
   set and, with one subset seed, stopped the candidate that would have been chosen; the
   shortlist made every fold wait for the others' physical scores.
3. The chosen candidate alone is fitted on all calibration poses, by ``solver.calibrate``.

The choice rule, the one-standard-error rule (Hastie, Tibshirani & Friedman, ESL 7.10): the first
candidate, in the candidate list's order (simplest first), whose mean CV RMSE is within one
standard error of the best mean. A more complex model
must beat a simpler one by more than the folds' own scatter: when geometry is the truth, the
residual has nothing to find and its CV RMSE differs from geometric's by noise, so geometric
stays; a real smooth error shows as a difference many standard errors wide.
"""
from __future__ import annotations

import os
import time
from concurrent.futures import FIRST_COMPLETED, Executor, Future, wait
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Any, Callable, Sequence

import numpy as np
from threadpoolctl import threadpool_limits

from solver.blas import one_blas_thread
from solver.calibrate import CandidateScore, CalibrationResult, Selection, calibrate, held_out, with_model
from solver.identifiability import analyse
from solver.kinematics import identification_jacobian, point_positions
from solver.measurements import Measurements
from solver.methods import (AUTO, AUTO_CANDIDATES, DEFAULT_LOSS, GEOMETRIC, PERIODIC1, RESIDUAL, model_name,
                            parse_model, split_model)
from solver.metrics import evaluate
from solver.model import RobotModel
from solver.residual import (AMPLITUDE_BOUNDS_MM2, HYPER_SEED, Hyperparameters, LengthScaleBasis, ResidualModel,
                             corrected_positions, corrected_readings, find_hyperparameters, fit_residual,
                             pose_residuals, unit_kernel)
from solver.robust import CHI3_MEDIAN, loss_weights

FOLDS = 5
FOLD_SEED = 0
CHORD_STEPS = 2           # Gauss-Newton steps with the fold's fixed factor, at most (on the UR5 folds 2
#                           and 6 give CV RMSEs within 1e-6 relative: the exact step closes the rest)
EXACT_STEPS = 1           # then Gauss-Newton steps with the Jacobian at the point, at most
CHORD_TOL = 1e-4          # scaled step (mm ~ mrad): a tenth of a micrometre, converged
SEARCHES = ("fast", "exact")
# Processes the fast search's folds run on (``_pool``): the folds are independent; two is what the
# cells' two-core machines have, one BLAS thread each
WORKERS = 2


def fold_pose_ids(pose_ids: np.ndarray, folds: int, seed: int = FOLD_SEED) -> list[np.ndarray]:
    """``pose_ids`` shuffled (seeded) and dealt into ``folds`` nearly equal folds."""
    if not 2 <= folds <= len(pose_ids):
        raise ValueError(f"cannot split {len(pose_ids)} poses into {folds} folds")
    shuffled = np.random.default_rng(seed).permutation(np.asarray(pose_ids))
    return [np.sort(f) for f in np.array_split(shuffled, folds)]


def choose(candidates: Sequence[CandidateScore]) -> tuple[str, str]:
    """The one-standard-error rule (module docstring) among ``candidates``, each scored on the same
    folds: the chosen model and why, in words."""
    best = min(candidates, key=lambda c: c.mean_mm)
    limit = best.mean_mm + best.se_mm
    chosen = next(c for c in candidates if c.mean_mm <= limit)
    if chosen is best:
        simpler = [c.model for c in candidates[:list(candidates).index(best)]]
        why = (f"{best.model} has the smallest CV RMSE ({best.mean_mm:.4f} mm)"
               + (f"; every simpler candidate ({', '.join(simpler)}) is more than one standard error "
                  f"({best.se_mm:.4f} mm) above it" if simpler else ", and it is the simplest candidate"))
    else:
        why = (f"{chosen.model}'s CV RMSE ({chosen.mean_mm:.4f} mm) is within one standard error "
               f"({best.se_mm:.4f} mm) of the smallest ({best.model}, {best.mean_mm:.4f} mm), and it is "
               f"simpler: the better score is within the folds' scatter")
    return chosen.model, why


def steps(model: str, folds: int = FOLDS) -> int:
    """How many steps ``calibrate_combined`` reports for ``model`` (for a progress bar): per fold
    the physical candidates and the residual candidates, then the final fit."""
    return 2 * folds + 1 if model == AUTO else 1


def _trusted(result: CalibrationResult, fit: Measurements) -> Measurements:
    """``fit`` without the readings (or poses) the robust loss down-weighted: a mis-lock must not
    teach the residual a bump."""
    robust = result.solver.robust
    if robust is None or not robust.downweighted:
        return fit
    keep = np.ones(len(fit), dtype=bool)
    for d in robust.downweighted:
        keep &= ~((fit.pose == d.pose) & ((fit.smr == d.smr - 1) if d.smr is not None else True))
    return fit.select(keep)


def with_residual(physical: CalibrationResult, data: Measurements, held: np.ndarray,
                  hyper: Hyperparameters | None = None,
                  residuals: tuple[np.ndarray, np.ndarray] | None = None) -> CalibrationResult:
    """``physical`` plus a residual fitted on its calibration readings; the metrics are those of the
    whole model (calibrated: the fit readings, validation: the held-out poses). ``residuals``:
    ``pose_residuals`` of ``physical`` on its trusted calibration readings, where the caller has
    them (its hyperparameters were fitted to them)."""
    fit = data.select(~np.isin(data.pose, held))
    start = time.perf_counter()
    residual = fit_residual(physical.model, _trusted(physical, fit), hyper, residuals)
    model = physical.model
    metrics = dict(physical.metrics)
    metrics["calibrated"] = evaluate(model, corrected_readings(model, residual, fit))
    if held.size:
        metrics["validation"] = evaluate(model, corrected_readings(model, residual, data.of_poses(held)))
    solver = physical.solver.model_copy(update={"time_s": physical.solver.time_s + time.perf_counter() - start})
    return replace(physical, residual=residual, metrics=metrics, solver=solver,
                   model_name=model_name((*parse_model(physical.model_name), RESIDUAL)))


def _rmse(model: RobotModel, residual: ResidualModel | None, data: Measurements,
          points: np.ndarray | None = None) -> float:
    """RMSE of model + residual on ``data``; ``points``: the model's positions of its readings,
    where the caller has them."""
    err = corrected_positions(model, residual, data.q, data.smr, data.approach, points) - data.xyz
    return float(np.sqrt(np.mean((err ** 2).sum(axis=1))))


def solve(nominal: RobotModel, data: Measurements, method: str = "minimax",
          holdout: int | Sequence[int] = 0, qp: str = "osqp", distance_tol_mm: float | None = None,
          loss: str = DEFAULT_LOSS, model: str = "geometric",
          on_step: Callable[[str], None] | None = None, hyper_seed: int = HYPER_SEED) -> CalibrationResult:
    """Calibrate ``nominal`` on ``data`` with any ``model``: the physical parts alone by
    ``solver.calibrate.calibrate`` (same arguments), ``<physical>+residual`` and ``auto`` by
    ``calibrate_combined``. The one entry for a model the user names (CLI, campaign runs)."""
    if model != AUTO and RESIDUAL not in parse_model(model):
        return calibrate(nominal, data, method, holdout=holdout, qp=qp, distance_tol_mm=distance_tol_mm,
                         loss=loss, model=model)
    return calibrate_combined(nominal, data, model, method=method, holdout=held_out(data, holdout),
                              qp=qp, distance_tol_mm=distance_tol_mm, loss=loss, on_step=on_step,
                              hyper_seed=hyper_seed)


def calibrate_combined(nominal: RobotModel, data: Measurements, model: str, *, method: str = "minimax",
                       holdout: np.ndarray | None = None, qp: str = "osqp",
                       distance_tol_mm: float | None = None, loss: str = DEFAULT_LOSS,
                       folds: int = FOLDS, candidates: Sequence[str] = AUTO_CANDIDATES,
                       on_step: Callable[[str], None] | None = None,
                       hyper_seed: int = HYPER_SEED, search: str = "fast",
                       workers: int | None = None) -> CalibrationResult:
    """``model`` = ``<physical>+residual``, or ``auto``: cross-validate ``candidates`` on the
    calibration poses (``data`` less the ``holdout`` pose ids) and return the chosen one, fitted
    on all of them, with the ``Selection``. ``on_step`` is told each step as it starts;
    ``hyper_seed`` draws the residual's hyperparameter subset (``solver.residual``). ``search``:
    ``fast`` (the module docstring's search, where the method and loss allow it) or ``exact``
    (every candidate on every fold by ``solver.calibrate``: the reference the fast one is
    measured against). ``workers``: processes the fast search's folds run on (default ``WORKERS``,
    at most the machine's cores; 1 runs them here); the result does not depend on it."""
    if search not in SEARCHES:
        raise ValueError(f"unknown search {search!r}; expected one of {', '.join(SEARCHES)}")
    candidates, left_out = auto_candidates(tuple(candidates), data) if model == AUTO else (tuple(candidates), "")
    # one BLAS thread (solver.blas), scipy's too: the residual's kernels and the folds' QRs are scipy's
    with one_blas_thread(uses_scipy=True):
        result = _combined(nominal, data, model, method, holdout, qp, distance_tol_mm, loss, folds, candidates,
                           on_step or (lambda _: None), hyper_seed, search,
                           workers or max(1, min(WORKERS, os.cpu_count() or 1)))
    if left_out and result.selection is not None:
        result = replace(result, selection=replace(result.selection, reason=f"{result.selection.reason}; {left_out}"))
    return result


def auto_candidates(candidates: tuple[str, ...], data: Measurements) -> tuple[tuple[str, ...], str]:
    """The ``candidates`` ``auto`` may score on ``data``, and why it leaves any out ("" when it
    keeps them all). Backlash is a function of where each configuration was approached from; on
    readings that do not record it (``Measurements.approach_recorded``) the approach is inferred
    from the row order, which on a raster grid goes with position and after each removed row is
    wrong, so a backlash term fitted to it is fitted to the order, not to the arm: the folds,
    drawn from the same order, may keep it where new poses gain nothing (the UR5 set)."""
    if data.approach_recorded:
        return candidates, ""
    kept = tuple(c for c in candidates if "backlash" not in parse_model(c))
    if kept == candidates:
        return candidates, ""
    if not kept:
        raise ValueError("every candidate has backlash, and these readings do not record their approach")
    left = [c for c in candidates if c not in kept]
    return kept, (f"the backlash candidates ({', '.join(left)}) were left out: these readings do not record "
                  "where each configuration was approached from (the CSV's from_q columns), and backlash fitted "
                  "to the approach inferred from the row order would model the order, not the arm")


def inferred_approach_warning(model: str, data: Measurements) -> str:
    """The warning for a backlash model the user names on readings whose approach is inferred
    (``auto_candidates``' reason; "" when there is nothing to warn of): it is fitted as asked."""
    if model == AUTO or data.approach_recorded or "backlash" not in parse_model(model):
        return ""
    return (f"{model} fits backlash to an approach inferred from the row order (these readings do not record it, "
            "as a CSV's from_q columns would): each configuration is taken to be approached from the row before it")


@dataclass
class _Scores:
    """What the folds found, per candidate: fold RMSEs, parameter counts, time, and the last
    fold's residual hyperparameters (the final fit's start) and effective parameters."""

    rmse: dict[str, list[float]] = field(default_factory=dict)
    identified: dict[str, int] = field(default_factory=dict)
    effective: dict[str, float] = field(default_factory=dict)
    hyper: dict[str, Hyperparameters] = field(default_factory=dict)
    spent: dict[str, float] = field(default_factory=dict)

    def add(self, name: str, rmse: float, identified: int, seconds: float,
            hyper: Hyperparameters | None = None, effective: float | None = None) -> None:
        self.rmse.setdefault(name, []).append(rmse)
        self.identified[name] = identified
        self.spent[name] = self.spent.get(name, 0.0) + seconds
        if hyper is not None:
            self.hyper[name] = hyper
        if effective is not None:
            self.effective[name] = effective

    def table(self, names: Sequence[str]) -> tuple[CandidateScore, ...]:
        return tuple(CandidateScore(
            model=n, fold_rmse_mm=np.asarray(self.rmse[n]),
            n_parameters=self.identified[n] + (self.hyper[n].count if n in self.hyper else 0),
            effective_parameters=self.identified[n] + self.effective.get(n, 0.0),
            time_s=self.spent[n]) for n in names if n in self.rmse)


def _combined(nominal: RobotModel, data: Measurements, model: str, method: str, holdout: np.ndarray | None,
              qp: str, distance_tol_mm: float | None, loss: str, folds: int, candidates: tuple[str, ...],
              step: Callable[[str], None], hyper_seed: int, search: str, workers: int) -> CalibrationResult:
    held = np.asarray([] if holdout is None else holdout, dtype=int)
    fit = data.select(~np.isin(data.pose, held))
    started = time.perf_counter()
    if model != AUTO:
        physical, _ = split_model(model)
        step(f"{physical}: fit on the calibration poses")
        full = calibrate(nominal, data, method, holdout=held.tolist(), qp=qp, distance_tol_mm=distance_tol_mm,
                         loss=loss, model=physical)
        residuals = pose_residuals(full.model, _trusted(full, fit))
        return with_residual(full, data, held, find_hyperparameters(*residuals, seed=hyper_seed), residuals)
    fold_ids = fold_pose_ids(fit.pose_ids(), folds)
    fits = dict(method=method, qp=qp, distance_tol_mm=distance_tol_mm, loss=loss)
    if search == "fast" and _linearisable(method, loss, nominal):
        scores = _fast_scores(nominal, fit, fold_ids, candidates, fits, step, hyper_seed, workers)
    else:
        scores = _exact_scores(nominal, fit, fold_ids, candidates, fits, step, hyper_seed)
    table = scores.table(candidates)
    chosen, reason = choose(table)
    physical, with_res = split_model(chosen)
    step(f"{chosen}: fit on the calibration poses")
    full = calibrate(nominal, data, method, holdout=held.tolist(), qp=qp, distance_tol_mm=distance_tol_mm,
                     loss=loss, model=physical)
    if with_res:
        # starts from the last fold's (80 % of these poses): the folds are scored already
        residuals = pose_residuals(full.model, _trusted(full, fit))
        hyper = find_hyperparameters(*residuals, seed=hyper_seed, start=scores.hyper.get(chosen))
        full = with_residual(full, data, held, hyper, residuals)
    selection = Selection(folds=folds, n_poses=len(fit.pose_ids()), candidates=table, chosen=chosen,
                          reason=reason, time_s=time.perf_counter() - started)
    return replace(full, model_name=chosen, selection=selection)


def _linearisable(method: str, loss: str, nominal: RobotModel) -> bool:
    """Whether the fast search's folds are the method's own fits: least squares on the points
    (``sum``; ``minimax`` with one SMR has no distance to constrain and gives the sum's answer),
    with weights that are one or a reading's own (``outlier``, ``linear``)."""
    return (method == "sum" or (method == "minimax" and nominal.n_smrs == 1)) and loss in ("outlier", "linear")


def _exact_scores(nominal: RobotModel, fit: Measurements, fold_ids: list[np.ndarray], candidates: tuple[str, ...],
                  fits: dict, step: Callable[[str], None], hyper_seed: int) -> _Scores:
    """Every candidate on every fold, each physical part fitted by ``solver.calibrate`` once per
    fold (its ``+residual`` candidate reuses that fit, with the fold's kernel as the fast search
    has it)."""
    parts = {name: split_model(name) for name in candidates}
    physicals = list(dict.fromkeys(p for p, _ in parts.values()))
    needs_residual = {p for p, r in parts.values() if r}
    scores = _Scores()
    for f, ids in enumerate(fold_ids):
        inside = np.isin(fit.pose, ids)
        train, test = fit.select(~inside), fit.select(inside)
        step(f"fold {f + 1} of {len(fold_ids)}: every candidate")
        mine: dict[str, _PhysicalFit] = {}
        for p in dict.fromkeys([GEOMETRIC, *physicals] if needs_residual else physicals):
            t0 = time.perf_counter()
            r = calibrate(nominal, train, fits["method"], holdout=0, qp=fits["qp"],
                          distance_tol_mm=fits["distance_tol_mm"], loss=fits["loss"], model=p)
            mine[p] = _PhysicalFit(r.model, len(r.identified), _trusted(r, train), time.perf_counter() - t0)
        kernel = _FoldKernel.of(mine[GEOMETRIC], hyper_seed) if needs_residual else None
        for p in physicals:
            residual = None
            t0 = time.perf_counter()
            if kernel is not None and p in needs_residual:
                residual = kernel.residual(mine[p])
            t_fit = mine[p].seconds + time.perf_counter() - t0
            for name, (q, with_res) in parts.items():
                if q == p:
                    t1 = time.perf_counter()
                    rmse = _rmse(mine[p].model, residual if with_res else None, test)
                    scores.add(name, rmse, mine[p].identified, t_fit + time.perf_counter() - t1,
                               *((residual.hyper, residual.effective_parameters) if with_res and residual else ()))
        step(f"fold {f + 1} of {len(fold_ids)}: done")
    return scores


# ----------------------------------------------------------------------------- the fast search

def _term_parts(physical: str) -> tuple[str, ...]:
    """The physical parts of a combination, ``periodic1`` read as ``periodic``: what nesting and
    the superset are about (the first harmonic's columns are the periodic term's first ones)."""
    return tuple("periodic" if p == PERIODIC1 else p for p in parse_model(physical))


@dataclass(frozen=True)
class _Fold:
    """One fold, linearised: the geometric fit on its training poses, the superset model at it,
    and the QR factor of the superset's weighted Jacobian on the training poses."""

    train: Measurements
    test: Measurements
    geometric: CalibrationResult
    superset: RobotModel
    q: np.ndarray                     # (m, S) Q of the factor
    r: np.ndarray                     # (S, S) R of the factor
    r_start: np.ndarray               # (S, S) R of the superset's Jacobian where the fits start
    root: np.ndarray                  # (3 n_train,) square roots of the geometric fit's weights
    weights: np.ndarray               # (n_train,) those weights, per reading
    start_qtr: np.ndarray             # (S,) Q^T of the weighted residual where every candidate starts

    def start(self, physical: str) -> RobotModel:
        """Where ``physical``'s fit starts: the fold's geometric fit with a zero term for each of
        its parts, a compliance term the superset's (the same joints, chosen from the same
        training configurations: ``default_compliant_joints`` costs a chain walk and a design).
        Its terms being zero, its points are the geometric fit's, bit for bit (tested): the
        first chord step's projected residual, ``start_qtr``, is every candidate's."""
        parts = parse_model(physical)
        model = self.geometric.model
        if "compliance" in parts and model.compliance is None:
            model = replace(model, compliance=self.superset.compliance)
        return with_model(model, self.train, parts)


def _linearise(nominal: RobotModel, train: Measurements, test: Measurements, terms: tuple[str, ...],
               fits: dict) -> _Fold:
    import scipy.linalg             # here: `cell solve --method sum` imports no scipy (solver.blas)
    geometric = calibrate(nominal, train, "sum", holdout=0, loss=fits["loss"], model=GEOMETRIC)
    weights = np.ones(len(train))
    robust = geometric.solver.robust
    if robust is not None:
        for d in robust.downweighted:
            weights[(train.pose == d.pose) & (train.smr == (d.smr or 1) - 1)] = d.weight
    superset = with_model(geometric.model, train, terms)
    q_pose, rows = train.joints_by_pose()
    _, jac = identification_jacobian(superset, q_pose, train.smr, rows, train.approach_by_pose())
    root = np.repeat(np.sqrt(weights), 3)
    q, r = scipy.linalg.qr(jac.reshape(-1, jac.shape[2]) * root[:, None], mode="economic", overwrite_a=True,
                           check_finite=False)
    # which parameters are identified is decided, as solver.calibrate decides it, on the
    # unweighted Jacobian at the registered nominal (where every fit starts)
    _, start = identification_jacobian(with_model(geometric.nominal, train, terms), q_pose, train.smr, rows,
                                       train.approach_by_pose())
    r_start = scipy.linalg.qr(start.reshape(-1, start.shape[2]), mode="r", overwrite_a=True, check_finite=False)[0]
    return _Fold(train, test, geometric, superset, q, r, r_start[:r.shape[0]], root, weights,
                 q.T @ _weighted_residual(geometric.model, train, root))


def _weighted_residual(model: RobotModel, train: Measurements, root: np.ndarray) -> np.ndarray:
    """(3 n_train,) ``model``'s point residuals on the fold's training readings times the square
    roots of their weights: what the chord steps project on the fold's Q."""
    return (point_positions(model, train.q, train.smr, train.approach) - train.xyz).ravel() * root


@dataclass(frozen=True)
class _PhysicalFit:
    """A physical candidate fitted on a fold's training poses. The point positions the fit has
    computed anyway are kept for what needs them again (its residual's training data, its
    residual candidate's test RMSE): a compliance model's cost as much as a Gauss-Newton step."""

    model: RobotModel
    identified: int
    trusted: Measurements             # the training readings the fit trusts (the residual's)
    seconds: float
    trusted_points: np.ndarray | None = None    # the model's positions of ``trusted``'s readings
    test_points: np.ndarray | None = None       # ... and of the fold's test readings, once scored

    @cached_property
    def residuals(self) -> tuple[np.ndarray, np.ndarray]:
        """``pose_residuals`` of the fit on its trusted readings (the residual's training data)."""
        return pose_residuals(self.model, self.trusted, self.trusted_points)

    def scored(self, test: Measurements) -> tuple["_PhysicalFit", float]:
        """This fit with its positions of the ``test`` readings, and its test RMSE (the time it
        took counted in its seconds)."""
        t0 = time.perf_counter()
        points = point_positions(self.model, test.q, test.smr, test.approach)
        rmse = _rmse(self.model, None, test, points)
        return replace(self, test_points=points, seconds=self.seconds + time.perf_counter() - t0), rmse


def _physical_fit(nominal: RobotModel, fold: _Fold, physical: str, fits: dict) -> _PhysicalFit:
    """``physical``'s least-squares fit on the fold's training poses, from the fold's factor
    (module docstring, 1), or by ``solver.calibrate`` where the robust weights would differ."""
    import scipy.linalg
    t0 = time.perf_counter()
    train = fold.train
    start = fold.start(physical)
    names = start.layout.names
    index = fold.superset.layout.index
    cols = np.array([index[n] for n in names])
    scale = start.parameter_scale()
    ident = analyse(fold.r_start[:, cols], scale, list(names), preference=start.layout.preference)
    free = ident.identified
    block = fold.r[:, cols[free]] * scale[free]
    model = start
    for step in range(CHORD_STEPS):
        if step == 0:
            qtr = fold.start_qtr            # at the start: the fold's (``_Fold.start``)
        else:
            qtr = fold.q.T @ _weighted_residual(model, train, fold.root)
        dx = scipy.linalg.lstsq(block, -qtr, check_finite=False)[0]
        delta = np.zeros(len(names))
        delta[free] = dx * scale[free]
        model = model.retract(delta)
        if np.linalg.norm(dx) <= CHORD_TOL:
            break
    # the chord's fixed point has J0^T r = 0, the fit's J^T r = 0: they differ by (J - J0)^T r,
    # small but not nothing where the candidate leaves a large residual; Gauss-Newton steps
    # with the Jacobian at the point close it (quadratically: one or two)
    q_pose, rows = train.joints_by_pose()
    approach = train.approach_by_pose()
    for _ in range(EXACT_STEPS):
        # the identified columns alone (the others, 12-42 of 35-119 on the UR5 folds, are not
        # computed: each column is the full Jacobian's, bit for bit)
        points, jac = identification_jacobian(model, q_pose, train.smr, rows, approach, columns=free)
        residual = (points - train.xyz).ravel() * fold.root
        a = jac.reshape(-1, free.size) * (scale[free] * fold.root[:, None])
        dx = scipy.linalg.lstsq(a, -residual, check_finite=False, lapack_driver="gelsy")[0]
        delta = np.zeros(len(names))
        delta[free] = dx * scale[free]
        model = model.retract(delta)
        if np.linalg.norm(dx) <= CHORD_TOL:
            break
    kept: np.ndarray | None = None
    if fits["loss"] != "linear":
        kept = point_positions(model, train.q, train.smr, train.approach)
        norms = np.linalg.norm(kept - train.xyz, axis=1)
        scale_mm = float(np.median(norms)) / CHI3_MEDIAN
        if not np.array_equal(loss_weights(norms, scale_mm * np.sqrt(3), fits["loss"]) < 1.0, fold.weights < 1.0):
            exact = calibrate(nominal, train, "sum", holdout=0, loss=fits["loss"], model=physical)
            return _PhysicalFit(exact.model, len(exact.identified), _trusted(exact, train), time.perf_counter() - t0)
    if (fold.weights == 1.0).all():
        return _PhysicalFit(model, int(free.size), train, time.perf_counter() - t0, kept)
    return _PhysicalFit(model, int(free.size), train.select(fold.weights == 1.0), time.perf_counter() - t0)


def _fast_scores(nominal: RobotModel, fit: Measurements, fold_ids: list[np.ndarray], candidates: tuple[str, ...],
                 fits: dict, step: Callable[[str], None], hyper_seed: int, workers: int) -> _Scores:
    """The module docstring's search: every candidate on every fold, the physical ones from the
    fold's factor, the residual ones with the fold's kernel. The folds' work runs as tasks on
    ``workers`` processes (``_pool``)."""
    parts = {name: split_model(name) for name in candidates}
    physicals = [p for p in dict.fromkeys(p for p, _ in parts.values()) if p != GEOMETRIC]
    terms = tuple(dict.fromkeys(t for p in [GEOMETRIC, *physicals] for t in _term_parts(p)))
    residuals = [(c, p) for c, (p, r) in parts.items() if r]
    n = len(fold_ids)
    folds: list[_Fold] = [None] * n            # type: ignore[list-item]
    physical_fits: list[dict[str, _PhysicalFit]] = [{} for _ in range(n)]
    test_rmse: list[dict[str, float]] = [{} for _ in range(n)]
    kernels: list[_FoldKernel] = [None] * n   # type: ignore[list-item]
    scored: list[list[tuple[str, float, int, float, Hyperparameters, float | None]]] = [[] for _ in range(n)]
    with _pool(workers) as pool:
        # per fold: its linearisation; then its physical candidates and its kernel, two tasks (so two
        # workers share five folds evenly); then its residual candidates. No task waits for
        # another fold's. Every task is deterministic: the result does not depend on the number
        # of workers or their timing. The last fold first: its residual task, which also finds the
        # table's effective parameters (an inverse per candidate), is the longest, and run last it
        # left the other worker idle while it ran
        pending: dict[Future[Any], tuple[str, int]] = {
            pool.submit(_linearise_task, nominal, fit, fold_ids[f], terms, fits): ("fold", f) for f in reversed(range(n))}
        left = [2] * n
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                kind, f = pending.pop(future)
                if kind == "fold":
                    folds[f] = future.result()
                    pending[pool.submit(_physical_task, nominal, folds[f], physicals, fits)] = ("physical", f)
                    pending[pool.submit(_kernel_task, nominal, folds[f], fits, hyper_seed, bool(residuals))] = \
                        ("kernel", f)
                    continue
                if kind == "residual":
                    scored[f] = future.result()
                    step(f"fold {f + 1} of {n}: residual candidates")
                    continue
                if kind == "physical":
                    for p, (fitted, rmse) in future.result().items():
                        physical_fits[f][p], test_rmse[f][p] = fitted, rmse
                else:
                    kernels[f] = future.result()
                    physical_fits[f][GEOMETRIC] = kernels[f].head
                    test_rmse[f][GEOMETRIC] = kernels[f].head_rmse
                left[f] -= 1
                if not left[f]:
                    step(f"fold {f + 1} of {n}: physical candidates")
                    if residuals:
                        pending[pool.submit(_residual_task, kernels[f], physical_fits[f], residuals, folds[f].test,
                                            f == n - 1)] = ("residual", f)
    scores = _Scores()
    for f in range(n):                   # in the candidates' order, fold by fold
        by_name = {row[0]: row for row in scored[f]}
        for name, (p, with_res) in parts.items():
            if with_res:
                _, rmse, identified, seconds, hyper, effective = by_name[name]
                scores.add(name, rmse, identified, seconds, hyper, effective)
            else:
                scores.add(name, test_rmse[f][p], physical_fits[f][p].identified, physical_fits[f][p].seconds)
    return scores


class _Inline(Executor):
    """An executor that runs each task when it is submitted (one worker: no process to start)."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        future: Future[Any] = Future()
        future.set_result(fn(*args, **kwargs))
        return future


def _pool(workers: int) -> Executor:
    """``workers`` forked processes for the folds' tasks, or the caller itself for one. Processes,
    not threads: the tasks are numpy and LAPACK on small matrices between Python steps, and two
    threads measured 0.97x one thread's wall time on the UR5 set at load 0.2 (the interpreter
    lock), 1.35x its CPU. Forked, so a worker starts in milliseconds with the caller's modules,
    the task's arguments and results pickled (a fold: its training readings and factors, ~2 MB)."""
    import multiprocessing            # here: the process pool's modules are for --model auto alone
    from concurrent.futures import ProcessPoolExecutor
    if workers <= 1 or "fork" not in multiprocessing.get_all_start_methods():    # no fork (Windows): inline
        return _Inline()
    import scipy.optimize  # noqa: F401  (imported once here, not by each worker: its first fit)
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("fork"),
                               initializer=_one_blas_thread)


def _one_blas_thread() -> None:
    """A forked worker's BLAS on one thread, as its parent's: OpenBLAS builds its thread pool
    anew in the child with its default size (every core), which measured 2.5x the CPU."""
    threadpool_limits(limits=1, user_api="blas")


def _linearise_task(nominal: RobotModel, fit: Measurements, ids: np.ndarray, terms: tuple[str, ...],
                    fits: dict) -> _Fold:
    inside = np.isin(fit.pose, ids)
    return _linearise(nominal, fit.select(~inside), fit.select(inside), terms, fits)


def _physical_task(nominal: RobotModel, fold: _Fold, physicals: list[str],
                   fits: dict) -> dict[str, tuple[_PhysicalFit, float]]:
    """Each of ``physicals`` fitted on the fold's training poses, and its test RMSE."""
    return {p: _physical_fit(nominal, fold, p, fits).scored(fold.test) for p in physicals}


def _kernel_task(nominal: RobotModel, fold: _Fold, fits: dict, hyper_seed: int, any_residual: bool) -> "_FoldKernel":
    """The fold's geometric fit (its test RMSE too) and, when a residual candidate needs it, its kernel."""
    head, rmse = _physical_fit(nominal, fold, GEOMETRIC, fits).scored(fold.test)
    return _FoldKernel.of(head, hyper_seed, rmse) if any_residual else _FoldKernel(head, None, None, hyper_seed, rmse)


def _residual_task(kernel: "_FoldKernel", physical_fits: dict[str, _PhysicalFit], residuals: list[tuple[str, str]],
                   test: Measurements, last: bool) -> list[tuple[str, float, int, float, Hyperparameters, float | None]]:
    """The (name, physical part) residual candidates on one fold: test RMSE,
    identified parameters, seconds, hyperparameters, and on the ``last`` fold the effective
    parameters (the table's)."""
    out = []
    for name, physical in residuals:
        fitted = physical_fits[physical]
        t0 = time.perf_counter()
        residual = kernel.residual(fitted)
        rmse = _rmse(fitted.model, residual, test, fitted.test_points)
        out.append((name, rmse, fitted.identified, fitted.seconds + time.perf_counter() - t0, residual.hyper,
                    residual.effective_parameters if last else None))
    return out


@dataclass(frozen=True)
class _FoldKernel:
    """A fold's residual kernel (module docstring, 2): hyperparameters fitted cold on the fold's
    geometric residual, and the length-scale basis every other residual candidate of the fold
    gets its amplitude and noise from (None when that fit found no smooth signal: its length
    scales say nothing, and each candidate is fitted cold)."""

    head: _PhysicalFit
    geometric: Hyperparameters | None     # None: no residual candidate needs it
    basis: LengthScaleBasis | None
    hyper_seed: int = HYPER_SEED          # the hyperparameter subset's (solver.residual)
    head_rmse: float = float("nan")       # the geometric fit's test RMSE, where the fold has a test set
    _unit: tuple[np.ndarray, np.ndarray] | None = None     # (inputs, their unit kernel), once made

    @classmethod
    def of(cls, head: _PhysicalFit, hyper_seed: int, head_rmse: float = float("nan")) -> "_FoldKernel":
        q, r = head.residuals
        hyper = find_hyperparameters(q, r, seed=hyper_seed)
        smooth = hyper.amplitude_mm2 > 10 * AMPLITUDE_BOUNDS_MM2[0]
        return cls(head, hyper, LengthScaleBasis.of(q, hyper.length_scales_rad, seed=hyper_seed) if smooth else None,
                   hyper_seed, head_rmse)

    def hyper(self, physical: _PhysicalFit) -> Hyperparameters:
        """``physical``'s residual hyperparameters on this fold's training poses."""
        assert self.geometric is not None, "the fold's kernel was not fitted"
        if physical is self.head:
            return self.geometric
        q, r = physical.residuals
        if self.basis is not None and q.shape[0] == self.basis.n_poses and np.array_equal(q, self.basis.q):
            return self.basis.fit(r, start=self.geometric)
        # another set of trusted poses (its own robust fit), or no smooth length scales to share
        return find_hyperparameters(q, r, seed=self.hyper_seed, start=self.geometric)

    def residual(self, physical: _PhysicalFit) -> ResidualModel:
        """``physical``'s residual on this fold's training poses; those that share the fold's
        length scales and inputs share its unit kernel matrix too."""
        residual = fit_residual(physical.model, physical.trusted, self.hyper(physical), physical.residuals)
        if self.geometric is None or not np.array_equal(residual.hyper.length_scales_rad,
                                                        self.geometric.length_scales_rad):
            return residual
        if self._unit is None or not np.array_equal(self._unit[0], residual.inputs_rad):
            unit = unit_kernel(residual.inputs_rad, residual.inputs_rad, self.geometric.length_scales_rad)
            object.__setattr__(self, "_unit", (residual.inputs_rad, unit))
        assert self._unit is not None
        return residual.factored_with(self._unit[1])
