"""What every file schema shares: strict scalar types, vectors and the rigid transform, and the
one translation of pydantic's validation errors into ``file:line:column: field: message``.

Schemas are pydantic v2 models deriving from ``StrictModel`` (frozen, unknown keys refused). The
scalars are strict while containers are not: a YAML list reads as a tuple, but ``"10"`` is not a
number, ``true`` is neither a number nor an integer, ``3.0`` is not an integer, and ``.nan`` and
``.inf`` are refused wherever ``Finite`` (or a type built on it) is used. An int is fine where a
number is meant.

Messages are written once, here, from the error kind; a schema can improve them with
``Field(description=...)`` (the hint given when the key is missing) and a ``Shape`` marker on a
list field (what to say when the list or one of its items has the wrong length or type). A check
that concerns a part of the value (the last row of a matrix, the ``limits`` of a joint) raises
``located(message, *where)`` to be reported at that part.
"""
from __future__ import annotations

import difflib
import json
import math
import types
import typing
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Any, TypeVar

from annotated_types import Ge, Gt, Le, Len
from pydantic import (AfterValidator, AllowInfNan, BaseModel, BeforeValidator, ConfigDict, Strict, StrictBool,
                      StrictInt, StrictStr, ValidationError)
from pydantic.fields import FieldInfo
from pydantic_core import ErrorDetails, PydanticCustomError

from solver.errors import InputError
from solver.yamlio import LocatedYaml, Where

if TYPE_CHECKING:                 # numpy only where a matrix is checked: `cell ctl` loads this module
    import numpy as np

M = TypeVar("M", bound=BaseModel)

RIGID_TOLERANCE = 1e-4       # |R^T R - I| and the last row: 6-decimal (and 4-decimal) matrices pass
ZERO_LENGTH = 1e-9           # a direction shorter than this has none


class StrictModel(BaseModel):
    """Base of every file schema: typed, frozen, unknown keys refused, no NaN or infinity."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


@dataclass(frozen=True)
class Shape:
    """How to tell a person that a list has the wrong shape: ``whole`` for the list (its length,
    or not a list at all), ``item`` for one of its items (``must be a row of 4 numbers``)."""

    whole: str
    item: str | None = None


def located(message: str, *where: str | int) -> PydanticCustomError:
    """An error for a validator to raise about a part of its value (``where`` below the
    validated location): ``raise located("min 75 must be below max -180", "limits")``."""
    return PydanticCustomError("located", "{message}", {"message": message, "at": tuple(where)})


# ------------------------------------------------------------------------------ scalars

Finite = Annotated[float, Strict(), AllowInfNan(False)]     # a number: int or float, not bool/str/nan/inf
NonNegative = Annotated[Finite, Ge(0)]
Positive = Annotated[Finite, Gt(0)]
Fraction = Annotated[Finite, Ge(0), Le(1)]                   # a rate or probability
Int = StrictInt                                              # a whole number; not a bool, not 3.0
Text = StrictStr
Flag = StrictBool                                            # true / false only


# ------------------------------------------------------------------------------ vectors

Vec3 = tuple[Finite, Finite, Finite]


def _nonzero(v: tuple[float, float, float]) -> tuple[float, float, float]:
    if math.hypot(*v) < ZERO_LENGTH:
        raise ValueError("has zero length; it is a direction (flange frame)")
    return v


Direction = Annotated[Vec3, AfterValidator(_nonzero)]        # normalised by whoever uses it


def _listed(value: Any) -> Any:
    return (value,) if isinstance(value, (int, float)) and not isinstance(value, bool) else value


# One number for every joint, or one per joint: read as a tuple (the count is checked where the
# joint count is known, ``drivers.motion.per_joint``).
_PER_JOINT_SHAPE = Shape("must be a number, or a list of one number per joint")
PerJoint = Annotated[tuple[Positive, ...], BeforeValidator(_listed), Len(1), _PER_JOINT_SHAPE]
PerJointNonNegative = Annotated[tuple[NonNegative, ...], BeforeValidator(_listed), Len(1), _PER_JOINT_SHAPE]


# ---------------------------------------------------------------------- rigid transforms

Row4 = tuple[Finite, Finite, Finite, Finite]


def check_rigid(matrix: np.ndarray | tuple[tuple[float, ...], ...]) -> tuple[str, int | None] | None:
    """Why the 4x4 ``matrix`` is not a rigid transform, with the row to blame (None: the matrix
    as a whole), or None if it is one: last row [0, 0, 0, 1], rotation orthonormal, no
    reflection, all to RIGID_TOLERANCE."""
    import numpy as np
    m = np.asarray(matrix, dtype=float)
    if np.abs(m[3] - [0.0, 0.0, 0.0, 1.0]).max() > RIGID_TOLERANCE:
        return f"the last row must be [0, 0, 0, 1], got {_got([float(v) for v in m[3]])}", 3
    R = m[:3, :3]
    off = float(np.abs(R.T @ R - np.eye(3)).max())
    if off > RIGID_TOLERANCE:
        return (f"is not a rigid transform: the rotation part is not orthonormal (|R^T R - I| = {off:.2g}, more "
                f"than {RIGID_TOLERANCE:g}); no scale or shear, translation in mm", None)
    if np.linalg.det(R) < 0:
        return "is not a rigid transform: the rotation part is a reflection (det -1)", None
    return None


def _rigid(rows: tuple[tuple[float, ...], ...]) -> tuple[tuple[float, ...], ...]:
    problem = check_rigid(rows)
    if problem is not None:
        message, row = problem
        raise located(message, *(() if row is None else (row,)))
    return rows


RigidMatrix = Annotated[tuple[Row4, ...], Len(4, 4), AfterValidator(_rigid),
                        Shape("must be 4 rows of 4 numbers (a rigid transform, translation in mm)",
                              item="must be a row of 4 numbers")]


class Transform(StrictModel):
    """``{matrix: 4 rows of 4}``: a rigid transform, translation in mm."""

    matrix: RigidMatrix

    def array(self) -> np.ndarray:
        import numpy as np
        return np.asarray(self.matrix, dtype=float)


# ------------------------------------------------------------------------- validation

def validate(doc: LocatedYaml, model: type[M], context: dict[str, Any] | None = None) -> M:
    """``doc.data`` validated by ``model``. Failing, the first problem in file order becomes an
    InputError at its line, column and field, with a count of the others."""
    try:
        return model.model_validate(doc.data, context=context)
    except ValidationError as exc:
        raise validation_error(doc, model, exc) from None


def validation_error(doc: LocatedYaml, model: type[BaseModel], exc: ValidationError) -> InputError:
    """The InputError for pydantic's ``exc`` about ``doc`` validated by ``model``."""
    errors = exc.errors()
    # an error inside a list also fails the list's length check: report the inner one
    locs = [tuple(e["loc"]) for e in errors]
    errors = [e for e, loc in zip(errors, locs)
              if not any(len(other) > len(loc) and other[:len(loc)] == loc for other in locs)]
    described = [_describe(doc, model, e) for e in errors]
    first = min(range(len(described)), key=lambda i: doc.position(*described[i][1]) or (0, 0))
    message, where = described[first]
    if len(described) > 1:
        message += f" (and {len(described) - 1} more problem{'s' if len(described) > 2 else ''})"
    return doc.error(message, *where)


