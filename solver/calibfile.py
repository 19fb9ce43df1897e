"""calibration.yaml (docs/design.md, format kincell.calibration/1): its one schema, writer and reader.

Every tool that reads a calibration — ``cell predict``, the report and exports, ``cell
recalibrate``'s baseline, ``cell compensate`` — goes through ``load_calibration`` (everything) or
``load_calibrated_model`` (only the robot, so a hand-wrapped robot file can be scored too).

Units in the file: mm and degrees, as in robot files; ``std`` gives each identified parameter's
1-sigma in its own file unit (``ParameterLayout.units``: mm, degrees for angles including
base.rx/ry/rz, none for compliance coefficients). The ``solver:`` block holds the pipeline's
totals, the condition number and ``lm_iterations``, and, written flat into the same block as they
always were, the robust loss's keys (``loss``, ``downweighted``, ...) and the minimax method's
(``active_set``, ``kkt_residual``, ...); read back they are the typed ``RobustReport`` and
``MinimaxReport``. Keys this version does not know are ignored, so a newer file still reads.

``model`` names the combination fitted (``geometric``, ``compliance+residual``, ...; a file
without it is geometric or compliance, as its robot says). A model with the residual part carries
the ``residual:`` block, everything needed to predict with it (``solver.residual``): the kernel,
its hyperparameters (length scales in degrees, as joints are in files), the training poses'
joints (deg) and the physical model's residual there (mm, robot base frame). ``--model auto``
adds the ``selection:`` block: the cross-validation table and why the chosen model won.

``uncertainty:`` (files from this version on) holds what a prediction's 1-sigma needs beyond
``std``: ``noise_mm``, a reading's scatter about the fit (1-sigma per axis), and
``correlation``, the identified parameters' correlation matrix in ``identified`` order (unitless,
so with ``std`` it gives the covariance in either unit system). ``cell predict``'s ``sigma_mm``
is built from it (``CalibrationFile.reading_sigma_mm``, ``solver.uncertainty``).
"""
from __future__ import annotations

import math

from pathlib import Path
from typing import Annotated, Any, Final, Literal

import yaml
from pydantic import (BaseModel, ConfigDict, Field, PrivateAttr, StrictFloat, StrictInt, StrictStr,
                      ValidationError, ValidationInfo, field_validator, model_serializer, model_validator)
from pydantic_core import InitErrorDetails, PydanticCustomError

import numpy as np

from solver.calibrate import METHODS, MinimaxReport, NonNegative, RobustReport, SolverReport
from solver.errors import InputError
from solver.fileio import plain, write_text_atomic
from solver.measurements import Measurements
from solver.metrics import Metrics
from solver.model import RobotModel
from solver.residual import (MAX_INPUT_RAD, MAX_TARGET_MM, MAX_TRAINING_POSES, Hyperparameters, ResidualModel,
                             outside_bounds)
from solver.robotfile import robot_from_yaml, robot_to_dict
from solver.schema import Finite, Positive, validate
from solver.uncertainty import reading_sigma_mm
from solver.calibrate import CandidateScore, Selection
from solver.yamlio import LocatedYaml, load_located

FORMAT: Final = "kincell.calibration/1"
_PARTS: dict[str, type[BaseModel]] = {"robust": RobustReport, "minimax": MinimaxReport}
_FIRST = ("iterations", "time_s", "converged", "condition_number", "lm_iterations")   # key order on disk


def _keys(model: type[BaseModel]) -> tuple[str, ...]:
    return tuple(f.alias or name for name, f in model.model_fields.items())


