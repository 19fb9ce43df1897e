"""What a calibration hands to other tools, written next to calibration.yaml.

    calibration.urdf   the calibrated arm (``solver.urdf``; metres, tracker frame as root), so
                       ROS, Pinocchio or a viewer use the calibrated model without our code
    parameters.csv     one row per candidate parameter: name, nominal, calibrated, change, std,
                       unit, status (identified | fixed), reason (why a fixed one was held)

Both are made from calibration.yaml as read back from disk (``load_calibration``), so a campaign's
end and a later ``cell report`` write the same files.

Units in the table are the file units (``ParameterLayout.units``: mm, degrees, none for compliance
coefficients). Joint and SMR rows compare with the robot file. The base has no nominal value (the robot file's base is only a guess), so its rows give the
solver's own coordinates: the step from the registered start B0 to the calibrated B, B = B0·[Exp(r)|t]
(t in mm, r in degrees about the robot's base axes) — the coordinates its ``std`` refers to.
"""
from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from solver.errors import InputError
from solver.fileio import write_text_atomic
from solver.model import RobotModel
from solver.robotfile import robot_from_yaml
from solver.result import FORMAT as CALIBRATION_FORMAT
from solver.yamlio import load_located

CSV_COLUMNS = ("name", "nominal", "calibrated", "change", "std", "unit", "status", "reason")


@dataclass(frozen=True)
class CalibrationFile:
    """calibration.yaml as read back: what the report and the exports are made from."""

    path: Path
    model: RobotModel                  # the calibrated robot (base filled in)
    method: str
    identified: list[str]
    fixed: dict[str, str]              # held parameter -> reason
    std: dict[str, float]              # 1-sigma in file units (mm / deg)
    metrics: dict[str, dict[str, Any]]
    solver: dict[str, Any]
    holdout_poses: list[int]


@dataclass(frozen=True)
class ParameterRow:
    name: str
    unit: str                          # mm, deg, or "" (compliance coefficients)
    nominal: float
    calibrated: float
    change: float
    std: float | None                  # None for a fixed parameter
    status: str                        # identified | fixed
    reason: str                        # why a fixed parameter was held ("" if identified)


@dataclass(frozen=True)
class Exports:
    urdf: Path
    parameters: Path
    rows: list[ParameterRow]


def load_calibration(path: str | Path) -> CalibrationFile:
    """Read a calibration.yaml; anything a report needs that is missing or malformed is an
    InputError naming the file and line."""
    path = Path(path)
    doc = load_located(path)
    data = doc.data
    if not isinstance(data, dict) or data.get("format") != CALIBRATION_FORMAT:
        raise InputError(path, f"not a calibration result (expected format: {CALIBRATION_FORMAT})",
                         line=doc.line("format") or 1, field="format")
    if not isinstance(data.get("robot"), dict):
        raise doc.error("missing the calibrated robot model", "robot")
    model = robot_from_yaml(doc.sub("robot"))
    names = set(model.parameter_names())
    identified = data.get("identified")
    if not isinstance(identified, list) or not all(isinstance(n, str) for n in identified):
        raise doc.error("must be a list of parameter names", "identified")
    unknown = [n for n in identified if n not in names]
    if unknown:
        raise doc.error(f"unknown parameter {unknown[0]!r} for this robot", "identified")
    fixed = data.get("fixed") or {}
    std = data.get("std") or {}
    for key, value in (("fixed", fixed), ("std", std)):
        if not isinstance(value, dict):
            raise doc.error("must be a mapping parameter -> value", key)
    for name, value in std.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise doc.error("must be a number", "std", name)
    metrics = data.get("metrics")
    if not isinstance(metrics, dict) or not isinstance(metrics.get("calibrated"), dict):
        raise doc.error("missing the calibrated metrics", "metrics")
    holdout = data.get("holdout_poses") or []
    if not isinstance(holdout, list) or not all(isinstance(p, int) and not isinstance(p, bool) for p in holdout):
        raise doc.error("must be a list of pose ids", "holdout_poses")
    method = data.get("method")
    if not isinstance(method, str):
        raise doc.error("must be the method's name", "method")
    return CalibrationFile(path=path, model=model, method=method, identified=list(identified),
                           fixed={str(k): str(v) for k, v in fixed.items()},
                           std={str(k): float(v) for k, v in std.items()}, metrics=metrics,
                           solver=data.get("solver") if isinstance(data.get("solver"), dict) else {},
                           holdout_poses=[int(p) for p in holdout])


def base_step(start: np.ndarray, calibrated: np.ndarray) -> np.ndarray:
    """(t mm, r rad) of B = B0·[Exp(r)|t]: the solver's base coordinates, from B0 to B."""
    step = np.linalg.solve(start, calibrated)
    return np.r_[step[:3, 3], Rotation.from_matrix(step[:3, :3]).as_rotvec()]


def parameter_rows(nominal: RobotModel, start: RobotModel, calibration: CalibrationFile) -> list[ParameterRow]:
    """The parameter table: ``nominal`` is the robot file, ``start`` the nominal kinematics with
    the base registered to the readings (the base's reference, see the module docstring)."""
    model = calibration.model
    layout = model.layout
    if layout.names != nominal.layout.names:
        raise InputError(calibration.path, "the calibrated robot's parameters do not match the "
                                           f"campaign's robot model {nominal.name!r}", field="robot")
    calibrated = model.parameter_vector()
    calibrated[layout.base] = base_step(start.base, model.base)
    nominal_file, calibrated_file = layout.file_values(nominal.parameter_vector()), layout.file_values(calibrated)
    identified = set(calibration.identified)
    rows = []
    for i, name in enumerate(layout.names):
        nom, cal = float(nominal_file[i]), float(calibrated_file[i])
        status = "identified" if name in identified else "fixed"
        reason = "" if status == "identified" else calibration.fixed.get(name, "held at its nominal value")
        rows.append(ParameterRow(name=name, unit=layout.units[i], nominal=nom, calibrated=cal, change=cal - nom,
                                 std=calibration.std.get(name) if status == "identified" else None,
                                 status=status, reason=reason))
    return rows


def parameters_csv(rows: list[ParameterRow]) -> str:
    """CSV text of the parameter table (exact floats; std empty for a fixed parameter)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for r in rows:
        writer.writerow([r.name, repr(r.nominal), repr(r.calibrated), repr(r.change),
                         "" if r.std is None else repr(r.std), r.unit, r.status, r.reason])
    return out.getvalue()


def write_exports(directory: Path, nominal: RobotModel, start: RobotModel,
                  calibration: CalibrationFile) -> Exports:
    """Write calibration.urdf and parameters.csv into ``directory`` (atomically, like
    calibration.yaml beside them)."""
    from solver.urdf import robot_to_urdf
    directory = Path(directory)
    rows = parameter_rows(nominal, start, calibration)
    urdf, table = directory / "calibration.urdf", directory / "parameters.csv"
    write_text_atomic(urdf, robot_to_urdf(calibration.model, include_tracker=True))
    write_text_atomic(table, parameters_csv(rows))
    return Exports(urdf=urdf, parameters=table, rows=rows)
