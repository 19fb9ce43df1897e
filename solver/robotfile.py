"""The robot file (DESIGN.md): reading and validating it into a ``RobotModel``, and writing one back.

Robot files are in millimetres and degrees; the model is in millimetres and radians. This module
converts at the boundary and nowhere else.
"""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from solver.compliance import Compliance, compliance_for
from solver.model import ANGLE_KEYS, CONVENTIONS, JOINT_KEYS, MAX_SMRS, RobotModel
from solver.yamlio import LocatedYaml, load_located


def load_robot(path: str | Path) -> RobotModel:
    """Read and validate a robot file (DESIGN.md schema). Bad content raises InputError."""
    return robot_from_yaml(load_located(path))


def robot_from_yaml(doc: LocatedYaml) -> RobotModel:
    data = doc.data
    if not isinstance(data, dict):
        raise doc.error("a robot file must be a mapping with name, convention, joints, smrs")
    known = {"name", "convention", "joints", "smrs", "base", "compliance"}
    name = data.get("name", Path(doc.path).stem)
    if not isinstance(name, str):
        raise doc.error("must be a string", "name")
    convention = data.get("convention")
    if convention not in CONVENTIONS:
        raise doc.error(f"unknown convention {convention!r}; expected one of {', '.join(CONVENTIONS)}",
                        "convention")
    joints = data.get("joints")
    if not isinstance(joints, list) or not joints:
        raise doc.error("must be a non-empty list of joints", "joints")
    rows: dict[str, list[float]] = {k: [] for k in JOINT_KEYS}
    has_beta, limits = [], []
    for i, row in enumerate(joints):
        if not isinstance(row, dict):
            raise doc.error("each joint must be a mapping {a, d, theta, alpha, [beta], limits}", "joints", i)
        unknown = set(row) - set(JOINT_KEYS) - {"limits"}
        if unknown:
            key = sorted(map(str, unknown))[0]
            raise doc.error("unknown key; expected a, d, theta, alpha, beta, limits", "joints", i, key)
        for key in JOINT_KEYS:
            if key not in row:
                if key == "beta":
                    rows[key].append(0.0)
                    continue
                raise doc.error("missing", "joints", i, key)
            value = _number(doc, row[key], "joints", i, key)
            rows[key].append(math.radians(value) if key in ANGLE_KEYS else value)
        has_beta.append("beta" in row)
        lim = row.get("limits")
        if (not isinstance(lim, list) or len(lim) != 2):
            raise doc.error("must be [min, max] in degrees", "joints", i, "limits")
        lo, hi = (_number(doc, v, "joints", i, "limits", j) for j, v in enumerate(lim))
        if not lo < hi:
            raise doc.error(f"min {lo} must be below max {hi}", "joints", i, "limits")
        limits.append((math.radians(lo), math.radians(hi)))
    smrs = data.get("smrs")
    if not isinstance(smrs, list) or not 1 <= len(smrs) <= MAX_SMRS:
        raise doc.error(f"must list 1 to {MAX_SMRS} SMR positions [x, y, z] in mm", "smrs")
    smr_xyz = []
    for k, s in enumerate(smrs):
        if not isinstance(s, list) or len(s) != 3:
            raise doc.error("must be [x, y, z] in mm", "smrs", k)
        smr_xyz.append([_number(doc, v, "smrs", k, j) for j, v in enumerate(s)])
    base, base_given = np.eye(4), False
    if data.get("base") is not None:
        base, base_given = _base_matrix(doc, data["base"]), True
    n = len(joints)
    _check_mass_model(doc, data, n)
    model = RobotModel(
        name=name, convention=convention,
        **{k: np.asarray(v, dtype=float) for k, v in rows.items()},
        has_beta=np.asarray(has_beta, dtype=bool), limits=np.asarray(limits, dtype=float),
        smrs=np.asarray(smr_xyz, dtype=float), base=base, base_given=base_given,
        extra={k: v for k, v in data.items() if k not in known},
    )
    if data.get("compliance") is not None:
        model = replace(model, compliance=_compliance_from(doc, data["compliance"], model))
    return model


