"""Campaign plans: which configurations to measure, and what the cell knows before it starts.

A plan file (YAML, mm / deg; the full reference is docs/plans.md)::

    format: kincell.plan/1
    name: IRB 2600, 100 configurations
    robot: robots/irb2600.yaml      # robot model file, relative to the plan
    base_guess: {matrix: [...]}     # tracker <- robot base, the cell layout as installed (a guess)
    smrs: {normals: [[0, 0, 1], ...], acceptance_deg: 30}   # flange frame
    search: {radius_mm: 10, max_radius_mm: 50}
    dwell_s: 10
    retries: {attempts: 4, widen: 2.0}
    configurations:
      - {id: 1, joints: [0, 10, -20, 0, 45, 0]}
    holdout: [7, 19]                # configuration ids kept out of the fit, for validation

Validated with pydantic v2 (as the cell config is): typed frozen models, strict scalars (a quoted
"10" is not a number, ``true`` is not 1), NaN and infinities refused, unknown keys refused. Each
error's pydantic location is mapped onto the YAML line index, so every error reads
``file:line: field: message`` (solver.errors.InputError; the CLI exits 2). What a schema cannot
say is checked against the robot model afterwards: unique ids, joint counts and limits, holdout
ids, a rigid layout guess, values in the wrong unit, and that every SMR faces the tracker at
every configuration. All of it happens in ``load_plan``, before a campaign directory exists and
long before the robot moves.
"""
from __future__ import annotations

import difflib
import hashlib
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import (BaseModel, ConfigDict, Field, StrictFloat, StrictInt, StrictStr, ValidationError,
                      field_validator)

from solver.errors import InputError
from solver.kinematics import smr_view_angles
from solver.model import RobotModel
from solver.robotfile import load_robot, robot_to_dict
from solver.yamlio import LocatedYaml, load_located

PLAN_FORMAT = "kincell.plan/1"
DOCUMENT = "document"           # the field named by errors about the file as a whole

# Unit heuristics and tolerances; docs/plans.md gives the reasoning behind each number.
RADIANS_BOUND = 2 * math.pi + 0.01      # |q| at most a turn (plus rounding) in radians
RADIANS_MIN_RANGE_DEG = 90.0            # ... on a robot with a joint ranging over far more than 2*pi deg
RADIANS_MIN_SPREAD = 0.1                # ... and configurations that really differ (0.1 rad = 5.7 deg)
RADIANS_LIMIT_SLACK_DEG = 0.5           # read as radians, the plan must fit the limits (rounding slack)
METRES_MIN_MM = 10.0                    # tracker closer than this to the base origin: metres, not mm
METRES_REACH_FRACTION = 0.05            # ... or closer than 5 % of the arm's reach (inside its base)
MIN_SEARCH_RADIUS_MM = 1.0              # below a tracker beam's width: metres, not mm
MAX_DWELL_S = 600.0                     # ten minutes per configuration: milliseconds, not seconds
MIN_ACCEPTANCE_DEG = math.pi / 2        # no SMR accepts less than 1.6 deg: radians, not degrees
RIGID_TOLERANCE = 1e-4                  # |R^T R - I|: 6-decimal (and 4-decimal) matrices pass
VISIBILITY_TOLERANCE_DEG = 0.01         # file rounding (joints to 0.001 deg) near the acceptance edge
LIMIT_TOLERANCE_DEG = 1e-9

Number = StrictFloat                    # an int or a float; not a string, not a bool, finite (config)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Matrix(_Strict):
    """A 4x4 homogeneous transform, rows; translation in mm."""

    matrix: tuple[tuple[Number, Number, Number, Number], ...] = Field(min_length=4, max_length=4)


class SmrSetup(_Strict):
    normals: tuple[tuple[Number, Number, Number], ...] | None = None   # flange frame; default +z for all
    acceptance_deg: Number = Field(30.0, gt=0, le=90)   # half-angle of the SMR's acceptance cone


class SearchSetup(_Strict):
    radius_mm: Number = Field(10.0, gt=0)         # first search radius around the prediction
    max_radius_mm: Number = Field(50.0, gt=0)     # the tracker's widest search


