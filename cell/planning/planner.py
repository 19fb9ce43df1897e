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
   come from the motion time model (``drivers.sim.motion``: synchronous trapezoidal PTP). Nearest
   neighbour, then 2-opt and Or-opt to a local optimum, then a few perturb-and-improve rounds
   (double bridge). Estimated campaign time = motion + N·dwell + N·k·measure_s.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from cell.planning.clearance import CapsuleModel, UrdfCollision, capsule_model, collision_spec
from drivers.sim.motion import MotionModel, trapezoid_time
from drivers.sim.robot import DEFAULT_ACCEL_DEG_S2, DEFAULT_SPEED_DEG_S
from solver.calibrate import spread_indices
from solver.identifiability import analyse
from solver.kinematics import chain_frames, identification_jacobian
from solver.model import RobotModel

PLAN_FORMAT = "kincell.plan/1"
LIMIT_MARGIN_DEG = 5.0           # keep away from the hard stops
WRAP_LIMIT_DEG = 180.0           # wide-range joints (±400° wrists) are sampled in ±180°
VISIBILITY_MARGIN_DEG = 5.0      # the layout is only a guess: stay this far inside the acceptance
MEASURE_S = 1.0                  # tracker time per SMR reading (the simulated tracker's default)
SAMPLE_BATCH = 8192
MAX_SAMPLES = 4_000_000          # give up (bad layout guess) after this many random draws
EXCHANGE_SHORTLIST = 16          # swaps evaluated exactly per step: this many in x this many out
EXCHANGE_MAX_STEPS = 5000
TOUR_KICKS = 60                  # perturb-and-improve rounds after the first local optimum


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


def default_motion(n_joints: int) -> MotionModel:
    """The simulated robot's default speeds and accelerations (``drivers.sim.robot``)."""
    speed = (DEFAULT_SPEED_DEG_S * n_joints)[:n_joints]
    accel = (DEFAULT_ACCEL_DEG_S2 * n_joints)[:n_joints]
    return MotionModel.of(speed, accel)


# ------------------------------------------------------------------------------ feasibility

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
        f = chain_frames(self.robot, q)
        p = f.flange_t[:, None, :] + np.einsum("nij,kj->nki", f.flange_R, self.robot.smrs)
        normal = np.einsum("nij,kj->nki", f.flange_R, self.normals)
        sight = -p / np.linalg.norm(p, axis=2, keepdims=True)       # the tracker is the origin
        return np.arccos(np.clip(np.einsum("nki,nki->nk", normal, sight), -1.0, 1.0))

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


# ----------------------------------------------------------------------------- observability

@dataclass(frozen=True)
class Observability:
    """Observability indices of a set of configurations from the singular values of its scaled
    identification Jacobian (identifiable columns only). Larger is better for O1-O5.

    O1 = (prod sigma_i)^(1/p) / sqrt(m)   (Borm & Menq; m configurations, p parameters)
    O2 = sigma_min / sigma_max            (Driels & Pathre: inverse condition number)
    O3 = sigma_min                        (Nahvi et al.)
    O4 = sigma_min^2 / sigma_max          (noise amplification index, Nahvi & Hollerbach)
    O5 = 1 / sum(1 / sigma_i^2)           (Sun & Hollerbach)
    """

    O1: float
    O2: float
    O3: float
    O4: float
    O5: float
    condition_number: float
    configurations: int
    parameters: int

    @classmethod
    def of(cls, jacobian_blocks: np.ndarray) -> "Observability":
        """From per-configuration blocks (m, rows, p) of the scaled Jacobian."""
        m, rows, p = jacobian_blocks.shape
        sv = np.linalg.svd(jacobian_blocks.reshape(m * rows, p), compute_uv=False)
        lo, hi = float(sv[-1]), float(sv[0])
        o1 = float(np.exp(np.log(sv).mean()) / math.sqrt(m)) if lo > 0 else 0.0
        return cls(O1=o1, O2=lo / hi, O3=lo, O4=lo * lo / hi,
                   O5=float(1.0 / np.sum(1.0 / sv ** 2)) if lo > 0 else 0.0,
                   condition_number=hi / lo if lo > 0 else math.inf, configurations=m, parameters=p)

    def to_dict(self) -> dict[str, float]:
        return {k: float(f"{getattr(self, k):.5g}") for k in ("O1", "O2", "O3", "O4", "O5", "condition_number")}


@dataclass(frozen=True)
class ObservabilityModel:
    """Per-configuration blocks of the scaled identification Jacobian, identifiable columns."""

    located: RobotModel              # nominal model registered to the layout guess
    identified: tuple[str, ...]
    columns: np.ndarray              # indices into located.parameter_names()

    def blocks(self, q: np.ndarray) -> np.ndarray:
        """(m, k*3, p) scaled Jacobian blocks for configurations ``q`` (m, n) rad."""
        return _scaled_blocks(self.located, q)[:, :, self.columns]


