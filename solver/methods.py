"""The names the command line offers as choices, with no dependency: ``cell --help`` and
``cell ctl`` build their parsers from these without importing numpy, scipy or the solver.

Each name is defined here once; the modules that implement them import the names from here
(``solver.calibrate``: methods and models, ``solver.robust``: losses, ``solver.qp``: QP solvers).
"""
from __future__ import annotations

METHODS: tuple[str, ...] = ("sum", "single-1", "single-2", "single-3", "pose", "minimax")
# A model is ``geometric`` (the kinematic parameters, always included) plus any combination of
# these parts, joined by "+": ``compliance``, ``periodic+backlash``, ``compliance+residual`` ...
# The physical parts (``solver.joint_errors``) come first; the smooth residual
# (``solver.residual``) is fitted last, on what they leave.
PHYSICAL_PARTS: tuple[str, ...] = ("compliance", "periodic", "backlash")
# ``periodic1``: the periodic term with its first harmonic only (``periodic`` has the first and
# second); one model holds one of the two.
PERIODIC1 = "periodic1"
RESIDUAL = "residual"
MODEL_PARTS: tuple[str, ...] = ("compliance", PERIODIC1, "periodic", "backlash", RESIDUAL)
GEOMETRIC = "geometric"
# The single-word choices (what ``--help`` lists); ``parse_model`` accepts every combination.
MODELS: tuple[str, ...] = (GEOMETRIC, *MODEL_PARTS)
# ``--model auto``: k-fold cross-validation (``solver.selection``) picks one of these, simplest
# first (the order the one-standard-error rule prefers): the physical combinations, then the
# residual on those a real arm needs. Data, so further parts join the list. The combinations
# are those of gear- and cable-driven arms: compliance, periodic errors (the first harmonic
# alone, or with the second) and backlash, each alone and together; on a robot file with a
# ``transmission`` every term acts on the motors (``solver.joint_errors.error_side``), so the
# same names are the motor-space models there.
AUTO = "auto"
AUTO_CANDIDATES: tuple[str, ...] = (
    "geometric", "backlash", "periodic1", "compliance", "periodic", "periodic1+backlash", "periodic+backlash",
    "compliance+periodic1", "compliance+periodic", "compliance+periodic1+backlash", "compliance+periodic+backlash",
    "geometric+residual", "backlash+residual", "periodic1+residual", "compliance+residual", "periodic+residual",
    "compliance+periodic1+residual", "compliance+periodic+residual", "compliance+periodic1+backlash+residual",
    "compliance+periodic+backlash+residual")
# The named choices (tools list and test every one): each candidate, then auto.
MODEL_CHOICES: tuple[str, ...] = (*AUTO_CANDIDATES, AUTO)
LOSSES: tuple[str, ...] = ("outlier", "linear", "huber", "cauchy")
# The default: least squares, but readings far outside the robust spread (mis-locks) are
# down-weighted and listed; ``linear`` is plain least squares (``solver.robust``).
DEFAULT_LOSS = "outlier"
# The defaults of every front end (``cell run``, ``cell solve`` on readings, plans): one owner, so
# a campaign run and a re-solve of its readings cannot differ by default (a campaign's own
# options, stored in its run.yaml, are what re-solving it uses: ``cell.reporting``).
DEFAULT_METHOD = "minimax"
DEFAULT_MODEL = "geometric"
QP_SOLVER_NAMES: tuple[str, ...] = ("osqp", "primal-dual")


def parse_model(text: str) -> tuple[str, ...]:
    """The parts (``MODEL_PARTS`` order, no repeats) of a model combination such as
    ``compliance+periodic``; ``geometric`` alone or as a part adds nothing. ValueError naming the
    bad part for anything else, so the CLI, plans and ``calibrate()`` refuse the same things."""
    if not isinstance(text, str) or not text.strip():
        raise ValueError(f"empty model; expected {GEOMETRIC} or parts of {', '.join(MODEL_PARTS)} joined by '+'")
    words = [w.strip() for w in text.split("+")]
    for w in words:
        if w != GEOMETRIC and w not in MODEL_PARTS:
            raise ValueError(f"unknown model part {w!r} in {text!r}; expected {GEOMETRIC} or "
                             f"{', '.join(MODEL_PARTS)}, joined by '+'")
    repeated = sorted({w for w in words if words.count(w) > 1})
    if repeated:
        raise ValueError(f"model part {repeated[0]!r} is given twice in {text!r}")
    if PERIODIC1 in words and "periodic" in words:
        raise ValueError(f"{text!r} gives the periodic term twice: {PERIODIC1} (first harmonic) or periodic "
                         "(first and second), not both")
    return tuple(p for p in MODEL_PARTS if p in words)


def canonical_model(text: str) -> str:
    """``text`` checked (``parse_model``) and spelt canonically: ``periodic+compliance`` ->
    ``compliance+periodic``, ``geometric+backlash`` -> ``backlash``; ``auto`` stays ``auto``."""
    if isinstance(text, str) and text.strip() == AUTO:
        return AUTO
    return model_name(parse_model(text))


def split_model(text: str) -> tuple[str, bool]:
    """A combination as its physical model and whether it adds the residual:
    ``compliance+residual`` -> (``compliance``, True), ``residual`` -> (``geometric``, True)."""
    parts = parse_model(text)
    return model_name([p for p in parts if p != RESIDUAL]), RESIDUAL in parts


def model_name(parts: tuple[str, ...] | list[str]) -> str:
    """The canonical name of a combination: ``geometric`` or its parts in ``MODEL_PARTS`` order."""
    ordered = [p for p in MODEL_PARTS if p in parts]
    if ordered == [RESIDUAL]:
        return f"{GEOMETRIC}+{RESIDUAL}"      # "residual" alone would read as no physical model
    return "+".join(ordered) if ordered else GEOMETRIC
