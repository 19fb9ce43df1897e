"""Choosing and ordering the configurations of a campaign (`cell plan`).

1. Candidates. Random configurations within the joint limits less a margin (wide-range joints
   sampled in ±180°), kept if every SMR faces the tracker — the plan's layout guess — within
   its acceptance angle less a margin (the layout is only a guess), every beam from SMR to
   tracker clears the arm, and the arm clears the floor and itself (``cell.planning.clearance``: a capsule
   model of the links and the SMR plate; a mesh URDF too where the robot file names one).
2. Observability. The identification Jacobian of the nominal model registered to the layout
   guess, columns scaled as the solver scales them (1 mm ~ 1 mrad) and restricted to the
   parameters the solver would identify (pivoted QR, ``solver.identifiability``). Each
   configuration contributes a block of k SMRs x 3 coordinates rows.
3. Selection. D-optimal: an exchange algorithm of the DETMAX family maximises log det(JᵀJ) over
   the fit configurations, from random starts in a large candidate pool. Each step evaluates
   exactly (block determinant lemma) the best swaps among the most informative candidates and
   the least informative design points, applies the best, and stops when no swap helps.
   Reported: O1-O5 (Sun & Hollerbach 2008; Joubair et al.) and the condition number.
4. Validation set. The held-out configurations are not chosen for information but for spread:
   greedy farthest-point selection over joint space (angles as points on circles, as the
   solver's ``--holdout``) among the remaining feasible candidates.
5. Order. The campaign is a path from home (all zeros) through every configuration; move times
   come from the motion time model (``drivers.motion``: synchronous trapezoidal PTP). Nearest
   neighbour, then 2-opt and Or-opt to a local optimum, then a few perturb-and-improve rounds
   (double bridge). Estimated campaign time = motion + N·dwell + N·k·measure_s.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from cell.plan import PLAN_FORMAT, smr_normals
from cell.planning.feasibility import (LIMIT_MARGIN_DEG, VISIBILITY_MARGIN_DEG, feasibility,
                                      feasible_configurations, tracker_facing_robot)
from cell.planning.tour import order_campaign, sequence_motion_s
from drivers.motion import MotionModel, default_motion
from solver.calibrate import spread_indices
from solver.design import ExchangeResult, Observability, d_optimal_exchange, observability_model
from solver.model import RobotModel

MEASURE_S = 1.0                  # tracker time per SMR reading (the simulated tracker's default)


# --------------------------------------------------------------------------------- settings

@dataclass(frozen=True)
class PlannerSettings:
    """What `cell plan` asks for. Angles in degrees, times in seconds."""

    n: int = 100                          # configurations in the plan, validation set included
    holdout: int = 10                     # of which this many are reserved for validation
    seed: int = 0
    candidates: int = 5000                # feasible candidate pool
    restarts: int = 2                     # random starts of the exchange; the best is kept
    acceptance_deg: float = 30.0          # SMR acceptance half-angle
    visibility_margin_deg: float = VISIBILITY_MARGIN_DEG
    limit_margin_deg: float = LIMIT_MARGIN_DEG
    dwell_s: float = 10.0
    measure_s: float = MEASURE_S

    def __post_init__(self) -> None:
        if self.n < 1 or not 0 <= self.holdout < self.n:
            raise ValueError(f"n {self.n}, holdout {self.holdout}: need n >= 1 and 0 <= holdout < n")
        if self.candidates < self.n:
            raise ValueError(f"candidates {self.candidates} < n {self.n}")


# ------------------------------------------------------------------------------------ planning

@dataclass(frozen=True)
class PlannedCampaign:
    """A planned campaign and the figures that justify it."""

    robot: RobotModel
    settings: PlannerSettings
    base_guess: np.ndarray                # tracker <- base
    normals: np.ndarray                   # (k, 3) flange frame
    joints_deg: np.ndarray                # (N, n) in campaign order, rounded to 0.001 deg
    holdout: np.ndarray                   # positions in joints_deg reserved for validation
    identified: tuple[str, ...]           # the parameters the observability is computed for
    observability: Observability          # of the fit configurations
    random_observability: Observability   # of as many random feasible configurations (baseline)
    motion_s: float                       # motion time in campaign order
    random_order_motion_s: float          # mean over random orders of the same configurations
    estimated_campaign_s: float           # motion + N dwell + N k measure
    exchange: ExchangeResult
    candidates: int
    time_s: float
    stages_s: dict[str, float] = field(default_factory=dict)

    @property
    def fit(self) -> np.ndarray:
        """Positions in joints_deg used for the fit."""
        return np.setdiff1d(np.arange(self.joints_deg.shape[0]), self.holdout)


def plan_campaign(robot: RobotModel, tracker_in_base_mm: np.ndarray, settings: PlannerSettings = PlannerSettings(),
                  motion: MotionModel | None = None, normals: np.ndarray | None = None,
                  robot_dir: str | Path | None = None) -> PlannedCampaign:
    """Plan a campaign for ``robot`` measured by a tracker standing at ``tracker_in_base_mm``."""
    # small matrices: threaded BLAS only adds latency (as in solver.calibrate)
    with threadpool_limits(limits=1, user_api="blas"):
        return _plan(robot, tracker_in_base_mm, settings, motion, normals, robot_dir)


def _plan(robot: RobotModel, tracker_in_base_mm: np.ndarray, settings: PlannerSettings,
          motion: MotionModel | None, normals: np.ndarray | None, robot_dir: str | Path | None) -> PlannedCampaign:
    started = time.perf_counter()
    stages: dict[str, float] = {}
    rng = np.random.default_rng(settings.seed)
    motion = motion or default_motion(robot.n_joints)
    base_guess = tracker_facing_robot(tracker_in_base_mm)
    normals = smr_normals(robot, normals)
    check = feasibility(robot, base_guess, normals, settings.acceptance_deg, settings.visibility_margin_deg,
                        settings.limit_margin_deg, robot_dir)
    # rounding to 0.001 deg must not leave the feasible set: plan with the rounded values
    pool = np.radians(np.round(np.degrees(feasible_configurations(check, settings.candidates, rng)), 3))
    pool = pool[check.ok(pool)]
    stages["candidates"] = time.perf_counter() - started
    obs = observability_model(robot, base_guess, pool)
    blocks = obs.blocks(pool)
    n_fit = settings.n - settings.holdout
    t0 = time.perf_counter()
    exchange = d_optimal_exchange(blocks, n_fit, rng, settings.restarts)
    stages["exchange"] = time.perf_counter() - t0
    free = np.ones(pool.shape[0], dtype=bool)
    free[exchange.design] = False
    validation = spread_indices(pool, settings.holdout, free)
    chosen = np.concatenate([exchange.design, validation])
    is_validation = np.r_[np.zeros(n_fit, bool), np.ones(settings.holdout, bool)]
    q_deg = np.round(np.degrees(pool[chosen]), 3)
    t0 = time.perf_counter()
    home = np.zeros(robot.n_joints)
    order, motion_s = order_campaign(q_deg, motion, home, rng)
    stages["order"] = time.perf_counter() - t0
    random_orders = [sequence_motion_s(q_deg[rng.permutation(q_deg.shape[0])], motion, home) for _ in range(20)]
    random_fit = rng.choice(pool.shape[0], size=n_fit, replace=False)
    n_total, k = settings.n, robot.n_smrs
    return PlannedCampaign(
        robot=robot, settings=settings, base_guess=base_guess, normals=check.normals,
        joints_deg=q_deg[order], holdout=np.flatnonzero(is_validation[order]),
        identified=obs.identified, observability=Observability.of(blocks[exchange.design]),
        random_observability=Observability.of(blocks[random_fit]),
        motion_s=motion_s, random_order_motion_s=float(np.mean(random_orders)),
        estimated_campaign_s=motion_s + n_total * (settings.dwell_s + k * settings.measure_s),
        exchange=exchange, candidates=int(pool.shape[0]), time_s=time.perf_counter() - started,
        stages_s=stages)


def plan_document(planned: PlannedCampaign, robot_ref: str, name: str | None = None) -> dict[str, Any]:
    """A plan file's content (format of cell/plan.py) with the planner's report under ``planner:``."""
    s = planned.settings
    return {
        "format": PLAN_FORMAT,
        "name": name or f"{planned.robot.name}, {s.n} configurations",
        "robot": robot_ref,
        "base_guess": {"matrix": [[round(float(v), 6) + 0.0 for v in row] for row in planned.base_guess]},
        "smrs": {"normals": [[round(float(v), 6) + 0.0 for v in n] for n in planned.normals],
                 "acceptance_deg": s.acceptance_deg},
        "search": {"radius_mm": 10.0, "max_radius_mm": 50.0},
        "dwell_s": s.dwell_s,
        "retries": {"attempts": 4, "widen": 2.0},
        "configurations": [{"id": i + 1, "joints": [float(v) + 0.0 for v in q]}
                           for i, q in enumerate(planned.joints_deg)],
        "holdout": [int(i) + 1 for i in planned.holdout],
        "estimated_motion_s": round(planned.motion_s, 1),
        "planner": planner_block(planned),
    }


def planner_block(planned: PlannedCampaign) -> dict[str, Any]:
    """The planner's report as written to the plan (schema in docs/planner.md)."""
    s = planned.settings
    return {
        "method": "d-optimal exchange",
        "seed": s.seed,
        "candidates": planned.candidates,
        "identifiable_parameters": len(planned.identified),
        "fit_configurations": int(s.n - s.holdout),
        "observability": planned.observability.to_dict(),
        "random_observability": planned.random_observability.to_dict(),
        "random_order_motion_s": round(planned.random_order_motion_s, 1),
        "estimated_campaign_s": round(planned.estimated_campaign_s, 1),
        "margins_deg": {"limits": s.limit_margin_deg, "visibility": s.visibility_margin_deg},
    }