def _scaled_blocks(model: RobotModel, q: np.ndarray) -> np.ndarray:
    q = np.atleast_2d(q)
    m, k = q.shape[0], model.n_smrs
    _, J = identification_jacobian(model, q, np.tile(np.arange(k), m), np.repeat(np.arange(m), k))
    return (J * model.parameter_scale()).reshape(m, k * 3, -1)


def observability_model(robot: RobotModel, base_guess: np.ndarray, q_pool: np.ndarray) -> ObservabilityModel:
    """Which parameters the solver would identify from readings at ``q_pool`` (pivoted QR on the
    scaled Jacobian, as ``solver.calibrate`` does), at the nominal model placed by the guess."""
    located = robot.with_base(base_guess)
    names = located.parameter_names()
    q = np.atleast_2d(q_pool)
    k = located.n_smrs
    _, J = identification_jacobian(located, q, np.tile(np.arange(k), q.shape[0]), np.repeat(np.arange(q.shape[0]), k))
    ident = analyse(J.reshape(-1, len(names)), located.parameter_scale(), names)
    return ObservabilityModel(located, tuple(names[j] for j in ident.identified), ident.identified)


# ----------------------------------------------------------------------------- D-optimal design

@dataclass(frozen=True)
class ExchangeResult:
    design: np.ndarray               # (n,) indices into the pool
    logdet: float                    # log det(JᵀJ) of the design
    logdet_start: float              # of the random start it came from
    steps: int                       # swaps applied (all restarts)
    restarts: int


def _logdet(m: np.ndarray) -> np.ndarray:
    sign, val = np.linalg.slogdet(m)
    return np.where(sign > 0, val, -np.inf)


def _logdet_spd(m: np.ndarray) -> np.ndarray:
    """log det of symmetric positive definite matrices (..., r, r): Cholesky, faster than LU."""
    return 2.0 * np.log(np.diagonal(np.linalg.cholesky(m), axis1=-2, axis2=-1)).sum(axis=-1)


def d_optimal_exchange(blocks: np.ndarray, n: int, rng: np.random.Generator, restarts: int = 2,
                       shortlist: int = EXCHANGE_SHORTLIST) -> ExchangeResult:
    """Choose ``n`` of the pool's configurations (``blocks`` (C, r, p)) maximising log det(JᵀJ).

    From a random n-subset, repeat: with V = M⁻¹ (M = JᵀJ of the design) every candidate's
    variance block A_c = J_c V J_cᵀ gives the gain of adding it, log det(I + A_c), and every
    design point's the loss of removing it, log det(I - A_d). For the ``shortlist`` best of each,
    the exact change of a swap is log det [[I + A_c, A_cd], [-A_cdᵀ, I - A_d]] (A_cd = J_c V J_dᵀ);
    the best swap is applied while it raises log det. When the shortlist has none left, every
    (candidate, design point) swap is evaluated exactly (``_best_swap``); the design is final
    when no swap at all raises log det. Best of ``restarts`` random starts.
    """
    C, r, p = blocks.shape
    if n * r < p:
        raise ValueError(f"{n} configurations give {n * r} rows for {p} parameters")
    if n >= C:
        raise ValueError(f"a pool of {C} candidates cannot give a choice of {n}")
    info = np.einsum("cip,ciq->cpq", blocks, blocks)                         # (C, p, p)
    eye_r = np.eye(r)
    best: ExchangeResult | None = None
    steps = 0
    for _ in range(max(1, restarts)):
        design = rng.choice(C, size=n, replace=False)
        M = info[design].sum(axis=0)
        start = float(_logdet(M))
        tol = 1e-9 * max(1.0, abs(start))
        for _ in range(EXCHANGE_MAX_STEPS):
            V = np.linalg.inv(M)
            JV = (blocks.reshape(-1, p) @ V).reshape(C, r, p)
            A = JV @ blocks.transpose(0, 2, 1)                              # (C, r, r)
            in_design = np.zeros(C, dtype=bool)
            in_design[design] = True
            gain = np.where(in_design, -np.inf, _logdet_spd(eye_r + A))
            loss = _logdet(eye_r - A[design])                               # <= 0
            add = np.argsort(-gain)[:shortlist]
            out = np.argsort(-loss)[:shortlist]                             # cheapest removals
            change = _swap_changes(JV, A, blocks, add, design[out])         # (a, d)
            ia, idd = np.unravel_index(int(np.argmax(change)), change.shape)
            c, d_pos, delta = int(add[ia]), int(out[idd]), float(change[ia, idd])
            if not delta > tol:
                c, d_pos, delta = _best_swap(JV, A, blocks, np.flatnonzero(~in_design), design, tol)
                if not delta > tol:
                    break
            M = M + info[c] - info[design[d_pos]]
            design = design.copy()
            design[d_pos] = c
            steps += 1
        value = float(_logdet(M))
        if best is None or value > best.logdet:
            best = ExchangeResult(np.sort(design), value, start, 0, 0)
    assert best is not None
    return ExchangeResult(best.design, best.logdet, best.logdet_start, steps, max(1, restarts))


