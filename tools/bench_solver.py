#!/usr/bin/env python3
"""Solver benchmark: ratios measured in one run, on one machine, against baselines run alongside.

1. The minimax pipeline (registration, identifiability, LM ``sum``, SQP) on 100 poses x 3 SMRs:
   wall time (target < 0.2 s).
2. The same constrained epigraph problem (min t s.t. F_i <= t, |rt_l| <= tau_l) from the same
   ``sum`` warm start, solved by our SQP and by scipy's SLSQP with the same analytic gradients:
   time ratio (target >= 10x) and objective agreement (target within 0.1 %).
3. Scaling: the pipeline on 100, 1,000 and 10,000 poses; time per pose relative to 100 poses
   (linear growth keeps the ratio near 1 or below).

    python tools/bench_solver.py [--repeat 5] [--seed 1]
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table
from scipy.optimize import minimize
from threadpoolctl import threadpool_limits

from drivers.sim.world import make_world
from solver.calibrate import calibrate
from solver.identifiability import analyse
from solver.lm import levenberg_marquardt
from solver.minimax import DistanceConstraints, MinimaxProblem, minimax_sqp
from solver.robotfile import load_robot
from solver.objectives import point_residuals
from solver.registration import register

ROBOT = Path(__file__).resolve().parent.parent / "plans" / "robots" / "irb2600.yaml"


def timed(fn, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), out


def slsqp_epigraph(model, data, free, cons):
    """scipy SLSQP on the same problem, variables (scaled step from the warm start, t)."""
    problem = MinimaxProblem(data, free, cons)
    scale = problem.scale(model)
    n_params = scale.size
    full = len(model.parameter_names())
    cache: dict[bytes, tuple] = {}

    def blocks(x):
        key = x.tobytes()
        if key not in cache:
            step = np.zeros(full)
            step[free] = x * scale
            lin = problem.linearise(model.retract(step))
            cache.clear()
            cache[key] = (lin.model, lin.F, lin.grads)
        return cache[key]

    def epigraph(z):
        _, F, _ = blocks(z[:-1])
        return z[-1] - F

    def epigraph_jac(z):
        _, _, grads = blocks(z[:-1])
        return np.c_[-grads, np.ones(grads.shape[0])]

    def distance(z):
        m, _, _ = blocks(z[:-1])
        _, d = problem.constraint_rows(m)
        return -d

    def distance_jac(z):
        m, _, _ = blocks(z[:-1])
        C, _ = problem.constraint_rows(m)      # rows of rt - tau <= 0 and -rt - tau <= 0
        return np.c_[-C, np.zeros(C.shape[0])]

    z0 = np.r_[np.zeros(n_params), blocks(np.zeros(n_params))[1].max()]
    res = minimize(lambda z: z[-1], z0, jac=lambda z: np.r_[np.zeros(n_params), 1.0], method="SLSQP",
                   constraints=[{"type": "ineq", "fun": epigraph, "jac": epigraph_jac},
                                {"type": "ineq", "fun": distance, "jac": distance_jac}],
                   options={"maxiter": 2000, "ftol": 1e-14})
    _, F, _ = blocks(res.x[:-1])
    return float(F.max()), int(res.nit), bool(res.success)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    console = Console()
    nominal = load_robot(ROBOT)
    world = make_world(nominal, seed=args.seed)
    data, _ = world.dataset(100, args.seed)
    calibrate(nominal, data, "minimax")                      # warm up imports and caches

    pipeline_s, result = timed(lambda: calibrate(nominal, data, "minimax"), args.repeat)

    with threadpool_limits(limits=1, user_api="blas"):
        initial = register(nominal, data)
        objective = point_residuals(data)
        free = analyse(objective(initial)[1], initial.parameter_scale(), initial.parameter_names()).identified
        warm = levenberg_marquardt(initial, objective, free).model
        cons = DistanceConstraints.from_data(data, warm.n_smrs)
        sqp_s, sqp = timed(lambda: minimax_sqp(warm, data, free, cons), args.repeat)
        slsqp_s, (slsqp_phi, slsqp_iter, slsqp_ok) = timed(lambda: slsqp_epigraph(warm, data, free, cons),
                                                           max(1, args.repeat // 2))
    ours_phi = float(sqp.F.max())

    table = Table(title="kincell solver benchmark (IRB 2600, simulated, 3 SMRs)")
    for col in ("case", "time", "ratio", "note"):
        table.add_column(col)
    table.add_row("minimax pipeline, 100 poses", f"{pipeline_s * 1e3:.1f} ms",
                  f"{pipeline_s / 0.2:.2f} of the 0.2 s budget",
                  f"active {result.solver.minimax.active_set}, KKT {result.solver.minimax.kkt_residual:.1e}")
    table.add_row("SQP alone (our OSQP SQP)", f"{sqp_s * 1e3:.1f} ms", "1.00 (baseline)",
                  f"max F = {ours_phi:.6f} mm², {sqp.iterations} iterations")
    table.add_row("scipy SLSQP, same problem", f"{slsqp_s * 1e3:.1f} ms", f"{slsqp_s / sqp_s:.1f}x slower",
                  f"max F = {slsqp_phi:.6f} mm² ({(slsqp_phi / ours_phi - 1) * 100:+.4f} %), "
                  f"{slsqp_iter} iterations, success={slsqp_ok}")
    base_per_pose = pipeline_s / 100
    for n in (1000, 10000):
        big, _ = world.dataset(n, args.seed + n)
        t, r = timed(lambda: calibrate(nominal, big, "minimax"), 1 if n > 1000 else max(1, args.repeat // 2))
        table.add_row(f"minimax pipeline, {n} poses", f"{t * 1e3:.0f} ms",
                      f"{t / n / base_per_pose:.2f} x time/pose of 100 poses",
                      f"converged={r.solver.converged}")
    console.print(table)


if __name__ == "__main__":
    main()
