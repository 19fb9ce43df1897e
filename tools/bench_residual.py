#!/usr/bin/env python3
"""What a calibration file's residual can make ``cell predict`` and ``cell compensate`` spend, at
the bounds the reader enforces (issue 27): each case in a fresh process of its own, so its peak
resident memory is its own.

1. ``cell predict`` with a residual of ``MAX_TRAINING_POSES`` training poses on ``--readings``
   readings (the issue: 16,000 poses took 48 s and 6.0 GB);
2. ``cell compensate --joints`` of ``--targets`` rows on the same calibration (the issue: 400,000
   rows took 23.8 s and 2.3 GB; the reader now caps a file at ``MAX_TARGETS`` rows).

Wall time and peak RSS per case, one line each, and a JSON line with both (``--json``).

    python tools/bench_residual.py [--readings 30000] [--targets 100000] [--json]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
ROBOT = REPO / "plans" / "robots" / "ur5.yaml"


def make_case(directory: Path, readings: int, targets: int) -> tuple[Path, Path, Path]:
    """A calibration.yaml whose residual has the most training poses a file may hold, readings
    to predict and joint targets to compensate, written into ``directory``."""
    from drivers.sim.world import make_world, sample_configurations
    from solver.calibrate import calibrate
    from solver.measurements import measurements_csv
    from solver.residual import MAX_TRAINING_POSES, Hyperparameters, ResidualModel
    from solver.result import write_result
    from solver.robotfile import load_robot
    ur5 = load_robot(ROBOT)
    world = make_world(ur5, seed=1)
    data, _ = world.dataset(60, 1)
    result = calibrate(ur5, data, "sum")
    rng = np.random.default_rng(0)
    q = sample_configurations(ur5, MAX_TRAINING_POSES, rng)
    residual = ResidualModel(Hyperparameters(0.01, np.full(6, 1.0), 1e-4), q, rng.normal(0, 0.05, (len(q), 3)))
    cal = directory / "calibration.yaml"
    write_result(replace(result, residual=residual, model_name="geometric+residual"), cal)
    (directory / "robot.yaml").write_text(ROBOT.read_text(encoding="utf-8"), encoding="utf-8")
    many, _ = world.dataset(max(1, readings // ur5.n_smrs if ur5.n_smrs else readings), 2)
    meas = directory / "measurements.csv"
    meas.write_text(measurements_csv(many.select(np.arange(len(many)) < readings)), encoding="utf-8")
    from solver.compensation import singularity_margin
    qt = sample_configurations(ur5, 3 * targets, rng)
    qt = np.degrees(qt[singularity_margin(ur5, qt) >= 50.0][:targets])    # targets a controller runs
    joints = directory / "targets.csv"
    joints.write_text("id,q1,q2,q3,q4,q5,q6\n" + "\n".join(
        f"{i}," + ",".join(f"{v:.6f}" for v in row) for i, row in enumerate(qt)) + "\n", encoding="utf-8")
    return cal, meas, joints


def run(argv: list[str]) -> dict[str, float]:
    """``cell`` with ``argv`` in a fresh process: wall time, peak RSS and its exit code."""
    # VmHWM, not ru_maxrss: the latter carries the parent's peak across fork and exec
    code = ("import re, sys, time; from cell.cli import main; t = time.perf_counter(); "
            f"rc = main({argv!r}); "
            "hwm = re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read()).group(1); "
            "print(rc, time.perf_counter() - t, hwm)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=1800)
    last = done.stdout.strip().splitlines()[-1].split()
    return {"exit": int(last[0]), "seconds": float(last[1]), "peak_mb": float(last[2]) / 1024}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    parser.add_argument("--readings", type=int, default=30_000)
    parser.add_argument("--targets", type=int, default=100_000)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if args.readings < 1 or args.targets < 1:
        parser.error("--readings and --targets must be at least 1")
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        cal, meas, joints = make_case(d, args.readings, args.targets)
        figures = {
            "predict": run(["predict", str(cal), "--measurements", str(meas), "--out", str(d / "p.csv")]),
            "compensate": run(["compensate", str(cal), "--joints", str(joints), "--out", str(d / "c.csv")]),
        }
    for name, f in figures.items():
        print(f"{name}: exit {f['exit']}, {f['seconds']:.2f} s, peak {f['peak_mb']:.0f} MB")
    if args.json:
        print(json.dumps(figures))
    return 0 if all(f["exit"] in (0, 2) for f in figures.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