def _swap_changes(JV: np.ndarray, A: np.ndarray, blocks: np.ndarray, add: np.ndarray,
                  drop: np.ndarray) -> np.ndarray:
    """Exact change of log det for swapping each ``add`` in for each ``drop`` (a, d)."""
    r = A.shape[1]
    eye_r = np.eye(r)
    A_cd = JV[add][:, None] @ blocks[drop][None].transpose(0, 1, 3, 2)      # (a, d, r, r)
    top = np.concatenate([np.broadcast_to(eye_r + A[add][:, None], A_cd.shape), A_cd], axis=3)
    bottom = np.concatenate([-A_cd.transpose(0, 1, 3, 2),
                             np.broadcast_to(eye_r - A[drop][None], A_cd.shape)], axis=3)
    return _logdet(np.concatenate([top, bottom], axis=2))


def _best_swap(JV: np.ndarray, A: np.ndarray, blocks: np.ndarray, outside: np.ndarray,
               design: np.ndarray, tol: float, chunk: int = 512) -> tuple[int, int, float]:
    """The best of all swaps (candidate c in, design position d out), exactly, where one raises
    log det by more than ``tol``:

        change = log det(I + A_c) + log det(I - A_d + GᵀG),   G = L_c⁻¹ J_c V J_dᵀ,
        L_c Lᵀ_c = I + A_c  (Woodbury for the removal after the addition).

    log det X <= tr X - r bounds every pair cheaply (one GEMM per chunk of candidates); only the
    pairs the bound cannot rule out get a determinant.
    """
    C, r, p = blocks.shape
    eye_r = np.eye(r)
    L = np.linalg.cholesky(eye_r + A[outside])
    gain = 2.0 * np.log(np.diagonal(L, axis1=-2, axis2=-1)).sum(axis=-1)
    Bc = np.linalg.solve(L, JV[outside])                                     # (c, r, p)
    rest = eye_r - A[design]                                                 # (d, r, r)
    rest_trace = np.trace(rest, axis1=1, axis2=2) - r                        # (d,)
    Jd = blocks[design].reshape(-1, p)                                       # (d r, p)
    n_d = design.size
    best = (-1, -1, -np.inf)
    for lo in range(0, outside.size, chunk):
        sel = slice(lo, lo + chunk)
        G = (Bc[sel].reshape(-1, p) @ Jd.T).reshape(-1, r, n_d, r).transpose(0, 2, 1, 3)  # (cc, d, r, r)
        bound = gain[sel][:, None] + rest_trace[None] + np.einsum("cdij,cdij->cd", G, G)
        ci, di = np.nonzero(bound > max(tol, best[2]))
        if ci.size == 0:
            continue
        X = rest[di] + G[ci, di].transpose(0, 2, 1) @ G[ci, di]
        change = gain[sel][ci] + _logdet(X)
        k = int(np.argmax(change))
        if change[k] > best[2]:
            best = (int(outside[lo + ci[k]]), int(di[k]), float(change[k]))
    return best


# ----------------------------------------------------------------------------------- ordering

def move_times(motion: MotionModel, q_deg: np.ndarray) -> np.ndarray:
    """(N, N) seconds of the synchronous PTP move between every pair of configurations (deg)."""
    q = np.asarray(q_deg, dtype=float)
    distance = np.abs(q[:, None, :] - q[None, :, :])
    return trapezoid_time(distance, motion.speed_deg_s, motion.accel_deg_s2).max(axis=2) + motion.settle_s


def path_time(times: np.ndarray, path: np.ndarray) -> float:
    return float(times[path[:-1], path[1:]].sum())


def _two_opt(D: np.ndarray, path: np.ndarray) -> tuple[np.ndarray, bool]:
    """Reverse inner sections of ``path`` (both ends fixed) while that shortens it."""
    improved_any = False
    L = path.shape[0]
    improved = True
    while improved:
        improved = False
        for i in range(1, L - 2):
            a, b = path[i - 1], path[i]
            c, d = path[i + 1:L - 1], path[i + 2:L]                      # j = i+1 .. L-2
            delta = D[a, c] + D[b, d] - D[a, b] - D[c, d]
            j = int(np.argmin(delta))
            if delta[j] < -1e-9:
                j += i + 1
                path[i:j + 1] = path[i:j + 1][::-1].copy()
                improved = improved_any = True
    return path, improved_any