class SolverBlock(SolverReport):
    """The file's ``solver:`` block: the ``SolverReport`` and the identified set's condition number,
    with the keys of its robust and minimax parts flat in the block (see the module docstring)."""

    model_config = ConfigDict(extra="ignore")
    condition_number: Annotated[StrictFloat, Field(ge=0)]      # inf for a singular identified set

    @model_validator(mode="wrap")
    @classmethod
    def _nest_parts(cls, data: Any, handler: Any) -> "SolverBlock":
        """Gather each part's flat keys into it; errors keep the flat field names (and lines)."""
        if isinstance(data, dict):
            data = dict(data)
            for part, model in _PARTS.items():
                keys = [k for k in _keys(model) if k in data]
                if keys:
                    data[part] = {k: data.pop(k) for k in keys}
        try:
            return handler(data)
        except ValidationError as exc:
            errors = [InitErrorDetails(type=PydanticCustomError(e["type"], e["msg"]),
                                       loc=e["loc"][1:] if len(e["loc"]) > 1 and e["loc"][0] in _PARTS else e["loc"],
                                       input=e["input"]) for e in exc.errors()]
            raise ValidationError.from_exception_data(exc.title, errors) from None

    @model_serializer(mode="wrap")
    def _flatten_parts(self, handler: Any) -> dict[str, Any]:
        out = handler(self)
        parts = [out.pop(part, None) for part in _PARTS]
        flat = {k: out.pop(k) for k in _FIRST if k in out}
        flat.update(out)
        for part in parts:
            flat.update(part or {})
        return flat

    @classmethod
    def of(cls, report: SolverReport, condition_number: float) -> "SolverBlock":
        """The block for ``report`` as the solver made it (not re-validated: see ``CalibrationFile.of``)."""
        return cls.model_construct(**dict(report), condition_number=condition_number)


class ResidualBlock(BaseModel):
    """The ``residual:`` block: a ``solver.residual.ResidualModel`` in file units (deg, mm)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kernel: Literal["rbf-ard"] = "rbf-ard"          # solver.residual.KERNEL
    frame: Literal["base"] = "base"                 # targets are in the robot base frame
    amplitude_mm2: Positive
    noise_mm2: Positive
    length_scales_deg: Annotated[list[Positive], Field(min_length=1)]
    effective_parameters: NonNegative | None = None   # informative: the smoother's trace
    # per training pose: q1..qN; at most as many poses as a fit conditions on (solver.residual)
    inputs_deg: Annotated[list[list[Annotated[Finite, Field(ge=-math.degrees(MAX_INPUT_RAD),
                                                            le=math.degrees(MAX_INPUT_RAD))]]],
                          Field(min_length=1, max_length=MAX_TRAINING_POSES)]
    targets_mm: Annotated[list[Annotated[list[Annotated[Finite, Field(ge=-MAX_TARGET_MM, le=MAX_TARGET_MM)]],
                                         Field(min_length=3, max_length=3)]],
                          Field(max_length=MAX_TRAINING_POSES)]

    @field_validator("amplitude_mm2", "noise_mm2")
    @classmethod
    def _within_fit_bounds(cls, value: float, info: ValidationInfo) -> float:
        """The fit's own bounds (``solver.residual.HYPER_BOUNDS``): a value it cannot return is
        no calibration's, and one far outside makes the prediction meaningless or overflow."""
        why = outside_bounds(str(info.field_name), value)
        if why is not None:
            raise PydanticCustomError("residual_bounds", why)
        return value

    @field_validator("length_scales_deg")
    @classmethod
    def _lengths_within_fit_bounds(cls, values: list[float]) -> list[float]:
        for i, value in enumerate(values):
            why = outside_bounds("length_scales_rad", math.radians(value))
            if why is not None:
                raise PydanticCustomError("residual_bounds", "length scale {i}: {why} (rad)", {"i": i + 1, "why": why})
        return values

    @model_validator(mode="after")
    def _shapes(self) -> "ResidualBlock":
        n = len(self.length_scales_deg)
        for i, row in enumerate(self.inputs_deg):
            if len(row) != n:
                raise PydanticCustomError("residual", "training pose {i} has {got} joints, the kernel {n} length scales",
                                          {"i": i + 1, "got": len(row), "n": n})
        if len(self.targets_mm) != len(self.inputs_deg):
            raise PydanticCustomError("residual", "{t} targets for {p} training poses",
                                      {"t": len(self.targets_mm), "p": len(self.inputs_deg)})
        return self

    @classmethod
    def of(cls, residual: ResidualModel) -> "ResidualBlock":
        h = residual.hyper
        return cls.model_construct(
            kernel="rbf-ard", frame="base", amplitude_mm2=float(h.amplitude_mm2), noise_mm2=float(h.noise_mm2),
            length_scales_deg=[float(v) for v in np.degrees(h.length_scales_rad)],
            effective_parameters=round(float(residual.effective_parameters), 3),
            inputs_deg=[[float(v) for v in row] for row in np.degrees(residual.inputs_rad)],
            targets_mm=[[float(v) for v in row] for row in residual.targets_mm])

    def to_model(self) -> ResidualModel:
        return ResidualModel(
            hyper=Hyperparameters(amplitude_mm2=self.amplitude_mm2, noise_mm2=self.noise_mm2,
                                  length_scales_rad=np.radians(np.asarray(self.length_scales_deg, dtype=float))),
            inputs_rad=np.radians(np.asarray(self.inputs_deg, dtype=float)),
            targets_mm=np.asarray(self.targets_mm, dtype=float), kernel=self.kernel)


