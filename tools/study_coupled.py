#!/usr/bin/env python3
"""Does ``--model auto`` find a coupled-drive arm's model by itself? (issue 25's coupled study)

Simulated 7-joint arms (the KUKA LBR iiwa 14 of ``plans/robots/iiwa14.yaml``, three SMRs) given
a cable-style coupled drive: the robot file's ``transmission`` (motor angles m = T q; motor 3
also turns with joint 2, a differential wrist couples motors 6 and 7 to joints 5-7), so the
joint-error terms act on the motors. Injected, besides the geometric errors of
``drivers.sim.world.make_world``: gravity compliance of the motors' gears (the motors carry
tau_m = T^-T tau), a first-harmonic periodic error on every motor, backlash on every motor, and
a small smooth error no physical part models, with tracker noise of a known constant sigma. The
truth is "motor-space compliance + first harmonic + motor-space backlash + residual"
(``compliance+periodic1+backlash+residual`` on a robot file with a transmission).

Per case the tool prints the candidate table of ``--model auto`` (5-fold CV RMSE and spread,
folds scored, parameters, time; candidates the search did not score are listed), the chosen
model, whether it is the truth's structure, and for the chosen model and geometric alone the
held-out RMSE on new poses against the readings and the noise floor sqrt(3) sigma, and against
the noise-free truth. Times are process CPU and wall, with the machine's load average.

    python tools/study_coupled.py [--cases 1] [--poses 220] [--held-out 200] [--sigma-um 10]
                                  [--seed 0] [--method sum]

Exit code 2 with a one-line message for bad arguments.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from drivers.sim.world import JointCompliance, JointFaults, PointMass, SimWorld, TrackerNoise, make_world
from solver.calibrate import CalibrationResult
from solver.measurements import Measurements
from solver.methods import AUTO, AUTO_CANDIDATES
from solver.model import RobotModel
from solver.residual import corrected_positions
from solver.robotfile import load_robot
from solver.selection import solve

ROBOT = Path(__file__).resolve().parent.parent / "plans" / "robots" / "iiwa14.yaml"
TRUTH = "compliance+periodic1+backlash+residual"
# motor = T @ joint: motor 3 turns with joints 2 and 3 (a cable routed through the shoulder),
# motors 6 and 7 are a differential wrist over joints 5-7
TRANSMISSION = ((1, 0, 0, 0, 0, 0, 0), (0, 1, 0, 0, 0, 0, 0), (0, 1, 1, 0, 0, 0, 0), (0, 0, 0, 1, 0, 0, 0),
                (0, 0, 0, 0, 1, 0, 0), (0, 0, 0, 0, 1, 1, 0), (0, 0, 0, 0, 1, 1, 1))
# the bodies' weight (kg) as point masses along each link, and a 3 kg tool 80 mm off the axis
MASSES = (PointMass(0, 4.0, 0.5), PointMass(1, 4.0, 0.5), PointMass(2, 3.0, 0.5), PointMass(3, 2.7, 0.5),
          PointMass(4, 1.7, 0.5), PointMass(5, 1.8, 0.5), PointMass(6, 3.0, 1.5, (80.0, 0.0, 0.0)))
STIFFNESS_NM_PER_RAD = (2e5, 2.5e4, 2.5e4, 2e4, 1e4, 1e4, 8e3)       # the motors' gears (cables)
PERIODIC_DEG = 0.012        # first-harmonic amplitude per motor (random phase), deg
PLAY_DEG = 0.03             # backlash per motor (random 0.5..1.5 x), deg
SMOOTH_MM = 0.02            # amplitude of the smooth unmodelled error


def coupled_robot(path: Path = ROBOT) -> RobotModel:
    """The robot file's arm with the study's transmission (the terms then act on the motors)."""
    nominal = load_robot(path)
    return replace(nominal, extra={**nominal.extra, "transmission": [list(map(float, r)) for r in TRANSMISSION]})


def smooth_error_mm(q: np.ndarray, amplitude: float) -> np.ndarray:
    """(N, 3) mm, robot base frame: smooth in the joints, about ``amplitude`` mm per axis."""
    return amplitude * np.stack([np.sin(q[:, 0] + 0.3) * np.cos(0.7 * q[:, 1]),
                                 np.cos(0.8 * q[:, 1] + 0.2),
                                 np.sin(0.6 * q[:, 3] + 0.5 * q[:, 1])], axis=1)


def coupled_world(nominal: RobotModel, seed: int, sigma_mm: float) -> SimWorld:
    """A world of ``nominal`` with the injected coupled-drive errors (module docstring)."""
    rng = np.random.default_rng(seed + 7000)
    phases = rng.uniform(-180, 180, 7)
    plays = PLAY_DEG * rng.uniform(0.5, 1.5, 7)
    faults = JointFaults(periodic_deg=tuple((PERIODIC_DEG, float(p), 0.0, 0.0) for p in phases),
                         play_deg=tuple(float(p) for p in plays), transmission=TRANSMISSION)
    compliance = JointCompliance(masses=MASSES, stiffness_nm_per_rad=STIFFNESS_NM_PER_RAD, balance=(0.0,) * 7,
                                 transmission=TRANSMISSION)
    return make_world(nominal, seed=seed, compliance=compliance, faults=faults,
                      noise=TrackerNoise(constant_mm=sigma_mm, proportional=0.0))


def readings(world: SimWorld, n: int, seed: int, first_pose: int) -> tuple[Measurements, np.ndarray]:
    """``n`` poses measured in order (the approach recorded), the smooth error added; and the
    noise-free truth (M, 3) mm with it."""
    data, truth = world.dataset(n, seed, first_pose=first_pose)
    shift = smooth_error_mm(data.q, SMOOTH_MM) @ world.true.base[:3, :3].T
    return replace(data, xyz=data.xyz + shift), truth + shift


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(((a - b) ** 2).sum(axis=1))))


def predicted(result: CalibrationResult, data: Measurements) -> np.ndarray:
    return corrected_positions(result.model, result.residual, data.q, data.smr, data.approach)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0], allow_abbrev=False)
    ap.add_argument("--cases", type=int, default=1, help="simulated arms (seeds --seed, --seed + 1, ...)")
    ap.add_argument("--poses", type=int, default=220, help="calibration poses per case")
    ap.add_argument("--held-out", type=int, default=200, help="new poses the chosen model is judged on")
    ap.add_argument("--sigma-um", type=float, default=10.0, help="tracker noise, 1-sigma per axis")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--method", choices=("sum", "minimax"), default="sum")
    args = ap.parse_args(argv)
    if args.cases < 1 or args.poses < 40 or args.held_out < 1 or not 0 < args.sigma_um <= 1000 or args.seed < 0:
        print("error: need --cases >= 1, --poses >= 40, --held-out >= 1, 0 < --sigma-um <= 1000, --seed >= 0",
              file=sys.stderr)
        return 2
    nominal = coupled_robot()
    sigma = args.sigma_um / 1000.0
    floor = math.sqrt(3.0) * sigma
    found = at_floor = 0
    for case in range(args.cases):
        seed = args.seed + case
        world = coupled_world(nominal, seed, sigma)
        fit, _ = readings(world, args.poses, 100 + seed, 1)
        held, truth = readings(world, args.held_out, 200 + seed, 100_001)
        load = os.getloadavg()[0]
        wall, cpu = time.perf_counter(), time.process_time()
        result = solve(nominal, fit, args.method, model=AUTO)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        geometric = solve(nominal, fit, args.method, model="geometric")
        sel = result.selection
        assert sel is not None, "model auto returns its selection"
        print(f"case {case + 1} (seed {seed}): {args.poses} poses x 3 SMRs, noise {args.sigma_um:g} um, "
              f"{args.method}; --model auto {wall:.1f} s wall, {cpu:.1f} s CPU (load {load:.1f})")
        print(f"  {'candidate':<40} {'CV mm':>7} {'spread':>7} {'folds':>5} {'params':>6} {'s':>6}")
        for c in sel.candidates:
            mark = "*" if c.model == sel.chosen else " "
            print(f" {mark}{c.model:<40} {c.mean_mm:7.4f} {c.std_mm:7.4f} {c.fold_rmse_mm.size:5d} "
                  f"{c.n_parameters:6d} {c.time_s:6.2f}")
        skipped = [n for n in AUTO_CANDIDATES if n not in {c.model for c in sel.candidates}]
        if skipped:
            print(f"  left out (the approach is not recorded): {', '.join(skipped)}")
        ok = sel.chosen == TRUTH
        found += ok
        auto_held, auto_truth = rmse(predicted(result, held), held.xyz), rmse(predicted(result, held), truth)
        geo_held, geo_truth = rmse(predicted(geometric, held), held.xyz), rmse(predicted(geometric, held), truth)
        near = auto_held <= 1.1 * floor
        at_floor += near
        print(f"  chose {sel.chosen}: the truth's structure: {'yes' if ok else 'no'}")
        print(f"  held-out RMSE ({args.held_out} new poses): chosen {auto_held:.4f} mm, geometric {geo_held:.4f} mm, "
              f"noise floor sqrt(3) sigma {floor:.4f} mm: at the floor (within 10 %): {'yes' if near else 'no'}")
        print(f"  against the noise-free truth: chosen {auto_truth:.4f} mm, geometric {geo_truth:.4f} mm")
    print(f"truth found in {found} of {args.cases} cases; held-out at the noise floor in {at_floor} of {args.cases}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
