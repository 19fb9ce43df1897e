"""One BLAS thread for a block of the solver's work, scipy's LAPACK included where it is used.

The solver's matrices are small (readings x ~40, kernels <= 1,000 square): threaded BLAS only
adds wake-up latency (10x slower QR and lstsq on two cores; 2-3x for the residual's
hyperparameter fit). threadpoolctl limits the BLAS libraries loaded when the limit is set, and
scipy's is its own (scipy.libs), loaded by the first ``import scipy.linalg``: so a block that
uses scipy loads it first, or the first fit in a process (``cell solve``'s only one) ran on
every core. A block that does not (the sum fit of a physical model) leaves scipy unloaded: its
import costs a 100-pose ``cell solve --method sum`` more than everything else it does
(docs/solver.md, "What a command imports").
"""
from __future__ import annotations

from threadpoolctl import threadpool_limits


def one_blas_thread(*, uses_scipy: bool) -> threadpool_limits:
    """A context in which every loaded BLAS runs one thread; ``uses_scipy``: the block uses scipy's
    LAPACK, loaded now so that the limit covers it."""
    if uses_scipy:
        import scipy.linalg  # noqa: F401
    return threadpool_limits(limits=1, user_api="blas")
