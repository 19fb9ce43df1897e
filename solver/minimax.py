"""The robust calibration of Mao et al. 2019: minimise max_i F_i under distance invariance, by SQP.

    min_x max_i F_i(x)   s.t.  |rt_l(x)| <= tau_l,   rt_l = |s_a - s_b| - mean_j |y_aj - y_bj|

Distance invariance (their eqs. 8-9, (rt_l)^2 <= eps) is imposed as the equivalent pair of
constraints -tau <= rt <= tau (tau = sqrt(eps)), whose linearisation does not vanish at rt = 0.
By default tau_l is three standard errors of the measured mean distance: the fixture may not
disagree with what the tracker saw by more than the tracker's own evidence allows.

Each SQP iteration solves the QP of ``solver.qp`` (eq. 18) with the Gauss-Newton Lagrangian
Hessian sum_i lam_i 2 J_i^T J_i (in place of the paper's BFGS: exact to first order here and
positive definite from the first step), then backtracks on the merit max_i F_i + rho * violation.
It starts from the ``sum`` solution (the paper's III-E). With one SMR there is one F: minimax is
the ``sum`` problem, and that solution is returned at once.

Every QP's status is checked: a subproblem OSQP leaves unsolved is solved again by the
primal-dual iteration; if that fails too the SQP stops there, unconverged, and says so. A step
is never taken on an unsolved QP.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from solver.kinematics import identification_jacobian
from solver.measurements import Measurements
from solver.model import RobotModel
from solver.qp import QP_SOLVERS, MinimaxQP, QPSolution, solve_primal_dual

PAIRS = ((0, 1), (1, 2), (2, 0))
LAMBDA_FLOOR = 0.02   # keeps H positive definite when one SMR's multiplier is 0

# why the SQP stopped (MinimaxResult.reason)
BY_ONE_SMR = "one SMR: minimax is the sum problem, solved by the sum fit"
BY_PREDICTION = "predicted decrease below tolerance"
BY_NO_DESCENT = "no descent the linearisation can see"
BY_SQP_CAP = "SQP iteration cap reached"


@dataclass(frozen=True)
class DistanceConstraints:
    pairs: tuple[tuple[int, int], ...]
    measured_mm: np.ndarray    # (l,) mean measured distance of each pair
    tau_mm: np.ndarray         # (l,) allowed deviation |rt_l|

    @classmethod
    def from_data(cls, data: Measurements, n_smrs: int, tau_mm: float | None = None,
                  n_sigma: float = 3.0) -> "DistanceConstraints":
        _, _, xyz = data.pose_table(n_smrs)
        pairs, means, taus = [], [], []
        for a, b in PAIRS[: (3 if n_smrs == 3 else n_smrs - 1)]:
            dist = np.linalg.norm(xyz[:, a] - xyz[:, b], axis=1)
            dist = dist[np.isfinite(dist)]
            if dist.size < 2:
                continue
            pairs.append((a, b))
            means.append(dist.mean())
            taus.append(tau_mm if tau_mm is not None else n_sigma * dist.std(ddof=1) / np.sqrt(dist.size))
        return cls(tuple(pairs), np.asarray(means), np.asarray(taus))

    def deviation(self, model: RobotModel) -> np.ndarray:
        """rt_l: model distance minus measured distance, (l,) mm."""
        return np.array([np.linalg.norm(model.smrs[a] - model.smrs[b]) for a, b in self.pairs]) \
            - self.measured_mm


@dataclass(frozen=True)
class MinimaxResult:
    model: RobotModel
    F: np.ndarray              # (k,) final F_i, mm^2
    lam: np.ndarray            # (k,) multipliers of the F_i <= phi rows
    mu: np.ndarray             # (2l,) multipliers of the distance constraints
    active: list[int]          # 0-based SMRs with F_i = phi at the optimum
    kkt_residual: float        # relative: stationarity, multiplier sum, complementarity, feasibility
    constraint_deviation_mm: np.ndarray
    iterations: int
    qp_iterations: int
    converged: bool
    reason: str                # which test stopped it (BY_*, or the QP failure)
    qp_fallbacks: int          # subproblems OSQP left unsolved and the primal-dual QP solved
    time_s: float
    jacobian: np.ndarray       # (3N, P) at the solution, full parameter vector
    residuals: np.ndarray


@dataclass(frozen=True)
class Linearisation:
    """F_i, their gradients and Gauss-Newton Hessians at one model, in scaled free coordinates."""

    model: RobotModel
    F: np.ndarray              # (k,) mm^2
    grads: np.ndarray          # (k, p)
    hessians: np.ndarray       # (k, p, p): 2 J_i^T J_i
    residuals: np.ndarray      # (3N,) model - measured
    jacobian: np.ndarray       # (3N, P) full parameter vector


@dataclass(frozen=True)
class MinimaxProblem:
    """min max_i F_i s.t. distance invariance, over the parameters ``free`` (scaled by the
    model's 1 mm ~ 1 mrad units)."""

    data: Measurements
    free: np.ndarray
    constraints: DistanceConstraints

    def scale(self, model: RobotModel) -> np.ndarray:
        return model.parameter_scale()[self.free]

    def linearise(self, model: RobotModel) -> Linearisation:
        q_pose, pose_of_row = self.data.joints_by_pose()
        p, J = identification_jacobian(model, q_pose, self.data.smr, pose_of_row, self.data.approach_by_pose())
        r = p - self.data.xyz
        scale = self.scale(model)
        F, grads, hessians = [], [], []
        for k in range(model.n_smrs):
            rows = self.data.smr == k
            rk = r[rows].ravel()
            Jk = J[rows][:, :, self.free].reshape(-1, self.free.size) * scale
            F.append(float(rk @ rk))
            grads.append(2.0 * Jk.T @ rk)
            hessians.append(2.0 * Jk.T @ Jk)
        return Linearisation(model, np.asarray(F), np.asarray(grads), np.asarray(hessians),
                             r.ravel(), J.reshape(-1, J.shape[2]))

    def constraint_rows(self, model: RobotModel) -> tuple[np.ndarray, np.ndarray]:
        """C s + d <= 0 for rt - tau <= 0 and -rt - tau <= 0, in scaled free coordinates."""
        cons, free, scale = self.constraints, self.free, self.scale(model)
        blocks = model.layout.smr_blocks
        rt = cons.deviation(model)
        C = np.zeros((2 * len(cons.pairs), free.size))
        d = np.zeros(2 * len(cons.pairs))
        for l, (a, b) in enumerate(cons.pairs):
            diff = model.smrs[a] - model.smrs[b]
            unit = diff / np.linalg.norm(diff)
            grad = np.zeros(model.layout.size)          # d rt_l / d x over the full vector
            grad[blocks[a]] = unit
            grad[blocks[b]] = -unit
            grad = grad[free] * scale
            C[2 * l], d[2 * l] = grad, rt[l] - cons.tau_mm[l]
            C[2 * l + 1], d[2 * l + 1] = -grad, -rt[l] - cons.tau_mm[l]
        return C, d

    def qp(self, lin: Linearisation, lam: np.ndarray) -> MinimaxQP:
        """The QP subproblem (eq. 18) at ``lin`` with Hessian sum_i lam_i 2 J_i^T J_i."""
        weights = np.maximum(lam, LAMBDA_FLOOR)
        H = np.einsum("k,kij->ij", weights, lin.hessians)
        H = H + 1e-12 * np.trace(H) / H.shape[0] * np.eye(H.shape[0])
        C, d = self.constraint_rows(lin.model)
        return MinimaxQP(H=H, A=lin.grads, b=lin.F - lin.F.max(), C=C, d=d)

    def violation(self, model: RobotModel) -> float:
        cons = self.constraints
        return float(np.maximum(np.abs(cons.deviation(model)) - cons.tau_mm, 0.0).sum())


def minimax_sqp(model: RobotModel, data: Measurements, free: np.ndarray,
                constraints: DistanceConstraints | None = None, qp_solver: str = "osqp",
                max_iterations: int = 50, tol: float = 1e-11,
                solve_qp: Callable[[MinimaxQP], QPSolution] | None = None) -> MinimaxResult:
    """Solve the constrained minimax problem from ``model`` (the ``sum`` solution). ``solve_qp``:
    a QP solver instance in place of ``qp_solver``'s (which still decides the fallback)."""
    start = time.perf_counter()
    solve_qp = solve_qp or QP_SOLVERS[qp_solver]()
    problem = MinimaxProblem(data, free, constraints or DistanceConstraints.from_data(data, model.n_smrs))
    scale = problem.scale(model)
    n_params = model.layout.size
    k = model.n_smrs
    lam = np.full(k, 1.0 / k)
    mu = np.zeros(2 * len(problem.constraints.pairs))
    rho = 0.0          # penalty of the merit function, raised to exceed the multipliers
    lin = problem.linearise(model)
    qp_iterations, fallbacks, converged, it, reason = 0, 0, False, 0, BY_SQP_CAP
    if k == 1 and not problem.constraints.pairs:
        return _result(problem, lin, np.ones(1), mu, 0, 0, 0, True, BY_ONE_SMR, start)
    for it in range(1, max_iterations + 1):
        phi = lin.F.max()
        qp = problem.qp(lin, lam)
        sol: QPSolution = solve_qp(qp)
        qp_iterations += sol.iterations
        if not sol.solved and qp_solver != "primal-dual":
            sol = solve_primal_dual(qp)
            qp_iterations += sol.iterations
            fallbacks += 1
        if not sol.solved:
            reason = f"QP subproblem not solved at SQP iteration {it}"
            break
        rho = max(rho, 2.0 * float(sol.mu.sum()),
                  1e-3 * phi / max(problem.constraints.tau_mm.max(initial=1e-3), 1e-6))
        step = np.zeros(n_params)
        step[free] = sol.step * scale
        predicted = sol.t - rho * np.maximum(qp.d, 0.0).sum()   # first-order merit change (<= 0)
        lam, mu = sol.lam, sol.mu
        if -predicted <= tol * phi:
            converged, reason = True, BY_PREDICTION
            break
        current = phi + rho * problem.violation(lin.model)
        alpha, trial = 1.0, None
        for _ in range(30):                     # backtracking, Armijo on the merit
            candidate = problem.linearise(lin.model.retract(alpha * step))
            if candidate.F.max() + rho * problem.violation(candidate.model) <= current + 1e-4 * alpha * predicted:
                trial = candidate
                break
            alpha *= 0.5
        if trial is None:
            converged = -predicted <= 1e-6 * phi    # no descent left that the model can see
            reason = BY_NO_DESCENT
            break
        lin = trial
        if alpha * np.linalg.norm(sol.step) < tol and -predicted <= 1e-6 * phi:
            converged, reason = True, BY_PREDICTION
            break
    return _result(problem, lin, lam, mu, it, qp_iterations, fallbacks, converged, reason, start)


def _result(problem: MinimaxProblem, lin: Linearisation, lam: np.ndarray, mu: np.ndarray, it: int,
            qp_iterations: int, fallbacks: int, converged: bool, reason: str, start: float) -> MinimaxResult:
    """The result at ``lin`` with its relative KKT residual: stationarity as MINPACK's gradient
    test measures it (each parameter's gradient against |r| times its Jacobian column, so it is
    small at a minimum even where every gradient is small, as with one SMR), the multipliers'
    sum, complementarity and feasibility."""
    F, phi = lin.F, lin.F.max()
    C, d = problem.constraint_rows(lin.model)
    stationarity = lam @ lin.grads + mu @ C
    column = np.sqrt(np.einsum("k,kii->i", np.maximum(lam, 0.0), lin.hessians) * 2.0 * max(phi, 1e-300))
    kkt = max(float(np.abs(stationarity / np.maximum(column, 1e-300)).max(initial=0.0)),
              abs(1.0 - lam.sum()), float(np.abs(lam * (F - phi)).max() / max(phi, 1e-300)),
              float(np.maximum(d, 0).max(initial=0) / max(problem.constraints.tau_mm.max(initial=1.0), 1e-12)))
    active = [i for i in range(F.size) if F[i] >= phi * (1.0 - 1e-6)]
    return MinimaxResult(model=lin.model, F=F, lam=lam, mu=mu, active=active, kkt_residual=float(kkt),
                         constraint_deviation_mm=problem.constraints.deviation(lin.model), iterations=it,
                         qp_iterations=qp_iterations, converged=converged, reason=reason, qp_fallbacks=fallbacks,
                         time_s=time.perf_counter() - start, jacobian=lin.jacobian, residuals=lin.residuals)
