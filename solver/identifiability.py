"""Which parameters the data can identify: pivoted QR on the scaled identification Jacobian.

Columns are scaled so that 1 mm and 1 mrad weigh alike; a column whose pivot falls below
``tol`` times the largest is a combination of the others (or does not move the readings at all)
and is held at its nominal value. Nothing is picked by hand: the same rule serves any arm,
convention and measurement set.

The cut-off is what the data can resolve, not what floating point can: a pivot of 1e-4 of the
largest means the parameter's 1-sigma is ~1e4 times that of the best-resolved direction (tracker
noise of 10 µm then allows ~0.1 m or ~0.1 rad: no physical information). Below it a parameter
only absorbs noise and unmodelled error (on the real UR5 data a 1e-7 cut-off kept two such
directions, condition 1.2e6, and joint 5 drifted to theta -9°, alpha -97.7°); at 1e-4 the same
data keep the 25 parameters other identifiers keep, condition ~260. Exact dependencies (parallel
axes, a base rotation about joint 1's axis) sit at ~1e-16 and are held either way.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


RESOLVABLE_PIVOT = 1e-4     # relative pivot on the scaled Jacobian below which a column is held
# Columns equal up to rounding (j1.theta and base.rz, say) tie in the pivot search, and which one
# rounding favours changes with the LAPACK build. The column of preference rank r is weighted by
# 1 - TIE_BREAK * r / P: far above rounding (1e-16), far below any difference that means
# something, so of tied columns the preferred is kept, on every machine.
TIE_BREAK = 1e-9
EXACT_DEPENDENCE = 1e-9     # relative size of what the identified columns leave of an exact combination


# Above this many rows the scaled Jacobian is first compressed block by block (``_compressed``)
TSQR_ROWS = 4096
TSQR_BLOCK = 1024      # rows per block: 1024 x 40 doubles stay in the L2 cache


@dataclass(frozen=True)
class FixedParameter:
    name: str
    reason: str


@dataclass(frozen=True)
class Identifiability:
    identified: np.ndarray          # indices into the model's parameter vector, in vector order
    fixed: tuple[FixedParameter, ...]
    condition_number: float         # of the scaled Jacobian restricted to the identified set
    # J^T J of the Jacobian analysed (P, P), from R (R^T R, orthogonal Q): LM's first normal
    # equations without one more product over the whole Jacobian
    gram: np.ndarray | None = None

    @property
    def rank(self) -> int:
        return int(self.identified.size)


def analyse(jacobian: np.ndarray, scale: np.ndarray, names: list[str],
            tol: float = RESOLVABLE_PIVOT, preference: np.ndarray | None = None) -> Identifiability:
    """Identifiable parameter set of ``jacobian`` (rows, P) whose columns are in ``names`` order.
    ``preference``: (P,) ranks, lower kept first among columns the readings cannot tell apart
    (``ParameterLayout.preference``); None: the earlier column."""
    P = jacobian.shape[1]
    rank_of = np.arange(P) if preference is None else np.asarray(preference)
    weights = scale * (1.0 - TIE_BREAK * rank_of / max(P, 1))
    # Only R is needed: Q's columns are orthonormal, so what the identified columns leave of a
    # held one, its least-squares combination of them and the condition number all follow from
    # R (forming Q, then lstsq and an SVD on the tall matrix, was most of the time at 10^4 poses).
    import scipy.linalg    # here, not at import: loading a robot file (cell check, cell run) needs no scipy
    _, R, perm = scipy.linalg.qr(_compressed(jacobian, weights), mode="raw", pivoting=True, overwrite_a=True)
    pivots = np.abs(np.diag(R))
    rank = int((pivots > tol * pivots[0]).sum()) if pivots.size and pivots[0] > 0 else 0
    order = np.argsort(perm[:rank])                    # pivot order -> vector order
    keep = perm[:rank][order]
    held = np.argsort(perm[rank:])
    dependent = perm[rank:][held]
    R11, R12 = R[:rank, :rank], R[:, rank:][:, held]    # R12: held columns in Q's basis
    coefs = (scipy.linalg.solve_triangular(R11, R12[:rank])[order] if dependent.size and rank
             else np.zeros((rank, dependent.size)))
    fixed = []
    for c, j in enumerate(dependent):
        if np.linalg.norm(R12[:, c]) <= tol * pivots[0]:
            fixed.append(FixedParameter(names[j], "does not move the readings used"))
            continue
        coef = coefs[:, c]
        top = np.argsort(-np.abs(coef))[:3]
        terms = " ".join(f"{coef[t]:+.3g}·{names[keep[t]]}" for t in top if abs(coef[t]) > 1e-3)
        left = float(np.linalg.norm(R12[rank:, c])) / pivots[0]
        if not terms:
            fixed.append(FixedParameter(names[j], "does not move the readings used"))
        elif left <= EXACT_DEPENDENCE:
            fixed.append(FixedParameter(names[j], f"linearly dependent: ≈ {terms} (scaled units)"))
        else:
            fixed.append(FixedParameter(names[j], f"not resolved by these readings (what the others leave "
                                                  f"of it is {left:.2g} of the best-resolved direction, "
                                                  f"cut-off {tol:g}): ≈ {terms} (scaled units)"))
    sv = np.linalg.svd(R11, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv.size and sv[-1] > 0 else float("inf")
    gram = np.empty((P, P))
    gram[np.ix_(perm, perm)] = R.T @ R
    gram /= np.outer(weights, weights)
    return Identifiability(keep, tuple(fixed), cond, gram)


def _compressed(jacobian: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The columns of ``jacobian`` (rows, P) times ``weights``, or, for a tall one, a matrix of
    at most (rows / TSQR_BLOCK + 1) * P rows with the same R: the stacked triangles of each row
    block's Householder QR (TSQR). The Jacobian is [Q_1 R_1; Q_2 R_2; ...] = diag(Q_b) [R_b], an
    orthogonal map of the stack, so the stack's pivoted QR is the Jacobian's: the same pivots,
    R and rank, with Householder's accuracy (no normal equations). One pass over the Jacobian,
    each block in cache: the pivoted QR of all 3x10^4 x 3 rows at once walks the whole matrix
    once per column (40 passes over 29 MB), 50-100 ms depending on what else loads the memory
    bus, where the blocks take ~40 ms."""
    if jacobian.shape[0] <= TSQR_ROWS:
        return jacobian * weights
    from scipy.linalg import lapack
    P = jacobian.shape[1]
    triangles = []
    for b0 in range(0, jacobian.shape[0], TSQR_BLOCK):
        qr, _, _, info = lapack.dgeqrf(jacobian[b0:b0 + TSQR_BLOCK] * weights, overwrite_a=True)
        if info != 0:
            raise ValueError(f"QR of the Jacobian failed (LAPACK info {info})")
        triangles.append(np.triu(qr[:P]))
    return np.vstack(triangles)

