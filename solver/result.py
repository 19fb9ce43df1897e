"""calibration.yaml (DESIGN.md, format kincell.calibration/1): write a result, read a model back.

Units in the file: mm and degrees, as in robot files; ``std`` gives each identified parameter's
1-sigma in its own file unit (mm, or degrees for angles, including base.rx/ry/rz).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from solver.calibrate import CalibrationResult
from solver.errors import InputError
from solver.fileio import plain, write_text_atomic
from solver.model import RobotModel
from solver.robotfile import robot_from_yaml, robot_to_dict
from solver.yamlio import load_located

FORMAT = "kincell.calibration/1"


def result_to_dict(result: CalibrationResult) -> dict[str, Any]:
    layout = result.model.layout
    return plain({
        "format": FORMAT,
        "method": result.method,
        "robot": robot_to_dict(result.model, include_base=True),
        "identified": list(result.identified),
        "fixed": {f.name: f.reason for f in result.fixed},
        "std": {name: layout.file_value(name, v) for name, v in result.std.items()},
        "metrics": {name: m.to_dict() for name, m in result.metrics.items()},
        "solver": {"iterations": result.solver.iterations, "time_s": result.solver.time_s,
                   "converged": result.solver.converged, "condition_number": result.condition_number,
                   **result.solver.extra},
        "holdout_poses": list(result.holdout_poses),
    })


def write_result(result: CalibrationResult, path: str | Path) -> None:
    header = (f"# kincell calibration: method {result.method}. Lengths mm, angles deg.\n"
              "# robot: the calibrated model (robot-file schema); std: 1-sigma per identified parameter.\n")
    text = yaml.safe_dump(result_to_dict(result), sort_keys=False, allow_unicode=True, width=100)
    write_text_atomic(path, header + text)


def load_calibrated_model(path: str | Path) -> RobotModel:
    """The calibrated robot model in a calibration.yaml."""
    doc = load_located(path)
    if not isinstance(doc.data, dict) or doc.data.get("format") != FORMAT:
        raise InputError(path, f"not a calibration result (expected format: {FORMAT})",
                         line=doc.line("format") or 1, field="format")
    if not isinstance(doc.data.get("robot"), dict):
        raise doc.error("missing the calibrated robot model", "robot")
    return robot_from_yaml(doc.sub("robot"))