_SHAPE_KINDS = frozenset({"missing", "too_short", "too_long", "tuple_type", "list_type"})
_MAPPING_KINDS = frozenset({"model_type", "model_attributes_type", "dict_type"})


def _describe(doc: LocatedYaml, model: type[BaseModel], error: ErrorDetails) -> tuple[str, Where]:
    """A person's message for one pydantic error, and the location to report it at."""
    kind, loc, value = error["type"], tuple(error["loc"]), error.get("input")
    got = _got(value)
    if kind == "located":
        return error["ctx"]["message"], loc + tuple(error["ctx"]["at"])
    trail = _trail(model, loc, doc.data)
    for depth in range(len(trail) - 1, -1, -1):        # the innermost list with a Shape
        shape = trail[depth].shape
        if shape is None or kind not in _SHAPE_KINDS:
            continue
        field = loc[:depth + 1]
        if _at(doc.data, field) is _ABSENT:
            break                                       # the list itself is missing: say so below
        if len(loc) > depth + 1 and isinstance(loc[depth + 1], int) and shape.item:
            if len(loc) == depth + 2 or (len(loc) == depth + 3 and kind == "missing"):
                item = field + (loc[depth + 1],)
                return f"{shape.item}, got {_got(_at(doc.data, item))}", item
            continue
        if len(loc) == depth + 1 or (len(loc) == depth + 2 and kind == "missing"):
            return f"{shape.whole}, got {_got(_at(doc.data, field))}", field
    step = trail[-1] if trail else None
    if kind == "extra_forbidden":
        allowed = list(step.fields) if step is not None and step.fields else []
        near = difflib.get_close_matches(str(loc[-1]), allowed, n=1)
        hint = f" (did you mean {near[0]}?)" if near else ""
        return f"unknown key{hint}; expected one of {', '.join(allowed)}" if allowed else "unknown key", loc
    if kind == "missing" and len(trail) >= 2 and isinstance(loc[-1], int) and trail[-2].inner_length:
        return f"must have {trail[-2].inner_length} items, got {_got(_at(doc.data, loc[:-1]))}", loc[:-1]
    if kind == "missing":
        required = step.description if step is not None else None
        return "missing" + (f"; required: {required}" if required else ""), loc
    if kind == "float_type":
        quoted = " (quoted: numbers are written without quotes)" if isinstance(value, str) and _numeric(value) else ""
        return f"must be a number, got {got}{quoted}", _existing(doc, loc)
    if kind == "int_type":
        return f"must be a whole number, got {got}", _existing(doc, loc)
    if kind == "string_type":
        return f"must be a string, got {got}", loc
    if kind == "bool_type":
        return f"must be true or false, got {got}", loc
    if kind == "finite_number":
        return f"must be a finite number, got {got}", _existing(doc, loc)
    if kind in _MAPPING_KINDS:
        fields = step.inner_fields if step is not None else _fields_of(model, doc.data)
        keys = f" with keys {', '.join(fields)}" if fields else ""
        return f"must be a mapping{keys}, got {got}", loc
    if kind in ("tuple_type", "list_type"):
        return f"must be a list, got {got}", loc
    if kind in ("too_short", "too_long"):
        ctx = error.get("ctx", {})
        bound = ctx.get("min_length") if kind == "too_short" else ctx.get("max_length")
        return (f"has {ctx.get('actual_length')} items; expected "
                f"{'at least' if kind == 'too_short' else 'at most'} {bound}"), loc
    if kind == "value_error":                          # our own validators' messages are complete
        return str(error["msg"]).removeprefix("Value error, "), loc
    message = str(error["msg"])
    for subject in ("Input", "String", "Value", "Tuple", "List", "Dictionary"):
        message = message.replace(f"{subject} should", "must", 1)
    return f"{message}, got {got}", _existing(doc, loc)


