"""Levenberg–Marquardt on the robot model.

Written here rather than taken from scipy because the parameters live on a manifold: the base
frame is stepped by composition (``RobotModel.retract``), which keeps the Jacobian exact at every
iterate with no re-parameterisation. Damping follows Nielsen's rule on a Marquardt-scaled system;
steps are taken in scaled units (1 mm ~ 1 mrad) so the stopping test means the same for every
parameter.

The damping is mu * diag(A): Marquardt's scaling makes the scaled system's diagonal one, so
Nielsen's starting mu0 = tau * max(diagonal) is ``TAU`` itself (a start believed good: the
registered one), the same for 100 readings as for 10^5. It was once 1e-6 * max(diag(A)) times
diag(A), a damping that grew with the number of readings (0.09 relative at 10,000 poses): LM
then crept through 8 steps to the minimum a Gauss-Newton step nearly reaches in one.

Stopping follows MINPACK's tests (``lmder``), which say when more iterations cannot change the
answer by more than the data resolve: the relative cost change, actual and predicted, below
``ftol``; the scaled step below ``xtol`` of the scaled parameters (tested before the step is
evaluated, and then not taken); the gradient orthogonal to the residuals (largest cosine between
r and a column of J below ``gtol``). Each result says which one stopped it, or that the iteration
cap did (then ``converged`` is false).

Every loop is bounded: ``max_iterations`` steps, and at most MAX_REJECTIONS damping increases per
step (the damping grows by 2, 4, 8, ... per rejection, so 1e30 is reached within about a dozen;
the bound holds even when a trial's cost is NaN). Non-finite residuals or Jacobians at the start
are an error rather than a fit, and a trial whose residuals or Jacobian are not finite is rejected.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Callable, Protocol

import numpy as np

from solver.kinematics import GridJacobian, reusing_jacobians
from solver.model import RobotModel

MAX_REJECTIONS = 64
FTOL = XTOL = 1.49012e-8      # sqrt(machine epsilon), MINPACK's lmder1 defaults
GTOL = 1e-10
TAU = 1e-6                    # Nielsen's starting damping, relative to the scaled diagonal

# why LM stopped (LMResult.reason)
BY_COST, BY_STEP, BY_GRADIENT = "relative cost change below ftol", "step below xtol", "gradient below gtol"
BY_DAMPING = "no step lowers the cost any further"
BY_CAP, BY_REJECTIONS = "iteration cap reached", "no step accepted within the damping bound"

class ResidualFn(Protocol):
    """Residuals (m,) and their Jacobian at ``model``: (m, P) over the full parameter vector, or
    with ``columns`` (distinct parameter indices) (m, len(columns)), column c the derivative by
    parameter ``columns[c]``. LM asks for its free columns only: at 10^4 poses x 3 SMRs the
    other 7 of 40 were ~2 of each trial's 15 ms of Jacobian and a third of its J^T J. Both arrays
    are fresh, and the caller may overwrite them (the robust fit weights the Jacobian in place:
    at 10^5 poses a copy per evaluation is 300 MB); a function of the model and the columns: LM
    may evaluate one model again."""

    def __call__(self, model: RobotModel, columns: np.ndarray | None = None, /) -> tuple[np.ndarray, np.ndarray]: ...


class NormalEquationsFn(Protocol):
    """What a ``ResidualFn`` may offer as its ``normal_equations`` attribute: at ``model``, the
    residuals (m,) with J^T J and J^T r of the ``columns`` of its Jacobian, to rounding what
    ``residuals(model, columns)`` gives, without J; or None where it cannot (LM then asks for J).
    LM's trials need only these: at 10^4 poses x 3 SMRs J (90,000 x 33) and its J^T J were 19 ms
    of a trial (``kinematics.grid_jacobian``)."""

    def __call__(self, model: RobotModel, columns: np.ndarray, /) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None: ...


@dataclass(frozen=True)
class LMResult:
    model: RobotModel
    residuals: np.ndarray
    gram: np.ndarray            # J^T J of the free columns at the solution
    cost: float                 # sum of squared residuals
    iterations: int
    converged: bool
    reason: str                 # which test stopped it (BY_*)
    _jacobian: Callable[[], np.ndarray] = field(repr=False, compare=False)

    @cached_property
    def jacobian(self) -> np.ndarray:
        """(m, len(free)) at the solution, the free columns in ``free`` order: the iterate's, or,
        when its normal equations came without it, evaluated on first use (the covariance needs
        only ``gram``)."""
        return self._jacobian()


def levenberg_marquardt(model: RobotModel, residuals: ResidualFn, free: np.ndarray,
                        max_iterations: int = 100, ftol: float = FTOL, xtol: float = XTOL,
                        gtol: float = GTOL, start: list[tuple[np.ndarray, np.ndarray | GridJacobian]] | None = None,
                        gram: np.ndarray | None = None) -> LMResult:
    """Minimise |r(model)|^2 over the parameters at indices ``free``. ``start``: a one-item list
    holding ``residuals(model)`` when the caller has it already (the identifiability test needs
    the same Jacobian; at 10^4 poses one evaluation is a tenth of the fit). The list is emptied:
    the arrays are handed over, so the caller's reference does not keep a 300 MB Jacobian (at
    10^5 poses) alive beside the fit's own; its Jacobian has every column (P), and ``gram`` is
    its J^T J if the caller has it (``Identifiability.gram``), or it is a ``GridJacobian`` (its
    normal equations, J never formed). Every other evaluation asks ``residuals`` for the
    ``free`` columns alone."""
    with reusing_jacobians():        # a dropped trial's or iterate's Jacobian memory serves the next
        return _levenberg_marquardt(model, residuals, free, max_iterations, ftol, xtol, gtol, start,
                                    gram if start else None)


def _levenberg_marquardt(model: RobotModel, residuals: ResidualFn, free: np.ndarray,
                         max_iterations: int, ftol: float, xtol: float, gtol: float,
                         start: list[tuple[np.ndarray, np.ndarray | GridJacobian]] | None, gram: np.ndarray | None) -> LMResult:
    free = np.asarray(free)
    scale = model.parameter_scale()[free]
    n_params = model.layout.size

    def evaluate(m: RobotModel) -> tuple[np.ndarray, np.ndarray]:
        """``residuals`` on the free columns, their count checked (a wrong one would pair
        derivatives with the wrong parameters)."""
        r_, J_ = residuals(m, free)
        if J_.shape != (r_.shape[0], free.size):
            raise ValueError(f"the residual function gave a {J_.shape} Jacobian for {r_.shape[0]} "
                             f"residuals and {free.size} columns asked for")
        return r_, J_

    # ``whole``: the iterate's Jacobian has every column (the caller's start), else only the free
    given = bool(start)
    r, first = start.pop() if start else evaluate(model)
    whole = given and not np.array_equal(free, np.arange(n_params))
    Jtr: np.ndarray | None = None        # J^T r of the iterate when its J was not formed
    J0: np.ndarray | None
    if isinstance(first, GridJacobian):  # the start's normal equations, every column
        gram, Jtr, J0 = first.gram, first.gradient[free], None
    else:
        J0 = first
    del first
    # the normal equations (of the free columns; the caller's start's are restricted below: at
    # 10^5 readings gathering the free columns cost more than the products). The scaled system's
    # condition is the identified set's, ~10^2-10^4, so squaring it loses nothing that counts.
    # They are formed once per Jacobian, when it comes, and tell whether it is finite: a NaN or
    # inf anywhere in J makes its column's sum of squares one (no pass over J of its own).
    if gram is None:
        assert J0 is not None
        gram = J0.T @ J0
    JtJ = gram
    if whole:
        JtJ = JtJ[np.ix_(free, free)]
    if not (np.isfinite(r).all() and np.isfinite(JtJ).all()):
        raise ValueError("the residuals or their Jacobian are not finite at the start; nothing to fit")
    J: np.ndarray | None = J0
    del J0
    cost = float(r @ r)

    normal: NormalEquationsFn | None = getattr(residuals, "normal_equations", None)

    def result(m: RobotModel, r_: np.ndarray, J_: np.ndarray | None, cost_: float, gram_: np.ndarray,
               it_: int, converged: bool, reason: str, whole_: bool) -> LMResult:
        """The fit at iterate ``m``; its free columns (of ``J_``, else evaluated) on first use."""
        def jac() -> np.ndarray:
            if J_ is None:
                return evaluate(m)[1]
            return J_[:, free] if whole_ else J_
        return LMResult(m, r_, gram_, cost_, it_, converged, reason, jac)

    mu, nu = None, 2.0
    it = 0
    for it in range(1, max_iterations + 1):
        A = JtJ * np.outer(scale, scale)
        if J is None:
            assert Jtr is not None      # every accepted trial brings its J, or its J^T r
            g = Jtr * scale
        else:
            g = ((J.T @ r)[free] if whole else J.T @ r) * scale
        norms = np.sqrt(np.diag(A)) * np.sqrt(cost)
        if cost == 0.0 or (np.abs(g) <= gtol * np.maximum(norms, 1e-300)).all():
            return result(model, r, J, cost, JtJ, it - 1, True, BY_GRADIENT, whole)
        diag = np.maximum(np.diag(A), 1e-12 * np.diag(A).max())
        if mu is None:
            mu = TAU
        # the scaled step test comes before the trial is evaluated: a step below xtol cannot change
        # the answer by more than xtol, so it is not taken (MINPACK evaluates it first; here that
        # is a Jacobian, the last of a 10^4-pose fit's four, and the step is rejected as
        # often as not)
        x_norm = float(np.linalg.norm(model.parameter_vector()[free] / scale))
        J_new: np.ndarray | None = None
        Jtr_new: np.ndarray | None = None
        for _ in range(MAX_REJECTIONS):
            step_s = -np.linalg.solve(A + mu * np.diag(diag), g)
            if np.linalg.norm(step_s) <= xtol * (xtol + x_norm):
                return result(model, r, J, cost, JtJ, it, True, BY_STEP, whole)
            full = np.zeros(n_params)
            full[free] = step_s * scale
            trial = model.retract(full)
            # A and g hold what the step needs of the iterate's Jacobian, so it (and a rejected
            # trial's) is let go before the trial is evaluated: the trial is written into its
            # memory (``reusing_jacobians``), not into fresh pages, and the fit holds one
            # Jacobian, not two. Should the fit then stop at this iterate, it is evaluated again.
            # Where the objective gives the normal equations without J, the trial is those.
            J = J_new = None
            solved = normal(trial, free) if normal is not None else None
            if solved is not None:
                r_new, JtJ_new, Jtr_new = solved
                if JtJ_new.shape != (free.size, free.size) or Jtr_new.shape != (free.size,):
                    raise ValueError(f"the normal equations came {JtJ_new.shape}, {Jtr_new.shape} for "
                                     f"{free.size} columns asked for")
            else:
                r_new, J_new = evaluate(trial)
                Jtr_new = None
            cost_new = float(r_new @ r_new)
            predicted = -(step_s @ g) - 0.5 * step_s @ A @ step_s   # > 0 for a descent step
            rho = (cost - cost_new) / max(2.0 * predicted, 1e-300)  # cost = |r|^2, model 2x
            if cost_new < cost:
                if J_new is not None:
                    JtJ_new = J_new.T @ J_new
                if np.isfinite(JtJ_new).all() and (Jtr_new is None or np.isfinite(Jtr_new).all()):
                    mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                    nu = 2.0
                    break
            mu *= nu
            nu *= 2.0
            if mu > 1e30:
                return result(model, r, None, cost, JtJ, it, True, BY_DAMPING, False)
        else:
            return result(model, r, None, cost, JtJ, it, False, BY_REJECTIONS, False)
        small_gain = cost - cost_new <= ftol * cost and 2.0 * predicted <= ftol * cost and rho <= 2.0
        model, r, J, Jtr, cost, JtJ, whole = trial, r_new, J_new, Jtr_new, cost_new, JtJ_new, False
        if small_gain:
            return result(model, r, J, cost, JtJ, it, True, BY_COST, False)
    return result(model, r, J, cost, JtJ, it, False, BY_CAP, whole)