class RetryPolicy(_Strict):
    attempts: StrictInt = Field(4, ge=1, le=20)   # per SMR, the first included
    widen: Number = Field(2.0, ge=1.0)            # search radius factor after a not-found


class Configuration(_Strict):
    id: StrictInt = Field(ge=1)
    joints: tuple[Number, ...] = Field(min_length=1)   # controller readings, deg


class PlanFile(_Strict):
    format: StrictStr
    name: StrictStr = ""
    robot: StrictStr = Field(min_length=1)
    base_guess: Matrix
    smrs: SmrSetup = SmrSetup()
    search: SearchSetup = SearchSetup()
    dwell_s: Number = Field(10.0, ge=0)
    retries: RetryPolicy = RetryPolicy()
    configurations: tuple[Configuration, ...] = Field(min_length=1)
    holdout: tuple[StrictInt, ...] = ()
    estimated_motion_s: Number | None = Field(None, ge=0)   # informational, from the planner
    planner: dict[str, Any] | None = None                     # informational, the planner's report

    @field_validator("format")
    @classmethod
    def _known_format(cls, v: str) -> str:
        if v != PLAN_FORMAT:
            raise ValueError(f"expected {PLAN_FORMAT}")
        return v


# the models behind each mapping of the file, by key path (list indices left out)
_MODELS: dict[tuple[str, ...], type[BaseModel]] = {
    (): PlanFile, ("base_guess",): Matrix, ("smrs",): SmrSetup, ("search",): SearchSetup,
    ("retries",): RetryPolicy, ("configurations",): Configuration,
}
_SHAPES: dict[tuple[str, ...], str] = {
    ("base_guess", "matrix"): "must be 4 rows of 4 numbers (tracker <- robot base, translation in mm)",
    ("smrs", "normals"): "must be a list of [x, y, z] directions, one per SMR (flange frame)",
}
_ROW_SHAPES: dict[tuple[str, ...], str] = {
    ("base_guess", "matrix"): "must be a row of 4 numbers",
    ("smrs", "normals"): "must be a direction [x, y, z] (flange frame)",
}
_HINTS: dict[str, str] = {
    "format": f"the first line of a plan is `format: {PLAN_FORMAT}`",
    "robot": "the robot model file, relative to the plan",
    "base_guess": "the layout guess, {matrix: 4x4 rows, tracker <- robot base, mm}",
    "configurations": "a list of {id, joints (deg)}",
    "id": "a whole number >= 1, unique in the plan",
    "joints": "one value per joint, deg",
}


class Plan:
    """A validated plan with its robot model loaded."""

    def __init__(self, path: Path, spec: PlanFile, robot: RobotModel, text: str) -> None:
        self.path = path
        self.spec = spec
        self.robot = robot
        self.text = text

    @property
    def base_guess(self) -> np.ndarray:
        return np.asarray(self.spec.base_guess.matrix, dtype=float)

    @property
    def ids(self) -> list[int]:
        return [c.id for c in self.spec.configurations]

    def joints_deg(self) -> np.ndarray:
        return np.asarray([c.joints for c in self.spec.configurations], dtype=float)

    def smr_normals(self) -> np.ndarray:
        return _normals(self.spec, self.robot)

    def fingerprint(self) -> str:
        """Identity of what the plan asks for, robot model included (resume refuses a plan whose
        fingerprint changed). Comments and formatting do not count; values do. The planner's
        report (``planner:``) is informational and does not count either."""
        content = {"plan": self.spec.model_dump(exclude={"robot", "planner"}), "robot": robot_to_dict(self.robot)}
        return hashlib.sha256(json.dumps(content, sort_keys=True).encode("utf-8")).hexdigest()[:16]


def load_plan(path: str | Path) -> Plan:
    """Read and validate the plan at ``path`` and the robot model it names. Any problem raises
    InputError naming the file, the line and the field."""
    path = Path(path)
    text, doc = _load_yaml(path)
    spec = _validate(doc)
    robot = _load_robot(path, doc, spec)
    _check(doc, spec, robot)
    return Plan(path, spec, robot, text)