class UncertaintyBlock(BaseModel):
    """The ``uncertainty:`` block (module docstring)."""

    model_config = ConfigDict(frozen=True, extra="ignore")

    noise_mm: NonNegative
    correlation: list[list[Annotated[Finite, Field(ge=-1, le=1)]]]


class CandidateBlock(BaseModel):
    """One row of the cross-validation table."""

    model_config = ConfigDict(frozen=True, extra="ignore")

    model: StrictStr
    cv_rmse_mm: NonNegative                         # mean over the folds
    cv_std_mm: NonNegative                          # spread of the fold RMSEs
    fold_rmse_mm: list[NonNegative]
    parameters: StrictInt
    effective_parameters: Annotated[StrictFloat, Field(ge=0)]
    time_s: NonNegative

    @classmethod
    def of(cls, c: CandidateScore) -> "CandidateBlock":
        return cls.model_construct(model=c.model, cv_rmse_mm=c.mean_mm, cv_std_mm=c.std_mm,
                                   fold_rmse_mm=[float(v) for v in c.fold_rmse_mm], parameters=int(c.n_parameters),
                                   effective_parameters=round(float(c.effective_parameters), 3), time_s=float(c.time_s))

    @property
    def cv_se_mm(self) -> float:
        return self.cv_std_mm / float(np.sqrt(len(self.fold_rmse_mm) or 1))


class SelectionBlock(BaseModel):
    """The ``selection:`` block of ``--model auto`` (``solver.selection.Selection``)."""

    model_config = ConfigDict(frozen=True, extra="ignore")

    rule: StrictStr
    folds: StrictInt
    poses: StrictInt                                # calibration poses the folds split
    chosen: StrictStr
    reason: StrictStr
    time_s: NonNegative
    candidates: Annotated[list[CandidateBlock], Field(min_length=1)]

    @classmethod
    def of(cls, s: Selection) -> "SelectionBlock":
        return cls.model_construct(rule=s.rule, folds=int(s.folds), poses=int(s.n_poses), chosen=s.chosen,
                                   reason=s.reason, time_s=float(s.time_s),
                                   candidates=[CandidateBlock.of(c) for c in s.candidates])


