"""The names the command line offers as choices, with no dependency: ``cell --help`` and
``cell ctl`` build their parsers from these without importing numpy, scipy or the solver.

Each name is defined here once; the modules that implement them import the names from here
(``solver.calibrate``: methods and models, ``solver.robust``: losses, ``solver.qp``: QP solvers).
"""
from __future__ import annotations

METHODS: tuple[str, ...] = ("sum", "single-1", "single-2", "single-3", "pose", "minimax")
MODELS: tuple[str, ...] = ("geometric", "compliance")
LOSSES: tuple[str, ...] = ("outlier", "linear", "huber", "cauchy")
# The default: least squares, but readings far outside the robust spread (mis-locks) are
# down-weighted and listed; ``linear`` is plain least squares (``solver.robust``).
DEFAULT_LOSS = "outlier"
QP_SOLVER_NAMES: tuple[str, ...] = ("osqp", "primal-dual")