def _check_mass_model(doc: LocatedYaml, data: dict, n: int) -> None:
    """``compliant_joints: [2, 3]`` and ``links: [{mass: kg, com: [x, y, z] mm}]`` (one per body)."""
    joints = data.get("compliant_joints")
    if joints is not None:
        if not isinstance(joints, list) or not all(isinstance(j, int) and 1 <= j <= n for j in joints):
            raise doc.error(f"must list joint numbers 1..{n}", "compliant_joints")
    links = data.get("links")
    if links is None:
        return
    if not isinstance(links, list) or len(links) != n:
        raise doc.error(f"must list one {{mass, com}} per joint's body ({n})", "links")
    for i, link in enumerate(links):
        if not isinstance(link, dict) or "mass" not in link:
            raise doc.error("must be {mass: kg, com: [x, y, z] mm}", "links", i)
        if _number(doc, link["mass"], "links", i, "mass") < 0:
            raise doc.error("must be >= 0 kg", "links", i, "mass")
        com = link.get("com", [0, 0, 0])
        if not isinstance(com, list) or len(com) != 3:
            raise doc.error("must be [x, y, z] in mm", "links", i, "com")
        for j, v in enumerate(com):
            _number(doc, v, "links", i, "com", j)


def _compliance_from(doc: LocatedYaml, block: Any, model: RobotModel) -> Compliance:
    """The identified compliance of a calibrated model (calibration.yaml's robot block)."""
    if not isinstance(block, dict) or block.get("model") not in ("lumped", "masses"):
        raise doc.error("must be {model: lumped|masses, joints: [...], coefficients: {...}}", "compliance")
    declared = block.get("joints")
    if not isinstance(declared, list) or not all(isinstance(j, int) and 1 <= j <= model.n_joints for j in declared):
        raise doc.error(f"must list joint numbers 1..{model.n_joints}", "compliance", "joints")
    template = compliance_for(replace(model, extra={**model.extra, "compliant_joints": declared}))
    if template.kind != block["model"]:
        raise doc.error(f"model {block['model']} needs {'a links mass model' if block['model'] == 'masses' else 'no links'}",
                        "compliance", "model")
    coefficients = block.get("coefficients") or {}
    if not isinstance(coefficients, dict):
        raise doc.error("must map coefficient names to values", "compliance", "coefficients")
    names = template.names(model.n_joints)
    unknown = set(coefficients) - set(names)
    if unknown:
        raise doc.error(f"unknown coefficient {sorted(unknown)[0]}", "compliance", "coefficients")
    values = [_number(doc, coefficients.get(name, 0.0), "compliance", "coefficients", name) for name in names]
    return template.with_coefficients(np.asarray(values))


def _number(doc: LocatedYaml, value: Any, *where: str | int) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise doc.error(f"must be a number, got {value!r}", *where)
    if not math.isfinite(value):
        raise doc.error(f"must be finite, got {value!r}", *where)
    return float(value)


def _base_matrix(doc: LocatedYaml, base: Any) -> np.ndarray:
    if not isinstance(base, dict) or "matrix" not in base:
        raise doc.error("must be {matrix: 4x4 list of rows, mm}", "base")
    m = base["matrix"]
    if not isinstance(m, list) or len(m) != 4 or any(not isinstance(r, list) or len(r) != 4 for r in m):
        raise doc.error("must be a 4x4 list of rows", "base", "matrix")
    out = np.array([[_number(doc, v, "base", "matrix", i, j) for j, v in enumerate(r)]
                    for i, r in enumerate(m)])
    rot = out[:3, :3]
    if np.abs(rot.T @ rot - np.eye(3)).max() > 1e-6 or np.linalg.det(rot) < 0 or \
            np.abs(out[3] - [0, 0, 0, 1]).max() > 1e-12:
        raise doc.error("is not a rigid transform (rotation must be orthonormal, last row 0 0 0 1)",
                        "base", "matrix")
    return out


def robot_to_dict(model: RobotModel, include_base: bool | None = None) -> dict[str, Any]:
    """The robot-file form of ``model`` (mm / deg). ``include_base`` defaults to ``base_given``."""
    joints = []
    for i in range(model.n_joints):
        row: dict[str, Any] = {"a": float(model.a[i]), "d": float(model.d[i]),
                               "theta": math.degrees(model.theta[i]), "alpha": math.degrees(model.alpha[i])}
        if model.has_beta[i]:
            row["beta"] = math.degrees(model.beta[i])
        # limits are round figures; keep them so (radians -> degrees gives -119.99999999999999)
        row["limits"] = [round(math.degrees(v), 9) for v in model.limits[i]]
        joints.append(row)
    out: dict[str, Any] = {"name": model.name, "convention": model.convention, "joints": joints,
                           "smrs": [[float(v) for v in s] for s in model.smrs]}
    if model.base_given if include_base is None else include_base:
        out["base"] = {"matrix": [[float(v) for v in r] for r in model.base]}
    out.update(model.extra)
    if model.compliance is not None:
        c = model.compliance
        out["compliance"] = {"model": c.kind, "joints": [i + 1 for i in c.joints],
                             "coefficients": {n: float(v) for n, v in zip(c.names(model.n_joints), c.coefficients)}}
    return out