class CalibrationFile(BaseModel):
    """calibration.yaml, as written and as read back. ``model`` is the ``robot`` block parsed (the
    calibrated arm, base filled in); ``path`` is where it was read from."""

    model_config = ConfigDict(frozen=True, extra="ignore", populate_by_name=True)

    format: Literal["kincell.calibration/1"] = FORMAT
    method: StrictStr
    combination: StrictStr | None = Field(default=None, alias="model")   # see the module docstring
    robot: dict[str, Any]                          # robot-file schema (solver.robotfile)
    identified: list[StrictStr]                    # in parameter order; the rest held at nominal
    fixed: dict[StrictStr, StrictStr] = {}         # held parameter -> why
    std: dict[StrictStr, NonNegative]              # 1-sigma per identified parameter, file units
    metrics: dict[StrictStr, Metrics]              # nominal, calibrated, validation (if held out)
    solver: SolverBlock
    holdout_poses: list[StrictInt] = []
    residual: ResidualBlock | None = None
    selection: SelectionBlock | None = None
    uncertainty: UncertaintyBlock | None = None
    _model: RobotModel = PrivateAttr()
    _path: Path | None = PrivateAttr(default=None)
    _residual: ResidualModel | None = PrivateAttr(default=None)

    @property
    def model(self) -> RobotModel:
        return self._model

    @property
    def path(self) -> Path | None:
        return self._path

    def reading_sigma_mm(self, data: Measurements) -> np.ndarray | None:
        """1-sigma per axis (N,) mm of each reading of ``data`` about this calibration's
        prediction (model and residual part): ``solver.uncertainty.reading_sigma_mm``. None for
        a file without the ``uncertainty:`` block (written before it existed)."""
        if self.uncertainty is None:
            return None
        layout = self.model.layout
        std = {name: layout.internal_value(name, v) for name, v in self.std.items()}
        residual = self.residual_model()
        return reading_sigma_mm(self.model, self.identified, std, np.asarray(self.uncertainty.correlation, dtype=float),
                                self.uncertainty.noise_mm, data.q, data.smr, data.approach,
                                None if residual is None else residual.reading_std(data.q))

    def residual_model(self) -> ResidualModel | None:
        """The residual part, ready to predict with (None for a physical model only)."""
        if self.residual is not None and self._residual is None:
            self._residual = self.residual.to_model()
        return self._residual

    @model_validator(mode="after")
    def _residual_named(self) -> "CalibrationFile":
        named = self.combination is not None and "residual" in self.combination.split("+")
        if named != (self.residual is not None):
            raise PydanticCustomError("residual", "model {model} but {has} residual block",
                                      {"model": repr(self.combination), "has": "a" if self.residual else "no"})
        return self

    @field_validator("method")
    @classmethod
    def _known_method(cls, method: str) -> str:
        if method not in METHODS:
            raise PydanticCustomError("method", "unknown method {method}; expected one of {known}",
                                      {"method": repr(method), "known": ", ".join(METHODS)})
        return method

    @field_validator("metrics")
    @classmethod
    def _has_calibrated(cls, metrics: dict[str, Metrics]) -> dict[str, Metrics]:
        if "calibrated" not in metrics:
            raise PydanticCustomError("metrics", "missing the calibrated metrics")
        return metrics

    @classmethod
    def of(cls, model: RobotModel, *, method: str, identified: list[str], fixed: dict[str, str],
           std: dict[str, float], metrics: dict[str, Metrics], solver: SolverBlock,
           holdout_poses: list[int], combination: str | None = None, residual: ResidualModel | None = None,
           selection: Selection | None = None, correlation: np.ndarray | None = None,
           noise_mm: float | None = None) -> "CalibrationFile":
        """A file for a calibration the solver just made. Its parts are typed already and are not
        validated again: they may hold numpy scalars, which writing turns into plain numbers."""
        out = cls.model_construct(format=FORMAT, method=method, robot=robot_to_dict(model, include_base=True),
                                  identified=list(identified), fixed=dict(fixed), std=dict(std),
                                  metrics=dict(metrics), solver=solver, holdout_poses=list(holdout_poses),
                                  combination=combination,
                                  residual=None if residual is None else ResidualBlock.of(residual),
                                  selection=None if selection is None else SelectionBlock.of(selection),
                                  uncertainty=None if correlation is None or noise_mm is None else
                                  UncertaintyBlock.model_construct(noise_mm=float(noise_mm), correlation=[
                                      [round(float(v), 6) + 0.0 for v in row] for row in correlation]))
        out._model = model
        return out

    def to_dict(self) -> dict[str, Any]:
        """The file's content as plain Python (what yaml.safe_dump writes)."""
        out = plain(self.model_dump(by_alias=True, warnings=False))
        for key in ("model", "residual", "selection", "uncertainty"):      # absent, not null, when not fitted
            if out.get(key) is None:
                out.pop(key, None)
        return out


