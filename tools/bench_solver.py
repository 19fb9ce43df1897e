#!/usr/bin/env python3
"""Solver benchmark: ratios measured in one run, on one machine, against baselines run alongside.

Scale (the issue's figures), each against "today's code": the solver as it was at BASELINE, the
commit before the scale work, extracted with ``git archive`` into a temporary directory and run
on the very same readings in a subprocess of its own (so its memory is its own and nothing is
shared but the data file). Both sides run the same harness (CHILD) with one BLAS thread:

1. ``sum`` on 10,000 poses x 3 SMRs: solver time (target < 1 s);
2. ``sum`` on 100,000 poses x 3 SMRs: solver time (target < 10 s) and the process's peak
   resident memory (target < 2 GB; everything the process holds, data and imports included);
3. the minimax pipeline on 100 poses x 3 SMRs (target < 30 ms).

Times are the result's ``solver.time_s`` (registration to fit; the pipeline's own clock) as the
median of repeats, and the process CPU time of the same calls: on a machine shared with other
work the wall time includes waiting for a core, the CPU time does not.

Against an independent solver: scipy's Levenberg-Marquardt (``least_squares(method="lm")``,
MINPACK with its own finite-difference Jacobian) on the same 10,000 x 3 readings from the same
registered start, as one would write it without our solver: over the model's whole parameter
vector (MINPACK copes with the dependent columns), and, second row, over our identified
parameters only. In this process with one BLAS thread; the ratio is its time over our ``sum``
(``solver.time_s``, registration and identification included), measured alternately in the same
run (the issue's target: >= 100x).

What a user waits for: the process wall time of ``cell solve --method sum`` on 100 poses beside
the bare ``python -c "import numpy, scipy.linalg"`` (the issue's yardstick, the numerics a solver
needs; the sum fit itself now imports numpy's alone, docs/solver.md), alternated in the same
run, medians (target: within 1.5x), with the solver's own time from the calibration it wrote, and
the ratio of the two processes' CPU times (user + system), which a loaded machine disturbs less.

Reading the readings: ``read_measurements`` on the measurements CSV of 10,000 poses x 3 SMRs
(1,000 with ``--quick``), the column reading a good file gets, beside the row-by-row reading
(``_checked_rows``, what a bad file gets and every file got before) on the same rows in the
same run, medians.

Then the SQP itself: the constrained epigraph problem (min t s.t. F_i <= t, |rt_l| <= tau_l)
from the same ``sum`` warm start, solved by our SQP and by scipy's SLSQP with the same analytic
gradients: time ratio (target >= 10x) and objective agreement (target within 0.1 %).

    python tools/bench_solver.py [--repeat 5] [--seed 1] [--baseline COMMIT] [--no-baseline] [--quick]
                                 [--scipy-only]

``--quick``: the command's wall time (3 rounds) and the scipy comparison on 300 poses only.
``--scipy-only``: the scipy comparison alone (10,000 poses; 300 with ``--quick``), ``--repeat``
halved rounds as in the full run.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, TypeVar

import numpy as np
from rich.console import Console
from rich.table import Table
import yaml
from scipy.optimize import least_squares, minimize
from threadpoolctl import threadpool_limits

from drivers.sim.world import make_world
from solver.calibrate import calibrate
from solver.identifiability import analyse
from solver.kinematics import point_positions
from solver.lm import levenberg_marquardt
from solver.measurements import Measurements
from solver.minimax import DistanceConstraints, MinimaxProblem, minimax_sqp
from solver.model import RobotModel
from solver.robotfile import load_robot
from solver.objectives import point_residuals
from solver.registration import register

REPO = Path(__file__).resolve().parent.parent
T = TypeVar("T")
ROBOT = REPO / "plans" / "robots" / "irb2600.yaml"
BASELINE = "1355ea1"          # the solver before the scale work ("today's code" of the issue)

# Runs one case in a fresh process, on the code PYTHONPATH points at: readings from an .npz,
# ``calibrate`` repeated, a JSON line out (median solver time, median CPU time, peak RSS).
# The CPU time is the whole ``calibrate`` call (metrics included); ``time_s`` is the solver's own.
CHILD = r"""
import json, statistics, sys, time
from pathlib import Path
import numpy as np
from solver.calibrate import calibrate
from solver.measurements import Measurements
from solver.robotfile import load_robot
data_file, robot, method, repeat = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
d = np.load(data_file)
data = Measurements(d["pose"], d["smr"], d["q"], d["xyz"])
nominal = load_robot(Path(robot))
calibrate(nominal, data.of_poses(data.pose_ids()[:100]), method)      # imports and caches
times, cpu = [], []
for _ in range(repeat):
    start = time.process_time()
    result = calibrate(nominal, data, method)
    cpu.append(time.process_time() - start)
    times.append(result.solver.time_s)
