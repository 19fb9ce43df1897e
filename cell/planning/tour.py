"""The order a campaign visits its configurations in: a path from home through every one, as
short as the motion time model makes it (``drivers.motion``: synchronous trapezoidal PTP).

Nearest neighbour, then 2-opt and Or-opt to a local optimum, then a few perturb-and-improve
rounds (double bridge); the path ends anywhere.
"""
from __future__ import annotations

import numpy as np

from drivers.motion import MotionModel, trapezoid_time

TOUR_KICKS = 60                  # perturb-and-improve rounds after the first local optimum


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
