#!/usr/bin/env python3
"""Accuracy on real measurements: the public UR5 laser-tracker data set (Jacobi 2025, MIT).

DATA_DIR holds the data set's two CSV files (its README gives the layout, read by
``solver.measurements.read_deviation_csv``: measured = target + deviation, robot base frame, one
SMR): the 1,000-pose grid is fitted, the 20 random poses are held out. For each model
(``solver.methods.MODEL_CHOICES``: every candidate of ``--model auto``, then auto) the tool
prints the 5-fold cross-validation RMSE on the grid set (``solver.selection``; folds by pose, the
random poses never in one), the held-out RMSE, mean absolute error and max (Euclidean, mm), the
parameter count (identified + residual hyperparameters; "effective" adds the residual's degrees
of freedom), the condition number, how the fit stopped, and the time. The auto row is the whole
``--model auto`` run, cross-validation included, and names its choice. The "as delivered" row is
the data set's own deviation (commanded target against measured). Per model too: how often the
held-out errors (per axis) fall within 1 and 2 of ``cell predict``'s ``sigma_mm`` (a normal
error: 68.3 % and 95.4 %; ``solver.uncertainty.coverage``) and the factor sigma would need for
68.3 %: 20 poses give 60 axis errors, so these fractions are good to about ±6 points.

    python tools/accuracy_real.py DATA_DIR [--robot plans/robots/ur5.yaml] [--method sum]
                                           [--models geometric ... auto] [--loss outlier]
                                           [--hyper-seeds 0 1 2 3]

With ``--hyper-seeds`` a last table repeats ``--model auto`` once per seed of the residual's
hyperparameter subset (``solver.residual.HYPER_SEED`` is the default's): the chosen model, its
held-out RMSE and the run's wall time, so a reader sees whether the choice hinges on the subset.

Exit code 2 with a message naming the file (and line) when DATA_DIR or a file in it is unusable.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from solver.calibrate import CalibrationResult, Selection
from solver.errors import InputError
from solver.measurements import Measurements, read_deviation_csv
from solver.model import RobotModel
from solver.methods import AUTO, AUTO_CANDIDATES, DEFAULT_LOSS, LOSSES, METHODS, MODEL_CHOICES
from solver.residual import corrected_positions
from solver.result import calibration_file
from solver.robotfile import load_robot
from solver.selection import solve
from solver.uncertainty import Coverage, coverage

ROBOT = Path(__file__).resolve().parent.parent / "plans" / "robots" / "ur5.yaml"
FIT_FILE = "3D_UR5_uncalibrated_grid_cleaned.csv"
TEST_FILE = "3D_UR5_uncalibrated_random_cleaned.csv"


def errors_mm(result: CalibrationResult, data: Measurements, nominal: bool = False) -> np.ndarray:
    """Euclidean position error (N,) mm at ``data``'s readings of the calibrated model (physical
    parts and residual), or with ``nominal`` of the registered nominal model."""
    if nominal:
        return errors_mm(replace(result, model=result.nominal, residual=None), data)
    pred = corrected_positions(result.model, result.residual, data.q, data.smr, data.approach)
    return np.linalg.norm(pred - data.xyz, axis=1)


def held_out_coverage(result: CalibrationResult, data: Measurements) -> Coverage:
    """Held-out errors per axis against ``cell predict``'s sigma_mm for ``result``."""
    pred = corrected_positions(result.model, result.residual, data.q, data.smr, data.approach)
    sigma = calibration_file(result).reading_sigma_mm(data)
    assert sigma is not None, "a calibration made now has its uncertainty block"
    return coverage(data.xyz - pred, sigma)