# VmHWM: this process image's peak resident set (ru_maxrss would carry the forking parent's over)
hwm = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM:"))
print(json.dumps({"time_s": statistics.median(times), "cpu_s": statistics.median(cpu),
                  "peak_mb": hwm / 1024.0,
                  "rmse_mm": result.metrics["calibrated"].rmse_mm,
                  "iterations": result.solver.iterations}))
"""


def run_case(code_dir: Path, data_file: Path, method: str, repeat: int) -> dict:
    """CHILD on the solver in ``code_dir`` (one BLAS thread, as ``calibrate`` itself uses)."""
    env = dict(os.environ, PYTHONPATH=str(code_dir), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    out = subprocess.run([sys.executable, "-c", CHILD, str(data_file), str(ROBOT), method, str(repeat)],
                         env=env, cwd=tempfile.gettempdir(), capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"benchmark case failed on {code_dir}:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def baseline_tree(commit: str, into: Path) -> Path:
    """The solver (and the simulator it imports) as of ``commit``, extracted into ``into``."""
    archive = subprocess.run(["git", "-C", str(REPO), "archive", commit, "solver", "drivers"],
                             capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def timed(fn: Callable[[], T], repeat: int) -> tuple[float, T]:
    times: list[float] = []
    for _ in range(repeat):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), out


def slsqp_epigraph(model: RobotModel, data: Measurements, free: np.ndarray,
                   cons: DistanceConstraints) -> tuple[float, int, bool]:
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


def scipy_lm(nominal: RobotModel, data: Measurements, identified_only: bool) -> tuple[float, float, int]:
    """scipy's LM (MINPACK lmdif: its own forward-difference Jacobian) on the sum problem from
    our registered start, over every parameter or our identified ones: (its time in s, its RMSE
    in mm, its residual evaluations). Each evaluation is our ``point_positions``: its time is
    most of scipy's, so the ratio moves with our forward kinematics as well as with our fit."""
    start = register(nominal, data)
    free = np.arange(start.layout.size)
    if identified_only:
        free = analyse(point_residuals(data)(start)[1], start.parameter_scale(), start.parameter_names(),
                       preference=start.layout.preference).identified
    scale, size = start.parameter_scale()[free], start.layout.size

    calls = [0]

    def residuals(x: np.ndarray) -> np.ndarray:
        calls[0] += 1
        step = np.zeros(size)
        step[free] = x * scale
        return (point_positions(start.retract(step), data.q, data.smr) - data.xyz).ravel()

    began = time.perf_counter()
    res = least_squares(residuals, np.zeros(free.size), method="lm")
    return (time.perf_counter() - began, float(np.sqrt((res.fun.reshape(-1, 3) ** 2).sum(axis=1).mean())),
            calls[0])


# Our fit takes ~0.1 s at 10^4 poses, scipy's ~10 s: ours runs this many times in each round, so
# its median is not that of two samples a passing load can pull (scipy's are 10 s long each).
OURS_PER_ROUND = 5