# ----------------------------------------------------------------------------------- reading

def _load_yaml(path: Path) -> tuple[str, LocatedYaml]:
    """The plan's text and its located YAML; undecodable, empty, malformed and non-mapping files
    are refused here, each with a line and the field ``document`` (or the section it broke in)."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except IsADirectoryError:
        raise InputError(path, "is a directory, not a plan file") from None
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror or exc}") from None
    bad: list[int] = [raw.find(b"\x00")] if b"\x00" in raw else []
    text = ""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        bad.append(exc.start)
    if bad:
        bad_at = min(bad)
        what = "binary content" if b"\x00" in raw else "not UTF-8"
        raise InputError(path, f"not a YAML text file: {what} (byte 0x{raw[bad_at]:02x} at offset {bad_at}); "
                         "a plan is UTF-8 YAML text", line=raw.count(b"\n", 0, bad_at) + 1, field=DOCUMENT)
    text = text.removeprefix("\ufeff")
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as exc:
        raise _syntax_error(path, text, exc) from None
    if node is None:
        raise InputError(path, "empty file; a plan is a mapping with format, robot, base_guess, configurations "
                         "(docs/plans.md)", line=1, field=DOCUMENT)
    _NodeCheck(path).walk(node)
    doc = load_located(path, text)
    if not isinstance(doc.data, dict):
        kind = "list" if isinstance(doc.data, list) else type(doc.data).__name__
        raise InputError(path, f"a plan must be a mapping (format, robot, base_guess, configurations, ...), "
                         f"not a {kind}", line=doc.line(), field=DOCUMENT)
    return text, doc


def _field(where: tuple[str | int, ...]) -> str:
    """A field name as LocatedYaml.error writes it (list items count from 1)."""
    return ".".join(str(w + 1) if isinstance(w, int) else str(w) for w in where) if where else DOCUMENT


_PLAIN_TAGS = frozenset({"tag:yaml.org,2002:map", "tag:yaml.org,2002:seq"})


MAX_NODES = 200_000          # aliases can multiply a small file ("billion laughs"); a plan has ~1000


class _NodeCheck:
    """Refuse what the YAML parser lets through: duplicate keys (the last would silently win),
    keys that are not names (strings), tags that safe loading cannot construct, and aliases that
    contain themselves or multiply the document beyond any plan's size."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.constructor = yaml.constructor.SafeConstructor()
        self.open: set[int] = set()          # collections being walked (an alias back into one recurses)
        self.count = 0
        self.top: tuple[str, int] = (DOCUMENT, 1)   # the top-level key being walked, and its line

    def fail(self, message: str, line: int, where: tuple[str | int, ...]) -> InputError:
        return InputError(self.path, message, line=line, field=_field(where))

    def walk(self, node: yaml.Node, where: tuple[str | int, ...] = ()) -> None:
        line = node.start_mark.line + 1
        self.count += 1
        if self.count > MAX_NODES:           # at the top-level key: an expanded alias has no line of its own
            raise InputError(self.path, f"more than {MAX_NODES} values once aliases are expanded; not a plan",
                             line=self.top[1], field=self.top[0])
        if id(node) in self.open:
            raise self.fail("an alias that contains itself", line, where)
        if isinstance(node, yaml.ScalarNode):
            self.construct(node, where)
            return
        if node.tag not in _PLAIN_TAGS:
            raise self.fail(f"unsupported YAML tag {node.tag!r}; a plan holds plain mappings, lists and scalars",
                            line, where)
        self.open.add(id(node))
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, int] = {}
            for key_node, value_node in node.value:
                key_line = key_node.start_mark.line + 1
                if not isinstance(key_node, yaml.ScalarNode):
                    raise self.fail("keys must be plain names", key_line, where)
                key = self.construct(key_node, where)
                if not isinstance(key, str):
                    raise self.fail(f"keys must be names, got {key!r}", key_line, where)
                if key in seen:
                    raise self.fail(f"duplicate key {key!r} (also on line {seen[key]}); the second would silently "
                                    "replace the first", key_line, where + (key,))
                seen[key] = key_line
                if not where:
                    self.top = (str(key), key_line)
                self.walk(value_node, where + (key,))
        else:
            for i, item in enumerate(node.value):
                self.walk(item, where + (i,))
        self.open.discard(id(node))

    def construct(self, node: yaml.Node, where: tuple[str | int, ...]) -> Any:
        try:
            return self.constructor.construct_object(node, deep=True)
        except yaml.YAMLError as exc:
            problem = getattr(exc, "problem", None) or str(exc)
            if isinstance(exc, yaml.constructor.ConstructorError) and \
                    node.tag not in yaml.SafeLoader.yaml_constructors:
                problem = f"unsupported YAML tag {node.tag!r}; a plan holds plain mappings, lists and scalars"
            raise self.fail(problem, node.start_mark.line + 1, where) from None


