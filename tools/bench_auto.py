#!/usr/bin/env python3
"""How long ``--model auto`` takes (issue 25: the UR5 set in <= 4 s for the whole command).

For each case the tool times, in the same run and process (wall and process CPU, with the load
average when it started, as the machine is shared):

- ``auto``: ``solver.selection.solve(..., model="auto")`` (the fast search, the default);
- ``exact``: the same cross-validation with every candidate fitted on every fold by
  ``solver.calibrate`` (``search="exact"``: the old code path), where ``--exact`` asks for it
  (up to 2,000 poses: beyond, it takes minutes);
- ``geometric``: one geometric solve of the same readings, the unit the others are given in.

Cases: the public UR5 set (``--ur5 DIR``, its 1,000 grid poses; there also the whole command,
``cell solve --measurements CSV --robot ur5.yaml --model auto --method sum`` as a process, beside
a bare ``python -c "import numpy, scipy.linalg"``), and simulated UR5 arms with periodic joint
errors and a smooth unmodelled error, one SMR, of ``--poses`` sizes (default 1,000 and 10,000).

    python tools/bench_auto.py [--ur5 DIR] [--poses 1000 10000] [--exact] [--workers] [--method sum]

``--workers``: also the fast search with one worker (``workers=1``: in this process), beside the
default's ``WORKERS`` forked processes (whose CPU is not this process's; the whole command's
CPU, a child's, includes its workers').

Exit code 2 with a one-line message for bad arguments or an unusable DIR.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

from drivers.sim.world import JointFaults, make_world, with_smooth_error
from solver.calibrate import CalibrationResult
from solver.errors import InputError
from solver.measurements import Measurements, measurements_csv, read_deviation_csv
from solver.model import RobotModel
from solver.robotfile import load_robot
from solver.selection import WORKERS, calibrate_combined, solve

REPO = Path(__file__).resolve().parent.parent
UR5 = REPO / "plans" / "robots" / "ur5.yaml"
GRID = "3D_UR5_uncalibrated_grid_cleaned.csv"
EXACT_MAX_POSES = 2000
FAULTS = JointFaults(periodic_deg=((0.01, 30, 0.004, -40), (0.015, 80, 0, 0), (0.01, -60, 0.004, 10),
                                   (0.008, 10, 0, 0), (0, 0, 0, 0), (0, 0, 0, 0)))


def timed(fn: Callable[[], CalibrationResult]) -> tuple[CalibrationResult, float, float, float]:
    """``fn()``, its wall and CPU seconds, and the 1-minute load average when it started."""
    load = os.getloadavg()[0]
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - wall, time.process_time() - cpu, load


def simulated(n: int, seed: int = 3) -> tuple[RobotModel, Measurements]:
    """A UR5 with periodic joint errors and a smooth error (0.03 mm), one SMR, ``n`` poses."""
    nominal = load_robot(UR5)
    world = make_world(nominal, seed=seed, faults=FAULTS)
    data, _ = world.dataset(n, seed)
    return nominal, with_smooth_error(world, data, 0.03)


def row(label: str, result: CalibrationResult | None, wall: float, cpu: float, load: float, unit: float) -> str:
    chosen = "" if result is None else result.model_name
    return (f"  {label:<38} {wall:8.2f} {cpu:8.2f} {wall / unit:9.1f}x {load:6.1f}  {chosen}")


def bench(name: str, nominal: RobotModel, data: Measurements, method: str, exact: bool,
          workers: bool = False) -> None:
    print(f"{name}: {len(data.pose_ids())} poses, {len(data)} readings, method {method}")
    print(f"  {'':<38} {'wall s':>8} {'CPU s':>8} {'/ geometric':>10} {'load':>6}  chosen")
    geo, g_wall, g_cpu, g_load = timed(lambda: solve(nominal, data, method, model="geometric"))
    print(row("geometric (one solve)", geo, g_wall, g_cpu, g_load, g_wall))
    auto, wall, cpu, load = timed(lambda: solve(nominal, data, method, model="auto"))
    print(row(f"auto (fast search, {WORKERS} workers)", auto, wall, cpu, load, g_wall))
    if workers:
        one, o_wall, o_cpu, o_load = timed(lambda: calibrate_combined(nominal, data, "auto", method=method, workers=1))
        print(row("auto (fast search, 1 worker: inline)", one, o_wall, o_cpu, o_load, g_wall))
        print(f"  {WORKERS} workers / 1: wall {wall / o_wall:.2f} (CPU: this process's; the workers' is not in it)")
    sel = auto.selection
    assert sel is not None, "model auto returns its selection"
    print(f"  {len(sel.candidates)} candidates scored on every fold")
    if exact and len(data.pose_ids()) <= EXACT_MAX_POSES:
        old, e_wall, e_cpu, e_load = timed(lambda: calibrate_combined(nominal, data, "auto", method=method,
                                                                     search="exact"))
        print(row("auto, exact search (old path)", old, e_wall, e_cpu, e_load, g_wall))
        print(f"  fast / exact: wall {wall / e_wall:.2f}, CPU {cpu / e_cpu:.2f}")


def _cell() -> list[str]:
    """The ``cell`` console script of this interpreter's environment, else ``python -m cell.cli``."""
    script = Path(sys.executable).with_name("cell")
    return [str(script)] if script.exists() else [sys.executable, "-m", "cell.cli"]