def raw_errors_mm(path: Path) -> np.ndarray:
    """The data set's own |deviation| per row: commanded target against measured."""
    import csv
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    return np.array([np.linalg.norm([float(r[f"{a}_dif"]) for a in "xyz"]) for r in rows])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0], allow_abbrev=False)
    ap.add_argument("data_dir", type=Path, metavar="DATA_DIR")
    ap.add_argument("--robot", type=Path, default=ROBOT)
    ap.add_argument("--methods", nargs="+", choices=METHODS, default=["sum", "minimax"],
                    help="methods of the geometric table")
    ap.add_argument("--method", choices=METHODS, default="sum", help="method of the per-model table")
    ap.add_argument("--models", nargs="+", choices=MODEL_CHOICES, default=list(MODEL_CHOICES))
    ap.add_argument("--loss", choices=LOSSES, default=DEFAULT_LOSS)
    ap.add_argument("--hyper-seeds", type=int, nargs="+", default=[], metavar="SEED",
                    help="repeat --model auto for each seed of the hyperparameter subset")
    args = ap.parse_args(argv)
    console = Console(width=230)          # the per-model table is wide: names are never cut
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
        result = solve(nominal, fit, method, loss=args.loss)
        results.append(result)
        if method == args.methods[0]:
            e = errors_mm(result, test, nominal=True)
            table.add_row("nominal (registered)", f"{np.sqrt(np.mean(e ** 2)):.4f}", f"{e.mean():.4f}",
                          f"{e.max():.4f}", "", "", "", "", "")
        e = errors_mm(result, test)
        s = result.solver
        flagged = "" if s.robust is None else str(len(s.robust.downweighted))
        table.add_row(method, f"{np.sqrt(np.mean(e ** 2)):.4f}", f"{e.mean():.4f}", f"{e.max():.4f}",
                      str(len(result.identified)), f"{result.condition_number:.3g}",
                      f"{s.lm_iterations}" + ("" if s.minimax is None else f" + {s.minimax.sqp_iterations} SQP"),
                      str(s.converged), flagged)
    console.print(table)
    for method, result in zip(args.methods, results):
        console.print(f"{method}: stopped by {result.solver.stop_reason}", markup=False)
    table = Table(title=f"{nominal.name}: per model "
                        f"(method {args.method}, loss {args.loss}; CV: 5 folds of the fitted poses)")
    for col in ("model", "CV RMSE mm", "held-out RMSE mm", "mean abs mm", "max mm", "params", "effective",
                "condition", "iterations", "converged", "time s", "within 1σ %", "within 2σ %", "σ ×"):
        table.add_column(col, justify="left" if col == "model" else "right")
    table.add_row("as delivered", "", f"{np.sqrt(np.mean(raw ** 2)):.4f}", f"{raw.mean():.4f}", f"{raw.max():.4f}",
                  *[""] * 9)
    # one cross-validation of every candidate gives each model's CV column; the auto row is its own run
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task("cross-validation", total=None)
        t0 = time.perf_counter()
        auto = solve(nominal, fit, args.method, loss=args.loss, model=AUTO,
                     on_step=lambda what: progress.update(task, description=what))
        auto_s = time.perf_counter() - t0
    selection = auto.selection
    assert selection is not None, "model auto returns its selection"
    fitted: list[tuple[str, CalibrationResult, float]] = []
    for name in args.models:
        if name == AUTO:
            fitted.append((f"auto -> {auto.model_name}", auto, auto_s))
            continue
        t0 = time.perf_counter()
        fitted.append((name, solve(nominal, fit, args.method, loss=args.loss, model=name),
                        time.perf_counter() - t0))
    e = errors_mm(fitted[0][1], test, nominal=True)
    table.add_row("nominal (registered)", "", f"{np.sqrt(np.mean(e ** 2)):.4f}", f"{e.mean():.4f}",
                  f"{e.max():.4f}", *[""] * 9)
    for label, result, seconds in fitted:
        e = errors_mm(result, test)
        s = result.solver
        cv = _cv(selection, result.model_name)
        hyper = 0 if result.residual is None else result.residual.hyper.count
        effective = "" if result.residual is None else f"{len(result.identified) + result.residual.effective_parameters:.1f}"
        table.add_row(label, cv, f"{np.sqrt(np.mean(e ** 2)):.4f}", f"{e.mean():.4f}", f"{e.max():.4f}",
                      str(len(result.identified) + hyper), effective, f"{result.condition_number:.3g}",
                      f"{s.lm_iterations}" + ("" if s.minimax is None else f" + {s.minimax.sqp_iterations} SQP"),
                      str(s.converged), f"{seconds:.2f}", *_coverage_cells(held_out_coverage(result, test)))
    console.print(table)
    for label, result, _ in fitted:       # in-sample: what the fit's own readings say of sigma
        c = held_out_coverage(result, fit)
        console.print(f"{label}, on its {len(fit)} fitted readings: {c.line()}", markup=False)
    console.print(f"auto chose {selection.chosen} ({selection.rule} rule, {selection.folds} folds, "
                  f"{selection.time_s:.1f} s of cross-validation): {selection.reason}", soft_wrap=True, markup=False)
    for label, result, _ in fitted:
        console.print(f"{label}: stopped by {result.solver.stop_reason}", markup=False)
    if args.hyper_seeds:
        console.print(_seed_table(nominal, fit, test, args.method, args.loss, args.hyper_seeds))
    console.print(f"held ({len(results[0].fixed)}):")
    for f in results[0].fixed:
        console.print(f"  {f.name}: {f.reason}", soft_wrap=True, markup=False)
    return 0


def _seed_table(nominal: RobotModel, fit: Measurements, test: Measurements, method: str, loss: str,
                seeds: list[int]) -> Table:
    """``--model auto`` once per hyperparameter-subset seed: chosen model, its CV and held-out
    RMSE, wall time."""
    table = Table(title=f"{nominal.name}: --model auto per seed of the hyperparameter subset "
                        f"(method {method}, loss {loss})")
    for col in ("seed", "chosen", "CV RMSE mm", "held-out RMSE mm", "max mm", "wall s"):
        table.add_column(col, justify="left" if col == "chosen" else "right")
    for seed in seeds:
        t0 = time.perf_counter()
        result = solve(nominal, fit, method, loss=loss, model=AUTO, hyper_seed=seed)
        seconds = time.perf_counter() - t0
        assert result.selection is not None, "model auto returns its selection"
        e = errors_mm(result, test)
        table.add_row(str(seed), result.model_name, _cv(result.selection, result.model_name),
                      f"{np.sqrt(np.mean(e ** 2)):.4f}", f"{e.max():.4f}", f"{seconds:.1f}")
    return table


def _coverage_cells(c: Coverage) -> tuple[str, str, str]:
    return f"{100 * c.within_1:.1f}", f"{100 * c.within_2:.1f}", f"{c.inflation:.2f}"


def _cv(selection: Selection, model: str) -> str:
    """The CV RMSE (mean +- spread over the folds) of ``model``, if it was a candidate; "left out"
    when auto left it out (``solver.selection.auto_candidates``: its reason says why)."""
    if model not in AUTO_CANDIDATES:
        return ""
    if model not in {c.model for c in selection.candidates}:
        return "left out"
    c = selection.score(model)
    return f"{c.mean_mm:.4f} ± {c.std_mm:.4f}"


if __name__ == "__main__":
    sys.exit(main())