def write_calibration(calibration: CalibrationFile, path: str | Path) -> None:
    """Write ``calibration`` to ``path`` atomically, with a comment header saying the units."""
    header = (f"# kincell calibration: method {calibration.method}. Lengths mm, angles deg.\n"
              "# robot: the calibrated model (robot-file schema); std: 1-sigma per identified parameter.\n")
    content = calibration.to_dict()
    # the residual's per-pose rows one line each (flow style for lists of numbers): 1,000 poses
    # make ~2,000 lines instead of ~9,000
    residual = {"residual": content.pop("residual")} if "residual" in content else None
    uncertainty = {"uncertainty": content.pop("uncertainty")} if "uncertainty" in content else None
    selection = {"selection": content.pop("selection")} if "selection" in content else None
    # libyaml's emitter where built (the same text, ~5x faster than the pure-Python one)
    dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
    text = yaml.dump(content, Dumper=dumper, sort_keys=False, allow_unicode=True, width=100)
    if residual is not None:
        # the training poses' rows written here, a line each, as yaml's flow style writes them
        # (``_yaml_float``; a test compares the two texts): ~9,000 numbers through its Python
        # representer took 0.1 s, most of writing the file
        block = residual["residual"]
        rows = {key: block.pop(key) for key in ("inputs_deg", "targets_mm")}
        text += yaml.dump(residual, Dumper=dumper, sort_keys=False, allow_unicode=True, width=200,
                          default_flow_style=None)
        text += "".join(f"  {key}:\n" + "".join("  - [" + ", ".join(map(_yaml_float, row)) + "]\n" for row in values)
                        for key, values in rows.items())
    if selection is not None:
        text += yaml.dump(selection, Dumper=dumper, sort_keys=False, allow_unicode=True, width=100)
    if uncertainty is not None:
        # one row of the correlation matrix per line, fixed-point (it is rounded to 6 decimals;
        # YAML 1.1 reads "7e-06" as a string): ~1,000 numbers through yaml's Python
        # representer cost more than the rest of the file
        block = uncertainty["uncertainty"]
        text += yaml.dump({"uncertainty": {"noise_mm": block["noise_mm"]}}, Dumper=dumper, sort_keys=False)
        text += "  correlation:\n" + "".join("  - [" + ", ".join(f"{v:.6f}" for v in row) + "]\n"
                                             for row in block["correlation"])
    write_text_atomic(path, header + text)


def _yaml_float(value: float) -> str:
    """A finite float as yaml's safe representer writes it (its repr, with ".0" before an exponent
    that has no decimal point: YAML 1.1 reads "1e-05" as a string)."""
    text = repr(float(value)).lower()
    return text.replace("e", ".0e", 1) if "." not in text and "e" in text else text


def load_calibrated_model(path: str | Path) -> RobotModel:
    """The calibrated robot model of a calibration.yaml; only ``format`` and ``robot`` are needed."""
    return _open(path)[1]


def load_forward_model(path: str | Path) -> tuple[RobotModel, ResidualModel | None]:
    """What ``cell predict`` and ``cell compensate`` evaluate: the calibrated robot and, when the
    file has one, its residual part (``format``, ``robot`` and ``residual`` are read)."""
    doc, model = _open(path)
    return model, _forward_residual(doc, model)


def _forward_residual(doc: LocatedYaml, model: RobotModel) -> ResidualModel | None:
    if doc.data.get("residual") is None:
        return None
    return _residual(doc, validate(doc.sub("residual"), ResidualBlock), model)