def _syntax_error(path: Path, text: str, exc: yaml.YAMLError) -> InputError:
    mark = getattr(exc, "problem_mark", None)
    context_mark = getattr(exc, "context_mark", None)
    problem = getattr(exc, "problem", None) or str(exc)
    context = getattr(exc, "context", None)
    line = None if mark is None else mark.line + 1
    if context and context_mark is not None:
        problem = f"{problem} ({context} that began on line {context_mark.line + 1})"
    # the field: for a broken flow collection ({...}, [...]) the top-level section it began in;
    # otherwise the key written on the offending line, or the section that line is in
    if context_mark is not None and "flow" in (context or ""):
        field = _section(text, context_mark.line + 1)
    elif mark is not None:
        field = _key_on(text, mark.line + 1) or _section(text, mark.line + 1)
    else:
        field = DOCUMENT
    return InputError(path, f"not valid YAML: {problem}", line=line or 1, field=field)


_TOP_KEY = re.compile(r"""^(?:"([^"]+)"|'([^']+)'|([^\s#'"\-{}\[\]?:][^:#]*?))\s*:(?:\s|$)""")


def _key_on(text: str, line: int) -> str | None:
    """The key written on ``line`` (1-based), whatever its indentation, or None."""
    rows = text.splitlines()
    if not 1 <= line <= len(rows):
        return None
    m = _TOP_KEY.match(rows[line - 1].lstrip(" \t-").lstrip())
    return next(g for g in m.groups() if g) if m else None


def _section(text: str, line: int) -> str:
    """The last top-level key at or above ``line`` (1-based), or ``document``."""
    for row in reversed(text.splitlines()[:line]):
        m = _TOP_KEY.match(row)
        if m:
            return next(g for g in m.groups() if g)
    return DOCUMENT


# -------------------------------------------------------------------------------- the schema

def _validate(doc: LocatedYaml) -> PlanFile:
    data = doc.data
    fmt = data.get("format")
    if "format" not in data and {"convention", "joints"} <= set(data):
        raise _error(doc, f"missing; this looks like a robot model file, not a plan ({_HINTS['format']})",
                     "format")
    if "format" in data and isinstance(fmt, str) and fmt != PLAN_FORMAT:
        raise _error(doc, f"unknown format {fmt!r}; expected {PLAN_FORMAT}"
                     + (" (this file is not a plan)" if not fmt.startswith("kincell.plan/") else
                        " (written by a newer kincell?)"), "format")
    try:
        return PlanFile.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
    # an error inside a list also fails the list's length check: report the inner one
    locs = [tuple(e["loc"]) for e in errors]
    errors = [e for e, loc in zip(errors, locs)
              if not any(len(other) > len(loc) and other[:len(loc)] == loc for other in locs)]
    described = [_describe(doc, e) for e in errors]
    # the first problem in the file, as a compiler reports it; the count says there are others
    order = sorted(range(len(described)), key=lambda i: doc.line(*described[i][1]) or 0)
    message, where = described[order[0]]
    if len(described) > 1:
        message += f" (and {len(described) - 1} more problem{'s' if len(described) > 2 else ''})"
    raise _error(doc, message, *where)


def _error(doc: LocatedYaml, message: str, *where: str | int) -> InputError:
    if not where:
        return InputError(doc.path, message, line=doc.line(), field=DOCUMENT)
    return doc.error(message, *where)