def _numeric(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _existing(doc: LocatedYaml, loc: Where) -> Where:
    """``loc`` without a trailing list index the file does not have: a single number given
    for a per-joint list is reported as itself, not as item 1."""
    if loc and isinstance(loc[-1], int) and not isinstance(_at(doc.data, loc[:-1]), list):
        return loc[:-1]
    return loc


_ABSENT = object()


def _at(data: Any, where: Where) -> Any:
    for w in where:
        try:
            data = data[w]
        except (KeyError, IndexError, TypeError):
            return _ABSENT
    return data


def _got(value: Any) -> str:
    if value is _ABSENT:
        return "nothing"
    if isinstance(value, (dict, list, tuple)):
        text = json.dumps(value, default=str)
        return text if len(text) <= 60 else f"a {'mapping' if isinstance(value, dict) else 'list'} " \
                                             f"of {len(value)} items"
    return repr(value)


# -------------------------------------------------------------- walking a schema's types

@dataclass(frozen=True)
class _Step:
    """What the schema says about one element of an error's location."""

    fields: tuple[str, ...] | None       # the keys of the mapping this element is a key of
    description: str | None               # the field's description (its hint)
    shape: Shape | None                   # the field's or list's Shape marker
    inner_fields: tuple[str, ...] | None  # the keys of the mapping the element itself holds
    inner_length: int | None = None       # the length of the fixed-length list the element is


def _trail(model: type[BaseModel], loc: Where, data: Any) -> list[_Step]:
    """One _Step per element of ``loc``, following ``model``'s annotations (Optional, Annotated,
    tuples, lists, dicts, nested models; a model may make its keys depend on the data with a
    ``located_fields(data)`` classmethod, as the cell config's driver sections do)."""
    steps: list[_Step] = []
    current: Any = model
    value = data
    for part in loc:
        base, _ = _unwrap(current)
        description, metadata, nxt = None, [], None
        fields = _fields_of(base, value)
        if fields is not None:
            info = fields.get(part) if isinstance(part, str) else None
            if info is not None:
                description, metadata, nxt = info.description, list(info.metadata), info.annotation
        elif isinstance(part, int):
            nxt = _item_type(base, part)
        elif typing.get_origin(base) is dict:
            nxt = typing.get_args(base)[1] if typing.get_args(base) else None
        value = _at(value, (part,)) if value is not _ABSENT else _ABSENT
        inner, inner_meta = _unwrap(nxt) if nxt is not None else (None, [])
        shape = next((m for m in metadata + inner_meta if isinstance(m, Shape)), None)
        inner_fields = _fields_of(inner, value)
        args = typing.get_args(inner) if typing.get_origin(inner) is tuple else ()
        steps.append(_Step(tuple(fields) if fields is not None else None, description, shape,
                           tuple(inner_fields) if inner_fields is not None else None,
                           len(args) if args and Ellipsis not in args else None))
        current = nxt
        if current is None:
            steps += [_Step(None, None, None, None)] * (len(loc) - len(steps))
            break
    return steps


def _unwrap(tp: Any) -> tuple[Any, list[Any]]:
    """``tp`` without Annotated and Optional, and the Annotated metadata found on the way."""
    metadata: list[Any] = []
    while True:
        origin = typing.get_origin(tp)
        if origin is Annotated:
            metadata += list(tp.__metadata__)
            tp = tp.__origin__
        elif origin in (typing.Union, types.UnionType):
            options = [a for a in typing.get_args(tp) if a is not type(None)]
            if len(options) != 1:
                return tp, metadata
            tp = options[0]
        else:
            return tp, metadata


def _fields_of(tp: Any, value: Any) -> dict[str, FieldInfo] | None:
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        dynamic = getattr(tp, "located_fields", None)
        return dynamic(value) if dynamic is not None else tp.model_fields
    return None


def _item_type(tp: Any, index: int) -> Any:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple and args:
        if len(args) == 2 and args[1] is Ellipsis:
            return args[0]
        return args[index] if index < len(args) else None
    if origin in (list, typing.get_origin(typing.Sequence)) and args:
        return args[0]
    return None