def load_prediction(path: str | Path) -> tuple[RobotModel, ResidualModel | None, CalibrationFile | None]:
    """``load_forward_model`` and, for a file with the ``uncertainty:`` block, the whole file
    read and checked (``load_calibration``), whose ``reading_sigma_mm`` gives a prediction's
    1-sigma; None for a file without it (a wrapped robot, or written before the block)."""
    doc, model = _open(path)
    if doc.data.get("uncertainty") is None:
        return model, _forward_residual(doc, model), None
    calibration = _checked(doc, model, path)
    return model, calibration.residual_model(), calibration


def _residual(doc: LocatedYaml, block: ResidualBlock, model: RobotModel) -> ResidualModel:
    """The residual part of a validated ``block``, checked against the robot and factored once
    (as predicting needs anyway): a kernel matrix that cannot be factored is an InputError at the
    block, not a ValueError out of the numerics later. The one place both readers build it."""
    if len(block.length_scales_deg) != model.n_joints:
        raise doc.error(f"{len(block.length_scales_deg)} length scales but the robot has {model.n_joints} joints",
                        "residual", "length_scales_deg")
    residual = block.to_model()
    try:
        residual.check()
    except ValueError as exc:
        raise doc.error(str(exc), "residual") from None
    return residual


def load_calibration(path: str | Path) -> CalibrationFile:
    """Read and check a whole calibration.yaml. Anything missing, malformed or inconsistent with
    its robot (unknown parameter names, an identified parameter without its 1-sigma) is an
    InputError naming the file, line and field."""
    doc, model = _open(path)
    return _checked(doc, model, path)


def _checked(doc: LocatedYaml, model: RobotModel, path: str | Path) -> CalibrationFile:
    calibration = validate(doc, CalibrationFile)
    _check_parameters(doc, calibration, model)
    if calibration.residual is not None:
        calibration._residual = _residual(doc, calibration.residual, model)
    calibration._model = model
    calibration._path = Path(path)
    return calibration


def _open(path: str | Path) -> tuple[LocatedYaml, RobotModel]:
    doc = load_located(path)
    if not isinstance(doc.data, dict) or doc.data.get("format") != FORMAT:
        raise InputError(path, f"not a calibration result (expected format: {FORMAT})",
                         line=doc.line("format") or 1, field="format")
    if not isinstance(doc.data.get("robot"), dict):
        raise doc.error("missing the calibrated robot model", "robot")
    return doc, robot_from_yaml(doc.sub("robot"))


def _check_parameters(doc: LocatedYaml, calibration: CalibrationFile, model: RobotModel) -> None:
    known = model.layout.index
    identified = set()
    for i, name in enumerate(calibration.identified):
        if name not in known:
            raise doc.error(f"unknown parameter {name!r} for this robot", "identified", i)
        if name in identified:
            raise doc.error(f"{name} is listed twice", "identified", i)
        identified.add(name)
    for name in calibration.fixed:
        if name not in known:
            raise doc.error(f"unknown parameter {name!r} for this robot", "fixed", name)
        if name in identified:
            raise doc.error(f"{name} is identified; a parameter is identified or fixed, not both", "fixed", name)
    for name in calibration.identified:
        if name not in calibration.std:
            raise doc.error(f"needs a 1-sigma >= 0 for identified parameter {name}", "std")
    for name in calibration.std:
        if name not in identified:
            raise doc.error(f"{name} is not an identified parameter", "std", name)
    if calibration.uncertainty is not None:
        n = len(calibration.identified)
        rows = calibration.uncertainty.correlation
        for i, row in enumerate(rows):
            if len(row) != n:
                raise doc.error(f"a row of {len(row)} numbers; {n} identified parameters", "uncertainty",
                                "correlation", i)
        if len(rows) != n:
            raise doc.error(f"{len(rows)} rows; {n} identified parameters", "uncertainty", "correlation")