def whole_command(grid: Measurements, method: str) -> None:
    """``cell solve ... --model auto`` on the UR5 grid as a process, beside bare imports, both from
    compiled bytecode as an installed cell runs (bench_solver's command row says why: under
    PYTHONDONTWRITEBYTECODE the checkout's modules would compile in every process), written under
    the temporary directory in a first round that is not counted."""
    with tempfile.TemporaryDirectory() as tmp:
        csv = Path(tmp) / "measurements.csv"
        csv.write_text(measurements_csv(grid))
        env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
        env["PYTHONPYCACHEPREFIX"] = str(Path(tmp) / "pycache")
        runs = {"python -c 'import numpy, scipy.linalg'": [sys.executable, "-c", "import numpy, scipy.linalg"],
                "cell solve --model auto (whole command)": [
                    *_cell(), "solve", "--measurements", str(csv), "--robot", str(UR5),
                    "--model", "auto", "--method", method, "--out", str(Path(tmp) / "calibration.yaml")]}
        print("UR5 grid, whole command as a process:")
        print(f"  {'':<42} {'wall s':>8} {'CPU s':>8} {'load':>6}")
        for counted in (False, True):
            for label, cmd in runs.items():
                load = os.getloadavg()[0]
                before = os.times()
                wall = time.perf_counter()
                proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=env)
                wall = time.perf_counter() - wall
                after = os.times()
                if proc.returncode != 0:
                    raise RuntimeError(f"{label} failed: {proc.stderr[-2000:]}")
                cpu = (after.children_user - before.children_user) + (after.children_system - before.children_system)
                if counted:
                    print(f"  {label:<42} {wall:8.2f} {cpu:8.2f} {load:6.1f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0], allow_abbrev=False)
    ap.add_argument("--ur5", type=Path, metavar="DIR", help="the public UR5 data set's directory")
    ap.add_argument("--poses", type=int, nargs="*", default=[1000, 10000], help="simulated sizes")
    ap.add_argument("--exact", action="store_true", help="also time the exact search (slow at 10,000 poses)")
    ap.add_argument("--method", choices=("sum", "minimax"), default="sum")
    ap.add_argument("--workers", action="store_true", help="also time the fast search with one worker (inline)")
    args = ap.parse_args(argv)
    if any(not 40 <= n <= 100_000 for n in args.poses):
        print("error: --poses must each be 40 to 100000", file=sys.stderr)
        return 2
    grid = None
    if args.ur5 is not None:
        try:
            grid = read_deviation_csv(args.ur5 / GRID)
        except InputError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
    if grid is not None:
        bench("UR5 data set (grid)", load_robot(UR5), grid, args.method, args.exact, args.workers)
        whole_command(grid, args.method)
    for n in args.poses:
        nominal, data = simulated(n)
        bench("simulated UR5, periodic errors + smooth error", nominal, data, args.method, args.exact, args.workers)
    return 0


if __name__ == "__main__":
    sys.exit(main())
