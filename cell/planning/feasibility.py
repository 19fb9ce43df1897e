"""Which configurations a campaign may use: within the joint limits, every SMR facing the tracker,
every beam clear of the arm, the arm clear of the floor and of itself (``cell.planning.clearance``).

All checks run on many configurations at once; ``feasible_configurations`` draws a uniform
random pool of configurations that pass them all (rejection sampling, in batches).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cell.planning.clearance import CapsuleModel, UrdfCollision, capsule_model, collision_spec
from solver.kinematics import smr_view_angles
from solver.model import RobotModel

LIMIT_MARGIN_DEG = 5.0           # keep away from the hard stops
WRAP_LIMIT_DEG = 180.0           # wide-range joints (±400° wrists) are sampled in ±180°
VISIBILITY_MARGIN_DEG = 5.0      # the layout is only a guess: stay this far inside the acceptance
SAMPLE_BATCH = 8192
MAX_SAMPLES = 4_000_000          # give up (bad layout guess) after this many random draws


def tracker_facing_robot(tracker_in_base_mm: np.ndarray) -> np.ndarray:
    """tracker <- base for a levelled tracker standing at ``tracker_in_base_mm`` (robot base
    frame) with its x axis pointing horizontally at the robot's base axis."""
    position = np.asarray(tracker_in_base_mm, dtype=float)
    x = np.array([-position[0], -position[1], 0.0])
    if np.linalg.norm(x) < 1.0:
        raise ValueError(f"tracker at {position.tolist()} mm stands on the robot's base axis")
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, 1.0])
    y = np.cross(z, x)
    base_T_tracker = np.eye(4)
    base_T_tracker[:3, :3] = np.c_[x, y, z]
    base_T_tracker[:3, 3] = position
    return np.linalg.inv(base_T_tracker)


@dataclass(frozen=True)
class Feasibility:
    """The checks a planned configuration must pass, for many configurations at once (rad)."""

    robot: RobotModel                 # nominal, base = the layout guess (tracker <- base)
    normals: np.ndarray               # (k, 3) SMR normals, flange frame, unit
    max_view_rad: float               # acceptance less the margin
    lower: np.ndarray                 # (n,) rad, limits less the margin
    upper: np.ndarray
    capsules: CapsuleModel
    mesh: UrdfCollision | None = None

    @property
    def tracker_in_base(self) -> np.ndarray:
        R, t = self.robot.base[:3, :3], self.robot.base[:3, 3]
        return -R.T @ t

    def within_limits(self, q: np.ndarray) -> np.ndarray:
        return ((q >= self.lower) & (q <= self.upper)).all(axis=1)

    def view_angles(self, q: np.ndarray) -> np.ndarray:
        """(N, k) rad between each SMR's normal and its line of sight to the tracker."""
        return smr_view_angles(self.robot, q, self.normals)

    def visible(self, q: np.ndarray) -> np.ndarray:
        return (self.view_angles(q) <= self.max_view_rad).all(axis=1)

    def ok(self, q: np.ndarray) -> np.ndarray:
        """(N,) bool: limits, visibility, beams, floor and self clearance (cheapest first)."""
        q = np.atleast_2d(q)
        keep = self.within_limits(q)
        idx = np.flatnonzero(keep)
        idx = idx[self.visible(q[idx])]
        idx = idx[self.capsules.beams_clear(q[idx], self.tracker_in_base).all(axis=1)]
        idx = idx[self.capsules.ok(q[idx])]
        if self.mesh is not None and idx.size:
            idx = idx[self.mesh.ok(q[idx])]
        out = np.zeros(q.shape[0], dtype=bool)
        out[idx] = True
        return out


def feasibility(robot: RobotModel, base_guess: np.ndarray, normals: np.ndarray, acceptance_deg: float,
                visibility_margin_deg: float = VISIBILITY_MARGIN_DEG, limit_margin_deg: float = LIMIT_MARGIN_DEG,
                robot_dir: str | Path | None = None) -> Feasibility:
    """The feasibility checks for ``robot`` seen by a tracker at ``base_guess`` (tracker <- base)."""
    margin = math.radians(limit_margin_deg)
    lower, upper = robot.limits[:, 0] + margin, robot.limits[:, 1] - margin
    if (lower >= upper).any():
        raise ValueError(f"a joint range is narrower than twice the {limit_margin_deg} deg margin")
    spec = collision_spec(robot, robot_dir)
    mesh = (UrdfCollision(spec.urdf, robot.n_joints, spec.package_dirs, spec.srdf, spec.floor_clearance_mm)
            if spec.urdf is not None else None)
    n = np.asarray(normals, dtype=float)
    return Feasibility(robot.with_base(base_guess), n / np.linalg.norm(n, axis=1, keepdims=True),
                       math.radians(acceptance_deg - visibility_margin_deg), lower, upper,
                       capsule_model(robot, spec), mesh)


def sampling_bounds(check: Feasibility) -> tuple[np.ndarray, np.ndarray]:
    """Where random candidates are drawn: the limits less the margin, wide joints in ±180°."""
    wrap = math.radians(WRAP_LIMIT_DEG)
    return np.maximum(check.lower, -wrap), np.minimum(check.upper, wrap)


def feasible_configurations(check: Feasibility, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` random configurations (rad) that pass every check; uniform over the feasible
    set within the sampling bounds (rejection sampling, in batches)."""
    lo, hi = sampling_bounds(check)
    kept, have, drawn = [], 0, 0
    while have < count:
        if drawn >= MAX_SAMPLES:
            raise ValueError(f"only {have} of {count} random configurations pass the limit, "
                               "visibility and clearance checks; check the layout guess, the SMR "
                               "normals and the acceptance angle")
        q = rng.uniform(lo, hi, size=(SAMPLE_BATCH, lo.shape[0]))
        drawn += SAMPLE_BATCH
        q = q[check.ok(q)]
        kept.append(q)
        have += q.shape[0]
    return np.concatenate(kept)[:count]
