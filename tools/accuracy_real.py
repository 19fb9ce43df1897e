#!/usr/bin/env python3
"""Accuracy on real measurements: the public UR5 laser-tracker data set (Jacobi 2025, MIT).

DATA_DIR holds the data set's two CSV files (its README gives the layout, read by
``solver.measurements.read_deviation_csv``: measured = target + deviation, robot base frame, one
SMR): the 1,000-pose grid is fitted, the 20 random poses are held out. For each method (geometric
model) the tool prints the held-out RMSE and mean absolute error (Euclidean, mm), the identified
parameter count and condition number, how the fit stopped, and the parameters held with why.
The "as delivered" row is the data set's own deviation (commanded target against measured).

    python tools/accuracy_real.py DATA_DIR [--robot plans/robots/ur5.yaml] [--methods sum minimax]
                                           [--loss outlier]

Exit code 2 with a message naming the file (and line) when DATA_DIR or a file in it is unusable.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from solver.calibrate import calibrate
from solver.errors import InputError
from solver.kinematics import point_positions
from solver.measurements import Measurements, read_deviation_csv
from solver.methods import DEFAULT_LOSS, LOSSES, METHODS
from solver.model import RobotModel
from solver.robotfile import load_robot

ROBOT = Path(__file__).resolve().parent.parent / "plans" / "robots" / "ur5.yaml"
FIT_FILE = "3D_UR5_uncalibrated_grid_cleaned.csv"
TEST_FILE = "3D_UR5_uncalibrated_random_cleaned.csv"


def errors_mm(model: RobotModel, data: Measurements) -> np.ndarray:
    """Euclidean position error (N,) mm of ``model``'s predictions at ``data``'s readings."""
    return np.linalg.norm(point_positions(model, data.q, data.smr) - data.xyz, axis=1)


def raw_errors_mm(path: Path) -> np.ndarray:
    """The data set's own |deviation| per row: commanded target against measured."""
    import csv
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    return np.array([np.linalg.norm([float(r[f"{a}_dif"]) for a in "xyz"]) for r in rows])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data_dir", type=Path, metavar="DATA_DIR")
    ap.add_argument("--robot", type=Path, default=ROBOT)
    ap.add_argument("--methods", nargs="+", choices=METHODS, default=["sum", "minimax"])
    ap.add_argument("--loss", choices=LOSSES, default=DEFAULT_LOSS)
    args = ap.parse_args(argv)
    console = Console(width=140)
    try:
        if not args.data_dir.is_dir():
            raise InputError(args.data_dir, "no such directory")
        nominal = load_robot(args.robot)
        fit = read_deviation_csv(args.data_dir / FIT_FILE)
        test = read_deviation_csv(args.data_dir / TEST_FILE)
    except InputError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    table = Table(title=f"{nominal.name}: {len(fit)} poses fitted, {len(test)} held out "
                        f"(geometric model, loss {args.loss})")
    for col in ("", "held-out RMSE mm", "mean abs mm", "max mm", "params", "condition", "iterations",
                "converged", "down-weighted"):
        table.add_column(col, justify="right")
    raw = raw_errors_mm(args.data_dir / TEST_FILE)
    table.add_row("as delivered", f"{np.sqrt(np.mean(raw ** 2)):.4f}", f"{raw.mean():.4f}", f"{raw.max():.4f}",
                  "", "", "", "", "")
    results = []
    for method in args.methods:
        result = calibrate(nominal, fit, method, loss=args.loss)
        results.append(result)
        if method == args.methods[0]:
            e = errors_mm(result.nominal, test)
            table.add_row("nominal (registered)", f"{np.sqrt(np.mean(e ** 2)):.4f}", f"{e.mean():.4f}",
                          f"{e.max():.4f}", "", "", "", "", "")
        e = errors_mm(result.model, test)
        s = result.solver
        flagged = "" if s.robust is None else str(len(s.robust.downweighted))
        table.add_row(method, f"{np.sqrt(np.mean(e ** 2)):.4f}", f"{e.mean():.4f}", f"{e.max():.4f}",
                      str(len(result.identified)), f"{result.condition_number:.3g}",
                      f"{s.lm_iterations}" + ("" if s.minimax is None else f" + {s.minimax.sqp_iterations} SQP"),
                      str(s.converged), flagged)
    console.print(table)
    for method, result in zip(args.methods, results):
        console.print(f"{method}: stopped by {result.solver.stop_reason}", markup=False)
    console.print(f"held ({len(results[0].fixed)}):")
    for f in results[0].fixed:
        console.print(f"  {f.name}: {f.reason}", soft_wrap=True, markup=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