def _or_opt(D: np.ndarray, path: np.ndarray) -> tuple[np.ndarray, bool]:
    """Move runs of 1-3 consecutive configurations (either way round) to a better place."""
    improved_any = False
    improved = True
    while improved:
        improved = False
        L = path.shape[0]
        for length in (1, 2, 3):
            for i in range(1, L - length):
                j = i + length - 1                                           # run path[i..j]
                if j >= L - 1:
                    break
                p, s0, s1, nx = path[i - 1], path[i], path[j], path[j + 1]
                removed = D[p, s0] + D[s1, nx] - D[p, nx]
                rest = np.concatenate([path[:i], path[j + 1:]])
                u, v = rest[:-1], rest[1:]                                   # insert between u, v
                fwd = D[u, s0] + D[s1, v] - D[u, v]
                rev = D[u, s1] + D[s0, v] - D[u, v]
                best_fwd, best_rev = int(np.argmin(fwd)), int(np.argmin(rev))
                gain_fwd, gain_rev = removed - fwd[best_fwd], removed - rev[best_rev]
                if max(gain_fwd, gain_rev) > 1e-9:
                    run = path[i:j + 1].copy()
                    at = best_fwd if gain_fwd >= gain_rev else best_rev
                    if gain_fwd < gain_rev:
                        run = run[::-1]
                    path = np.concatenate([rest[:at + 1], run, rest[at + 1:]])
                    improved = improved_any = True
                    break
            if improved:
                break
    return path, improved_any


def _local_search(D: np.ndarray, path: np.ndarray) -> np.ndarray:
    while True:
        path, a = _two_opt(D, path)
        path, b = _or_opt(D, path)
        if not (a or b):
            return path


def order_campaign(q_deg: np.ndarray, motion: MotionModel, start_deg: np.ndarray,
                   rng: np.random.Generator, kicks: int = TOUR_KICKS) -> tuple[np.ndarray, float]:
    """Order (N,) of the configurations ``q_deg`` (N, n) for the shortest motion time from
    ``start_deg``, and that time (s). The path ends anywhere."""
    n_cfg = q_deg.shape[0]
    nodes = np.vstack([np.asarray(start_deg, dtype=float)[None], q_deg])
    D = np.zeros((n_cfg + 2, n_cfg + 2))
    D[:n_cfg + 1, :n_cfg + 1] = move_times(motion, nodes)
    D[n_cfg + 1, :] = D[:, n_cfg + 1] = 0.0         # a free end: reaching "done" costs nothing
    # nearest neighbour from home
    left = np.ones(n_cfg + 1, dtype=bool)
    left[0] = False
    path = [0]
    for _ in range(n_cfg):
        here = path[-1]
        nxt = int(np.argmin(np.where(left, D[here, :n_cfg + 1], np.inf)))
        path.append(nxt)
        left[nxt] = False
    path_arr = _local_search(D, np.array(path + [n_cfg + 1]))
    best, best_t = path_arr, path_time(D, path_arr)
    for _ in range(kicks if n_cfg >= 8 else 0):
        # double bridge on the inner part: A B C D -> A C B D
        cut = np.sort(rng.choice(np.arange(2, n_cfg + 1), size=3, replace=False))
        inner = best
        trial = np.concatenate([inner[:cut[0]], inner[cut[1]:cut[2]], inner[cut[0]:cut[1]], inner[cut[2]:]])
        trial = _local_search(D, trial)
        t = path_time(D, trial)
        if t < best_t - 1e-9:
            best, best_t = trial, t
    order = best[1:-1] - 1
    return order, best_t


def sequence_motion_s(q_deg: np.ndarray, motion: MotionModel, start_deg: np.ndarray) -> float:
    """Motion time (s) of visiting ``q_deg`` in the given order from ``start_deg``."""
    nodes = np.vstack([np.asarray(start_deg, dtype=float)[None], q_deg])
    d = np.abs(np.diff(nodes, axis=0))
    return float((trapezoid_time(d, motion.speed_deg_s, motion.accel_deg_s2).max(axis=1) + motion.settle_s).sum())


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
    normals = default_normals(robot) if normals is None else np.asarray(normals, dtype=float)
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


def default_normals(robot: RobotModel) -> np.ndarray:
    """SMR normals (k, 3), flange frame: the robot file's ``smr_normals`` if it has them, else
    flange +z (SMRs on posts pointing out of the flange)."""
    given = robot.extra.get("smr_normals")
    if given is None:
        return np.tile([0.0, 0.0, 1.0], (robot.n_smrs, 1))
    n = np.asarray(given, dtype=float)
    if n.shape != (robot.n_smrs, 3):
        raise ValueError(f"smr_normals: need one [x, y, z] per SMR ({robot.n_smrs})")
    return n / np.linalg.norm(n, axis=1, keepdims=True)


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