def _describe(doc: LocatedYaml, error: dict) -> tuple[str, tuple[str | int, ...]]:
    """A person's message for one pydantic error, and the location to report it at."""
    kind, loc, value = error["type"], tuple(error["loc"]), error.get("input")
    keys = tuple(w for w in loc if isinstance(w, str))
    got = _got(value)
    for prefix, shape in _SHAPES.items():
        if keys[:2] == prefix and kind in ("missing", "too_short", "too_long", "tuple_type"):
            row = loc[:3] if len(loc) >= 3 else loc
            if len(loc) >= 3 and isinstance(loc[2], int):
                row_value = _at(doc.data, row)
                return f"{_ROW_SHAPES[prefix]}, got {_got(row_value)}", row
            return f"{shape}, got {_got(_at(doc.data, prefix))}", prefix
    if kind == "extra_forbidden":
        model = _MODELS.get(keys[:-1])
        allowed = list(model.model_fields) if model else []
        near = difflib.get_close_matches(str(loc[-1]), allowed, n=1)
        hint = f" (did you mean {near[0]}?)" if near else ""
        return f"unknown key{hint}; expected one of {', '.join(allowed)}", loc
    if kind == "missing":
        hint = _HINTS.get(str(loc[-1]))
        return "missing" + (f"; required: {hint}" if hint else "; required"), loc
    if kind == "float_type":
        quoted = " (quoted: numbers are written without quotes)" if isinstance(value, str) else ""
        return f"must be a number, got {got}{quoted}", loc
    if kind == "int_type":
        return f"must be a whole number, got {got}", loc
    if kind == "string_type":
        return f"must be a string, got {got}", loc
    if kind == "finite_number":
        return f"must be a finite number, got {got}", loc
    if kind in ("model_type", "model_attributes_type", "dict_type"):
        model = _MODELS.get(keys)
        fields = f" with keys {', '.join(model.model_fields)}" if model else ""
        return f"must be a mapping{fields}, got {got}", loc
    if kind == "tuple_type":
        return f"must be a list, got {got}", loc
    if kind == "too_short" and keys == ("configurations",):
        return "must list at least one configuration", loc
    if kind in ("too_short", "too_long"):
        ctx = error.get("ctx", {})
        bound = ctx.get("min_length") if kind == "too_short" else ctx.get("max_length")
        return f"has {ctx.get('actual_length')} items; expected {'at least' if kind == 'too_short' else 'at most'} " \
               f"{bound}", loc
    message = str(error["msg"]).replace("Input should be", "must be", 1).replace("Value error, ", "")
    return f"{message}, got {got}", loc


def _at(data: Any, where: tuple[str | int, ...]) -> Any:
    for w in where:
        try:
            data = data[w]
        except (KeyError, IndexError, TypeError):
            return None
    return data


def _got(value: Any) -> str:
    if isinstance(value, (dict, list, tuple)):
        text = json.dumps(value, default=str)
        return text if len(text) <= 60 else f"a {'mapping' if isinstance(value, dict) else 'list'} " \
                                             f"of {len(value)} items"
    return repr(value)


def _load_robot(path: Path, doc: LocatedYaml, spec: PlanFile) -> RobotModel:
    robot_path = (path.parent / spec.robot).resolve()
    if not robot_path.exists():
        raise doc.error(f"robot model {robot_path} does not exist", "robot")
    if not robot_path.is_file():
        raise doc.error(f"robot model {robot_path} is not a file", "robot")
    try:
        return load_robot(robot_path)
    except InputError as err:
        # the robot file's own error, at its own line; say which plan asked for it
        raise InputError(err.path, f"{err.message} (the robot model named by {path}:{doc.line('robot')})",
                         line=err.line or 1, field=err.field or DOCUMENT) from None


# ------------------------------------------------------------------------ against the robot

def _normals(spec: PlanFile, robot: RobotModel) -> np.ndarray:
    if spec.smrs.normals is None:
        return np.tile([0.0, 0.0, 1.0], (robot.n_smrs, 1))
    n = np.asarray(spec.smrs.normals, dtype=float)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def arm_reach_mm(robot: RobotModel) -> float:
    """An upper bound of how far an SMR can get from the base origin: every link stretched out."""
    return float(np.hypot(robot.a, robot.d).sum() + np.linalg.norm(robot.smrs, axis=1).max())


