"""The names the command line offers as choices, with no dependency: ``cell --help`` and
``cell ctl`` build their parsers from these without importing numpy, scipy or the solver.

Each name is defined here once; the modules that implement them import the names from here
(``solver.calibrate``: methods and models, ``solver.robust``: losses, ``solver.qp``: QP solvers).
"""
from __future__ import annotations

METHODS: tuple[str, ...] = ("sum", "single-1", "single-2", "single-3", "pose", "minimax")
MODELS: tuple[str, ...] = ("geometric", "compliance")
# The smooth residual (``solver.residual``) is one more part, added to a physical model with "+".
RESIDUAL = "residual"
# ``--model auto``: k-fold cross-validation (``solver.selection``) picks one of these, simplest
# first (the order the one-standard-error rule prefers). Data, so further parts join the list.
AUTO = "auto"
AUTO_CANDIDATES: tuple[str, ...] = ("geometric", "compliance", "geometric+residual", "compliance+residual")
MODEL_CHOICES: tuple[str, ...] = (*MODELS, *(f"{m}+{RESIDUAL}" for m in MODELS), AUTO)


def split_model(name: str) -> tuple[str, bool]:
    """``name`` as its physical model and whether it adds the residual: ``compliance+residual`` ->
    (``compliance``, True). The smallest parser for the combinations this module offers."""
    physical, plus, rest = name.partition("+")
    if physical not in MODELS or (plus and rest != RESIDUAL):
        raise ValueError(f"unknown model {name!r}; expected one of {', '.join(MODEL_CHOICES)}")
    return physical, bool(plus)
LOSSES: tuple[str, ...] = ("outlier", "linear", "huber", "cauchy")
# The default: least squares, but readings far outside the robust spread (mis-locks) are
# down-weighted and listed; ``linear`` is plain least squares (``solver.robust``).
DEFAULT_LOSS = "outlier"
QP_SOLVER_NAMES: tuple[str, ...] = ("osqp", "primal-dual")
