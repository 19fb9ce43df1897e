"""Which parameters the data can identify: the pivoted QR of the scaled identification
Jacobian, taken at the default cut-off from its normal equations (``_by_normal_equations``).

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
from typing import Callable, Protocol, Union

import numpy as np


class JacobianProducts(Protocol):
    """A Jacobian known by its normal equations and its products (``kinematics.GridJacobian``):
    what the default cut-off's test needs of it, without the (rows, P) matrix. ``dense``: the
    matrix, for a finer cut-off (the QR's), or None."""

    @property
    def shape(self) -> tuple[int, int]: ...
    @property
    def gram(self) -> np.ndarray: ...
    def product_norms(self, E: np.ndarray) -> np.ndarray: ...


Jacobian = Union[np.ndarray, JacobianProducts]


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


def analyse(jacobian: Jacobian, scale: np.ndarray, names: list[str],
            tol: float = RESOLVABLE_PIVOT, preference: np.ndarray | None = None,
            dense: Callable[[], np.ndarray] | None = None) -> Identifiability:
    """Identifiable parameter set of ``jacobian`` (rows, P) whose columns are in ``names`` order,
    the matrix or its normal equations and products (``JacobianProducts``; a cut-off below
    GRAM_RESOLVES then takes the matrix from ``dense``). ``preference``: (P,) ranks, lower kept
    first among columns the readings cannot tell apart (``ParameterLayout.preference``); None:
    the earlier column."""
    P = jacobian.shape[1]
    rank_of = np.arange(P) if preference is None else np.asarray(preference)
    weights = scale * (1.0 - TIE_BREAK * rank_of / max(P, 1))
    # (the default way needs numpy alone; the finer one imports scipy: loading a robot file needs none)
    if tol >= GRAM_RESOLVES:
        pivoted = _by_normal_equations(jacobian, weights, tol)
    elif isinstance(jacobian, np.ndarray):
        pivoted = _by_qr(jacobian, weights, tol)
    elif dense is not None:
        pivoted = _by_qr(dense(), weights, tol)
    else:
        raise ValueError(f"a cut-off of {tol:g} is decided on the Jacobian itself; none given")
    rank, perm, p0 = pivoted.rank, pivoted.perm, pivoted.p0
    order = np.argsort(perm[:rank])                    # pivot order -> vector order
    keep = perm[:rank][order]
    held = np.argsort(perm[rank:])
    dependent = perm[rank:][held]
    coefs, whole, left = pivoted.coefs[order][:, held], pivoted.whole[held], pivoted.left[held]
    fixed = []
    for c, j in enumerate(dependent):
        if whole[c] <= tol * p0:
            fixed.append(FixedParameter(names[j], "does not move the readings used"))
            continue
        coef = coefs[:, c]
        top = np.argsort(-np.abs(coef))[:3]
        terms = " ".join(f"{coef[t]:+.3g}·{names[keep[t]]}" for t in top if abs(coef[t]) > 1e-3)
        if not terms:
            fixed.append(FixedParameter(names[j], "does not move the readings used"))
        elif left[c] / p0 <= EXACT_DEPENDENCE:
            fixed.append(FixedParameter(names[j], f"linearly dependent: ≈ {terms} (scaled units)"))
        else:
            fixed.append(FixedParameter(names[j], f"not resolved by these readings (what the others leave "
                                                  f"of it is {left[c] / p0:.2g} of the best-resolved direction, "
                                                  f"cut-off {tol:g}): ≈ {terms} (scaled units)"))
    sv = np.linalg.svd(pivoted.R11, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv.size and sv[-1] > 0 else float("inf")
    return Identifiability(keep, tuple(fixed), cond, pivoted.gram)


# The rank test at RESOLVABLE_PIVOT is one at its square in the normal equations, 1e-8 of their
# largest diagonal: eight orders above their rounding, so they decide it as the Jacobian's own QR
# does. A cut-off below this (its square within 10^4 of rounding) is decided on the Jacobian.
GRAM_RESOLVES = 1e-6


@dataclass(frozen=True)
class _Pivoted:
    """What the pivoted factorisation of the scaled Jacobian says, in pivot order (``perm``):
    R11, the identified columns' triangle; for each held column, its least-squares coefficients
    on the identified ones (rank, held), its length (``whole``) and what they leave of it
    (``left``), all in scaled units; ``p0`` the largest pivot; ``gram`` J^T J, unscaled, in
    vector order (LM's first normal equations)."""

    rank: int
    perm: np.ndarray
    p0: float
    R11: np.ndarray
    coefs: np.ndarray
    whole: np.ndarray
    left: np.ndarray
    gram: np.ndarray


def _by_qr(jacobian: np.ndarray, weights: np.ndarray, tol: float) -> _Pivoted:
    """Householder's pivoted QR of the scaled Jacobian (compressed first when tall): only R is
    needed, Q's columns being orthonormal, so what the identified columns leave of a held one,
    its least-squares combination of them and the condition number all follow from R (forming
    Q, then lstsq and an SVD on the tall matrix, was most of the time at 10^4 poses)."""
    import scipy.linalg
    _, R, perm = scipy.linalg.qr(_compressed(jacobian, weights), mode="raw", pivoting=True, overwrite_a=True)
    pivots = np.abs(np.diag(R))
    rank = int((pivots > tol * pivots[0]).sum()) if pivots.size and pivots[0] > 0 else 0
    R11, R12 = R[:rank, :rank], R[:, rank:]             # R12: held columns in Q's basis
    coefs = (scipy.linalg.solve_triangular(R11, R12[:rank]) if rank and R12.shape[1]
             else np.zeros((rank, R12.shape[1])))
    P = jacobian.shape[1]
    gram = np.empty((P, P))
    gram[np.ix_(perm, perm)] = R.T @ R
    gram /= np.outer(weights, weights)
    return _Pivoted(rank, perm, float(pivots[0]) if pivots.size else 0.0, R11, coefs,
                    np.linalg.norm(R12, axis=0), np.linalg.norm(R12[rank:], axis=0), gram)


def _by_normal_equations(jacobian: Jacobian, weights: np.ndarray, tol: float) -> _Pivoted:
    """The same from J^T J, which LM needs anyway: pivoted Cholesky (``pivoted_cholesky``) of the scaled
    normal equations picks, step by step, the column with the most left after projection on
    those picked, as the pivoted QR does, and so the same pivots, rank and R11 (to rounding;
    GRAM_RESOLVES). The held columns' least-squares fits come from the Gram too, but not what
    they leave: for an exact dependence that is rounding in the Jacobian (~1e-16 of the largest
    pivot) and its square root in the normal equations (~1e-8), on the wrong side of
    EXACT_DEPENDENCE. So it is measured on the Jacobian itself, one product with it: the Gram's
    fit is off by ~cond^2 rounding, but along the directions the Jacobian maps smallest, so
    what it leaves is the least-squares residual to ~cond x 1e-16 of the largest pivot (at the
    cut-off's cond <= ~1e4, far below EXACT_DEPENDENCE). At 10^4 poses x 3 SMRs the normal
    equations and that product take 11 ms where the row-blocked QR took 32. numpy alone: the
    sum fit imports no scipy (``pivoted_cholesky``)."""
    P = jacobian.shape[1]
    # syrk: one pass over the Jacobian; or the normal equations it came as
    gram = jacobian.T @ jacobian if isinstance(jacobian, np.ndarray) else jacobian.gram
    if not np.isfinite(gram).all():
        raise ValueError("the identification Jacobian is not finite")
    scaled = gram * np.outer(weights, weights)
    p0 = float(np.sqrt(scaled.diagonal().max())) if P else 0.0
    if p0 == 0.0:
        return _Pivoted(0, np.arange(P), 0.0, np.zeros((0, 0)), np.zeros((0, P)),
                        np.zeros(P), np.zeros(P), gram)
    # it stops at the first pivot whose square is at most (tol p0)^2: the rank test of _by_qr
    R11, perm = pivoted_cholesky(scaled, (tol * p0) ** 2)
    rank = R11.shape[0]
    held = perm[rank:]
    whole = np.sqrt(scaled.diagonal()[held])
    coefs, left = np.zeros((rank, held.size)), whole.copy()
    if rank and held.size:
        # the fits from the scaled Gram itself, R11^-1 R11^-T G12 (R11 is rank x rank: numpy's
        # LU of a triangle is the triangle, so its solve is the triangular solve)
        coefs = np.linalg.solve(R11, np.linalg.solve(R11.T, scaled[np.ix_(perm[:rank], held)]))
        # E maps the columns to each held column minus its fit; r^T = E^T J^T, on the Jacobian
        # itself (in this orientation BLAS streams J once: 4 ms at 10^4 poses, J E took 6)
        E = np.zeros((P, held.size))
        E[held, np.arange(held.size)] = weights[held]
        E[perm[:rank]] = -weights[perm[:rank], None] * coefs
        if isinstance(jacobian, np.ndarray):
            rt = E.T @ jacobian.T
            left = np.sqrt(np.einsum("ji,ji->j", rt, rt))
        else:                                   # |J E| from the products, each row formed before a square
            left = jacobian.product_norms(E)
    return _Pivoted(int(rank), perm, p0, R11, coefs, whole, left, gram)


def pivoted_cholesky(a: np.ndarray, stop: float) -> tuple[np.ndarray, np.ndarray]:
    """Pivoted Cholesky of the symmetric positive semi-definite ``a`` (P, P), as LAPACK's dpstrf
    (unblocked, dpstf2): each step takes the column with the largest diagonal left after the
    columns taken, until that is at most ``stop``. Returns ``R`` (rank, rank), upper, and ``perm``
    (P,) with R^T R = a[perm[:rank]][:, perm[:rank]] and perm[rank:] the columns left.

    Written with numpy, P steps of vector work (~1 ms at 45 parameters, against dpstrf's 15 µs;
    a fit calls it once): dpstrf is scipy's, and importing scipy costs a 100-pose `cell solve
    --method sum` more than everything else it does (docs/solver.md, "What a command imports").
    The pivots, ties and stop are dpstf2's: the first of equal diagonals, in the order its swaps
    leave them (tests/test_solver.py compares the two)."""
    P = a.shape[0]
    U = np.zeros((P, P))                    # R, its columns in pivot order as the steps swap them
    left = a.diagonal().astype(float)       # in the same order: the diagonal the steps taken leave
    perm = np.arange(P)
    for k in range(P):
        j = k + int(np.argmax(left[k:]))
        pivot = left[j]
        if not pivot > stop:                # also a NaN: what is left is not positive
            return U[:k, :k], perm
        if j != k:
            perm[k], perm[j] = perm[j], perm[k]
            left[k], left[j] = left[j], left[k]
            U[:k, [k, j]] = U[:k, [j, k]]
        U[k, k] = np.sqrt(pivot)
        row = U[k, k + 1:]                  # a view: step k's row of R, filled in place
        np.take(a[perm[k]], perm[k + 1:], out=row)
        row -= U[:k, k] @ U[:k, k + 1:]
        row /= U[k, k]
        left[k + 1:] -= row * row
    return U, perm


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