def radians_suspect(joints: np.ndarray, lower_deg: np.ndarray, upper_deg: np.ndarray) -> tuple[int, int] | None:
    """(configuration, joint) of the first value in a plan of joint values (N, n) that reads like
    radians, or None. All of these must hold (docs/plans.md): more than one configuration and
    they differ by at least 0.1 in some joint; every |value| within 2*pi; the robot has a joint
    ranging over at least 90 deg; most non-zero values are not whole numbers (hand-written degree
    plans are); and read as radians every value fits its joint's limits."""
    q = np.asarray(joints, dtype=float)
    if q.shape[0] < 2 or np.abs(q).max() > RADIANS_BOUND or np.ptp(q, axis=0).max() < RADIANS_MIN_SPREAD:
        return None
    if not ((upper_deg - lower_deg) >= RADIANS_MIN_RANGE_DEG).any():
        return None
    fractional = np.abs(q - np.round(q)) > 1e-9
    if 2 * int(fractional.sum()) <= int(np.count_nonzero(q)):
        return None
    as_deg = np.degrees(q)
    if ((as_deg < lower_deg - RADIANS_LIMIT_SLACK_DEG) | (as_deg > upper_deg + RADIANS_LIMIT_SLACK_DEG)).any():
        return None
    i, j = np.argwhere(fractional)[0]
    return int(i), int(j)