def scipy_row(table: Table, world, n: int, args: argparse.Namespace, console: Console) -> None:
    """Our ``sum`` against scipy's LM on the same n x 3 readings, alternated, medians."""
    data, _ = world.dataset(n, args.seed + 7 * n)
    nominal = world.nominal
    ours: list[float] = []
    theirs: dict[bool, list[tuple[float, float, int]]] = {False: [], True: []}
    with threadpool_limits(limits=1, user_api="blas"):
        calibrate(nominal, data.of_poses(data.pose_ids()[:100]), "sum")          # caches warm
        for _ in range(max(1, args.repeat // 2)):
            console.log(f"sum on {n:,} poses: ours {OURS_PER_ROUND} times, then scipy's LM (all parameters, "
                        "then our identified ones)")
            for _ in range(OURS_PER_ROUND):
                result = calibrate(nominal, data, "sum")
                ours.append(result.solver.time_s)
            for identified_only in (False, True):
                theirs[identified_only].append(scipy_lm(nominal, data, identified_only))
    mine = statistics.median(ours)
    for identified_only, label in ((False, "all parameters"), (True, "our identified parameters")):
        other = statistics.median(t for t, _, _ in theirs[identified_only])
        evaluations = theirs[identified_only][0][2]
        ratio = other / mine
        table.add_row(f"scipy LM (lmdif), {label}, same {n:,} x 3 readings", f"{other * 1e3:.0f} ms",
                      f"{ratio:.1f}x our sum ({mine * 1e3:.0f} ms)",
                      f"target >= 100x: {'met' if ratio >= 100 else 'MISSED'}; RMSE scipy "
                      f"{theirs[identified_only][0][1]:.6f} mm, ours {result.metrics['calibrated'].rmse_mm:.6f} mm; "
                      f"scipy: {evaluations} residual evaluations, {other / evaluations * 1e3:.1f} ms each; "
                      f"load {os.getloadavg()[0]:.1f}")


BARE = "import numpy, scipy.linalg"


def command_row(table: Table, rounds: int, console: Console) -> None:
    """``cell solve --method sum`` on 100 poses, process wall time, beside the bare import.

    Both run as an installed program does, from compiled bytecode: under PYTHONDONTWRITEBYTECODE
    (set on our shared machines) the checkout's modules would be compiled from source in every
    process while numpy's and scipy's come compiled from their wheels, a cost no user waits for.
    The children write their bytecode under the temporary directory (PYTHONPYCACHEPREFIX, nothing
    in the checkout) in a first round that is not counted."""
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data"
        cell = [sys.executable, "-m", "cell.cli"]
        env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
        env["PYTHONPYCACHEPREFIX"] = str(Path(tmp) / "pycache")
        subprocess.run([*cell, "simulate", str(ROBOT), "--out", str(data), "--poses", "100", "--seed", "1"],
                       cwd=tmp, check=True, capture_output=True, env=env)
        out = Path(tmp) / "calibration.yaml"
        bare: list[float] = []
        solve: list[float] = []
        cpu: dict[int, list[float]] = {id(bare): [], id(solve): []}      # user + system of the child
        console.log(f"cell solve --method sum, 100 poses, against `python -c \"{BARE}\"`: {rounds} rounds "
                    "(and one to compile)")
        for counted in (False, *[True] * rounds):
            for argv, times in (([sys.executable, "-c", BARE], bare),
                                ([*cell, "solve", "--method", "sum", str(data), "--out", str(out)], solve)):
                began, used = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
                subprocess.run(argv, cwd=tmp, check=True, capture_output=True, env=env)
                if not counted:
                    continue
                times.append(time.perf_counter() - began)
                after = resource.getrusage(resource.RUSAGE_CHILDREN)
                cpu[id(times)].append(after.ru_utime + after.ru_stime - used.ru_utime - used.ru_stime)
        solver_s = float(yaml.safe_load(out.read_text())["solver"]["time_s"])
    ratio = statistics.median(solve) / statistics.median(bare)
    cpu_ratio = statistics.median(cpu[id(solve)]) / statistics.median(cpu[id(bare)])
    table.add_row("`cell solve --method sum`, 100 poses: process wall time",
                  f"{statistics.median(solve) * 1e3:.0f} ms (solver {solver_s * 1e3:.0f} ms)",
                  f"{ratio:.2f}x the bare import ({statistics.median(bare) * 1e3:.0f} ms); "
                  f"CPU {cpu_ratio:.2f}x ({statistics.median(cpu[id(solve)]) * 1e3:.0f} / "
                  f"{statistics.median(cpu[id(bare)]) * 1e3:.0f} ms)",
                  f"target <= 1.5x: {'met' if ratio <= 1.5 else 'MISSED'}; load {os.getloadavg()[0]:.1f}")


def reading_row(table: Table, world, poses: int, rounds: int, console: Console) -> None:
    """``read_measurements`` on ``poses`` x 3 readings, against the row-by-row reading of the same rows."""
    from solver.measurements import _checked_rows, _rows_of, measurements_csv, read_measurements
    data, _ = world.dataset(poses, 7)
    robot = load_robot(ROBOT)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "measurements.csv"
        path.write_text(measurements_csv(data))
        console.log(f"reading {len(data):,} rows: the column reading, then the row-by-row reading")

        def row_by_row() -> None:
            _checked_rows(_rows_of(path, robot))

        ours: list[float] = []
        theirs: list[float] = []
        for _ in range(rounds):
            for fn, times in ((lambda: read_measurements(path, robot), ours), (row_by_row, theirs)):
                began = time.perf_counter()
                fn()
                times.append(time.perf_counter() - began)
    mine, old = statistics.median(ours), statistics.median(theirs)
    table.add_row(f"read_measurements, {len(data):,} rows", f"{mine * 1e3:.0f} ms",
                  f"{old / mine:.1f}x faster than row by row ({old * 1e3:.0f} ms)",
                  f"same rows, same run; load {os.getloadavg()[0]:.1f}")


def scale_rows(table: Table, world, args: argparse.Namespace, console: Console) -> None:
    """The three scale figures, ours and the baseline's on the same readings."""
    cases = (("sum, 10,000 poses x 3 SMRs", 10_000, "sum", max(1, args.repeat // 2), 1.0),
             ("sum, 100,000 poses x 3 SMRs", 100_000, "sum", 1, 10.0),
             ("minimax pipeline, 100 poses x 3 SMRs", 100, "minimax", 4 * args.repeat, 0.030))
    with tempfile.TemporaryDirectory() as tmp:
        base = None if args.no_baseline else baseline_tree(args.baseline, Path(tmp))
        for label, n, method, repeat, target in cases:
            data, _ = world.dataset(n, args.seed + n)
            data_file = Path(tmp) / f"readings-{n}.npz"
            np.savez(data_file, pose=data.pose, smr=data.smr, q=data.q, xyz=data.xyz)
            del data
            console.log(f"{label}: ours")
            ours = run_case(REPO, data_file, method, repeat)
            theirs = None
            if base is not None:
                console.log(f"{label}: baseline {args.baseline}")
                theirs = run_case(base, data_file, method, repeat)
            ratio = (f"{theirs['time_s'] / ours['time_s']:.1f}x faster (CPU {theirs['cpu_s'] / ours['cpu_s']:.1f}x)"
                     if theirs else "baseline not run")
            before = (f"; baseline {theirs['time_s'] * 1e3:.0f} ms, CPU {theirs['cpu_s'] * 1e3:.0f} ms, "
                      f"peak {theirs['peak_mb']:.0f} MB" if theirs else "")
            table.add_row(label, f"{ours['time_s'] * 1e3:.1f} ms (CPU {ours['cpu_s'] * 1e3:.1f} ms)", ratio,
                          f"target < {target * 1e3:.0f} ms: {'met' if ours['time_s'] < target else 'MISSED'}; "
                          f"peak {ours['peak_mb']:.0f} MB" + (" (target < 2048 MB)" if n == 100_000 else "") + before)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0], allow_abbrev=False)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--baseline", default=BASELINE, help="commit whose solver is the baseline")
    ap.add_argument("--no-baseline", action="store_true", help="only our figures (no ratios)")
    ap.add_argument("--quick", action="store_true", help="the command's wall time and the scipy LM on 300 poses only")
    ap.add_argument("--scipy-only", action="store_true",
                    help="only the scipy LM comparison (10,000 poses; 300 with --quick)")
    args = ap.parse_args()
    console = Console()
    nominal = load_robot(ROBOT)
    world = make_world(nominal, seed=args.seed)
    table = Table(title=f"kincell solver benchmark (IRB 2600, simulated, 3 SMRs; load {os.getloadavg()[0]:.1f})")
    for col in ("case", "time", "ratio", "note"):
        table.add_column(col)
    if not args.scipy_only:
        command_row(table, 3 if args.quick else 2 * args.repeat + 1, console)
        reading_row(table, world, 1_000 if args.quick else 10_000, 3 if args.quick else args.repeat, console)
    scipy_row(table, world, 300 if args.quick else 10_000, args, console)
    if args.quick or args.scipy_only:
        console.print(table)
        return
    scale_rows(table, world, args, console)

    data, _ = world.dataset(100, args.seed)
    with threadpool_limits(limits=1, user_api="blas"):
        initial = register(nominal, data)
        objective = point_residuals(data)
        free = analyse(objective(initial)[1], initial.parameter_scale(), initial.parameter_names(),
                       preference=initial.layout.preference).identified
        warm = levenberg_marquardt(initial, objective, free).model
        cons = DistanceConstraints.from_data(data, warm.n_smrs)
        sqp_s, sqp = timed(lambda: minimax_sqp(warm, data, free, cons), args.repeat)
        slsqp_s, (slsqp_phi, slsqp_iter, slsqp_ok) = timed(lambda: slsqp_epigraph(warm, data, free, cons),
                                                           max(1, args.repeat // 2))
    ours_phi = float(sqp.F.max())
    table.add_row("SQP alone (our OSQP SQP)", f"{sqp_s * 1e3:.1f} ms", "1.00 (baseline)",
                  f"max F = {ours_phi:.6f} mm², {sqp.iterations} iterations")
    table.add_row("scipy SLSQP, same problem", f"{slsqp_s * 1e3:.1f} ms", f"{slsqp_s / sqp_s:.1f}x slower",
                  f"max F = {slsqp_phi:.6f} mm² ({(slsqp_phi / ours_phi - 1) * 100:+.4f} %), "
                  f"{slsqp_iter} iterations, success={slsqp_ok}")
    console.print(table)


if __name__ == "__main__":
    main()
