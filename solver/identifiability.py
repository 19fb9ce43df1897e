"""Which parameters the data can identify: pivoted QR on the scaled identification Jacobian.

Columns are scaled so that 1 mm and 1 mrad weigh alike; a column whose pivot falls below
``tol`` times the largest is a combination of the others (or does not move the readings at all)
and is held at its nominal value. Nothing is picked by hand: the same rule serves any arm,
convention and measurement set.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg


@dataclass(frozen=True)
class FixedParameter:
    name: str
    reason: str


@dataclass(frozen=True)
class Identifiability:
    identified: np.ndarray          # indices into the model's parameter vector, in vector order
    fixed: tuple[FixedParameter, ...]
    condition_number: float         # of the scaled Jacobian restricted to the identified set

    @property
    def rank(self) -> int:
        return int(self.identified.size)


def analyse(jacobian: np.ndarray, scale: np.ndarray, names: list[str],
            tol: float = 1e-7) -> Identifiability:
    """Identifiable parameter set of ``jacobian`` (rows, P) whose columns are in ``names`` order."""
    Js = jacobian * scale
    _, R, perm = scipy.linalg.qr(Js, mode="economic", pivoting=True)
    pivots = np.abs(np.diag(R))
    rank = int((pivots > tol * pivots[0]).sum()) if pivots.size and pivots[0] > 0 else 0
    keep = np.sort(perm[:rank])
    basis = Js[:, keep]
    dependent = np.sort(perm[rank:])
    coefs = np.linalg.lstsq(basis, Js[:, dependent], rcond=None)[0] if dependent.size else None
    fixed = []
    for c, j in enumerate(dependent):
        if np.linalg.norm(Js[:, j]) <= tol * pivots[0]:
            fixed.append(FixedParameter(names[j], "does not move the readings used"))
            continue
        assert coefs is not None
        coef = coefs[:, c]
        top = np.argsort(-np.abs(coef))[:3]
        terms = " ".join(f"{coef[t]:+.3g}·{names[keep[t]]}" for t in top if abs(coef[t]) > 1e-3)
        fixed.append(FixedParameter(names[j], f"linearly dependent: ≈ {terms} (scaled units)"))
    sv = np.linalg.svd(basis, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv.size and sv[-1] > 0 else float("inf")
    return Identifiability(keep, tuple(fixed), cond)