def _check(doc: LocatedYaml, spec: PlanFile, robot: RobotModel) -> None:
    """What the schema cannot say, in this order: configuration ids, joint counts, limits and
    units; holdout ids; SMR normals and acceptance; search radii and dwell; the layout guess; and
    that every SMR faces the tracker at every configuration."""
    configs = spec.configurations
    n = robot.n_joints
    lower, upper = np.degrees(robot.limits[:, 0]), np.degrees(robot.limits[:, 1])
    seen: dict[int, int] = {}
    for i, c in enumerate(configs):
        if c.id in seen:
            raise doc.error(f"duplicate configuration id {c.id} (also item {seen[c.id] + 1}, line "
                            f"{doc.line('configurations', seen[c.id], 'id')})", "configurations", i, "id")
        seen[c.id] = i
    for i, c in enumerate(configs):
        if len(c.joints) != n:
            raise doc.error(f"configuration {c.id}: {len(c.joints)} joint values for the {n}-joint {robot.name}",
                            "configurations", i, "joints")
    for i, c in enumerate(configs):
        for j, v in enumerate(c.joints):
            if not lower[j] - LIMIT_TOLERANCE_DEG <= v <= upper[j] + LIMIT_TOLERANCE_DEG:
                raise doc.error(f"configuration {c.id}: {v:g} deg is outside joint {j + 1}'s limits "
                                f"[{lower[j]:g}, {upper[j]:g}] deg", "configurations", i, "joints", j)
    q = np.asarray([c.joints for c in configs], dtype=float)
    suspect = radians_suspect(q, lower, upper)
    if suspect is not None:
        i, j = suspect
        wide = j if upper[j] - lower[j] >= RADIANS_MIN_RANGE_DEG else int(np.argmax(upper - lower))
        raise doc.error(f"configuration {configs[i].id}: {q[i, j]:g} looks like radians ({math.degrees(q[i, j]):.1f} "
                        f"deg): every joint value of the {len(configs)} configurations is within +-2*pi, while "
                        f"joint {wide + 1} ranges over {upper[wide] - lower[wide]:g} deg; plan files are in degrees",
                        "configurations", i, "joints", j)

    held: dict[int, int] = {}
    for i, h in enumerate(spec.holdout):
        if h in held:
            raise doc.error(f"holdout id {h} is listed twice (also item {held[h] + 1})", "holdout", i)
        held[h] = i
        if h not in seen:
            raise doc.error(f"holdout id {h} is not a configuration id", "holdout", i)
    if len(held) == len(configs):
        raise doc.error(f"holds out all {len(configs)} configurations; none would be left to fit", "holdout")

    if spec.smrs.normals is not None:
        if len(spec.smrs.normals) != robot.n_smrs:
            raise doc.error(f"{len(spec.smrs.normals)} normals for the {robot.n_smrs} SMRs of {robot.name}",
                            "smrs", "normals")
        for k, v in enumerate(spec.smrs.normals):
            if float(np.linalg.norm(v)) < 1e-9:
                raise doc.error(f"SMR {k + 1}'s normal has zero length; it is the direction the SMR faces "
                                "(flange frame)", "smrs", "normals", k)
    acceptance = spec.smrs.acceptance_deg
    if acceptance <= MIN_ACCEPTANCE_DEG:
        raise doc.error(f"{acceptance:g} deg looks like radians ({math.degrees(acceptance):.0f} deg); SMRs accept "
                        "20 to 60 deg, and this angle is in degrees", "smrs", "acceptance_deg")

    search = spec.search
    for key in ("radius_mm", "max_radius_mm"):
        value = getattr(search, key)
        if value < MIN_SEARCH_RADIUS_MM:
            raise doc.error(f"{value:g} mm looks like metres ({value * 1000:g} mm?); a search radius below "
                            f"{MIN_SEARCH_RADIUS_MM:g} mm is narrower than the tracker's beam", "search", key)
    if search.max_radius_mm < search.radius_mm:
        raise doc.error(f"{search.max_radius_mm:g} mm is below the first search radius radius_mm "
                        f"{search.radius_mm:g} mm", "search", "max_radius_mm")
    if spec.dwell_s > MAX_DWELL_S:
        hours = spec.dwell_s * len(configs) / 3600
        raise doc.error(f"{spec.dwell_s:g} s per configuration ({hours:.1f} h of dwell for {len(configs)} "
                        f"configurations) looks like milliseconds; dwell is in seconds (at most {MAX_DWELL_S:g})",
                        "dwell_s")

    B = np.asarray(spec.base_guess.matrix, dtype=float)
    R = B[:3, :3]
    if np.abs(B[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise doc.error(f"the last row must be [0, 0, 0, 1], got {_got(list(spec.base_guess.matrix[3]))}",
                        "base_guess", "matrix", 3)
    off = float(np.abs(R.T @ R - np.eye(3)).max())
    if off > RIGID_TOLERANCE:
        raise doc.error(f"is not a rigid transform: the rotation part is not orthonormal (|R^T R - I| = {off:.2g}, "
                        f"more than {RIGID_TOLERANCE:g}); no scale or shear, translation in mm",
                        "base_guess", "matrix")
    if np.linalg.det(R) < 0:
        raise doc.error("is not a rigid transform: the rotation part is a reflection (det -1)",
                        "base_guess", "matrix")
    distance = float(np.linalg.norm(B[:3, 3]))
    reach = arm_reach_mm(robot)
    near = max(METRES_MIN_MM, METRES_REACH_FRACTION * reach)
    if distance < near:
        raise doc.error(f"the translation puts the tracker {distance:.4g} mm from the robot's base origin, inside "
                        f"the robot (reach {reach:.0f} mm); it looks like metres ({distance * 1000:.0f} mm?): "
                        "translations are in mm", "base_guess", "matrix")

    # every SMR must face the tracker within its acceptance at every configuration (layout guess)
    normals = _normals(spec, robot)
    angles = np.degrees(smr_view_angles(robot.with_base(B), np.radians(q), normals))
    blind = angles > acceptance + VISIBILITY_TOLERANCE_DEG
    if blind.any():
        i, k = (int(v) for v in np.argwhere(blind)[0])
        n_blind = int(blind.any(axis=1).sum())
        raise doc.error(f"configuration {configs[i].id}: SMR {k + 1} faces {angles[i, k]:.1f} deg away from the "
                        f"tracker, beyond its acceptance of {acceptance:g} deg (under the layout guess base_guess and "
                        f"smrs.normals); {n_blind} of {len(configs)} configurations {'has' if n_blind == 1 else 'have'} an "
                        "SMR out of view",
                        "configurations", i, "joints")
