"""Foxglove's message types for the 3-D and log panels: their JSON schemas (written from Foxglove's
message definitions; the names are Foxglove's exactly, so Foxglove shows a campaign without
plug-ins) and builders for the messages the cell publishes (frames, SMR spheres, log lines).
Foxglove works in metres; the cell's millimetres are converted here."""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

NS_PER_S = 1_000_000_000


# --------------------------------------------------------------------------------------------
# Foxglove schemas (written from Foxglove's message definitions; names are Foxglove's exactly)


def _num(description: str = "") -> dict[str, Any]:
    return {"type": "number", "description": description} if description else {"type": "number"}


def _time_schema(description: str) -> dict[str, Any]:
    return {"type": "object", "title": "time", "description": description, "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}


def _duration_schema(description: str) -> dict[str, Any]:
    return {"type": "object", "title": "duration", "description": description, "properties": {
        "sec": {"type": "integer"},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}


def _xyz_schema(title: str, description: str) -> dict[str, Any]:
    return {"title": title, "description": description, "type": "object",
            "properties": {k: _num(f"{k} component") for k in "xyz"},
            "required": ["x", "y", "z"]}


def _quaternion_schema(description: str) -> dict[str, Any]:
    return {"title": "foxglove.Quaternion", "description": description, "type": "object",
            "properties": {k: _num(f"{k} value") for k in "xyzw"},
            "required": ["x", "y", "z", "w"]}


def _color_schema(description: str) -> dict[str, Any]:
    return {"title": "foxglove.Color", "description": description, "type": "object",
            "properties": {k: _num(f"{name} value between 0 and 1") for k, name in
                           (("r", "Red"), ("g", "Green"), ("b", "Blue"), ("a", "Alpha"))},
            "required": ["r", "g", "b", "a"]}


def _pose_schema(description: str) -> dict[str, Any]:
    return {"title": "foxglove.Pose", "description": description, "type": "object",
            "properties": {
                "position": _xyz_schema("foxglove.Vector3", "Point denoting position in 3D space"),
                "orientation": _quaternion_schema("Quaternion denoting orientation in 3D space")},
            "required": ["position", "orientation"]}


def _enum_schema(title: str, description: str, values: Sequence[str]) -> dict[str, Any]:
    return {"title": title, "description": description,
            "oneOf": [{"title": v, "const": i} for i, v in enumerate(values)]}


def _primitive(title: str, description: str, props: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "description": description, "type": "object", "properties": props,
            "required": list(props)}


def _array(items: dict[str, Any], description: str) -> dict[str, Any]:
    return {"type": "array", "items": items, "description": description}


def _foxglove_schemas() -> dict[str, dict[str, Any]]:
    """JSON-Schemas of the three Foxglove message types the cell publishes."""
    vec3 = _xyz_schema
    points = _array(vec3("foxglove.Point3", "Point in 3D space"), "Vertices")
    colors = _array(_color_schema("Color"), "Per-vertex colors")
    indices = _array({"type": "integer", "minimum": 0}, "Indices into points and colors")
    frame_transform = _primitive("foxglove.FrameTransform", "A transform between two frames", {
        "timestamp": _time_schema("Timestamp of transform"),
        "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
        "child_frame_id": {"type": "string", "description": "Name of the child frame"},
        "translation": vec3("foxglove.Vector3", "Position of the child origin in the parent"),
        "rotation": _quaternion_schema("Orientation of the child frame in the parent frame")})
    primitives = {
        "arrows": _primitive("foxglove.ArrowPrimitive", "An arrow", {
            "pose": _pose_schema("Tail position and orientation (+x points along the arrow)"),
            "shaft_length": _num(), "shaft_diameter": _num(), "head_length": _num(),
            "head_diameter": _num(), "color": _color_schema("Color")}),
        "cubes": _primitive("foxglove.CubePrimitive", "A cube or box", {
            "pose": _pose_schema("Center and orientation"),
            "size": vec3("foxglove.Vector3", "Size along each axis"),
            "color": _color_schema("Color")}),
        "spheres": _primitive("foxglove.SpherePrimitive", "A sphere or ellipsoid", {
            "pose": _pose_schema("Center and orientation"),
            "size": vec3("foxglove.Vector3", "Size (diameter) along each axis"),
            "color": _color_schema("Color")}),
        "cylinders": _primitive("foxglove.CylinderPrimitive", "A cylinder, cone or truncated cone", {
            "pose": _pose_schema("Center and orientation"),
            "size": vec3("foxglove.Vector3", "Size of the bounding box"),
            "bottom_scale": _num("0-1, bottom face size ratio"),
            "top_scale": _num("0-1, top face size ratio"), "color": _color_schema("Color")}),
        "lines": _primitive("foxglove.LinePrimitive", "A series of points joined by lines", {
            "type": _enum_schema("foxglove.LineType", "Drawing mode",
                                 ("LINE_STRIP", "LINE_LOOP", "LINE_LIST")),
            "pose": _pose_schema("Origin and orientation of the points"),
            "thickness": _num(), "scale_invariant": {"type": "boolean"}, "points": points,
            "color": _color_schema("Solid color"), "colors": colors, "indices": indices}),
        "triangles": _primitive("foxglove.TriangleListPrimitive", "A set of triangles", {
            "pose": _pose_schema("Origin and orientation of the points"), "points": points,
            "color": _color_schema("Solid color"), "colors": colors, "indices": indices}),
        "texts": _primitive("foxglove.TextPrimitive", "A text label", {
            "pose": _pose_schema("Center and orientation of the text"),
            "billboard": {"type": "boolean"}, "font_size": _num(),
            "scale_invariant": {"type": "boolean"}, "color": _color_schema("Color"),
            "text": {"type": "string"}}),
        "models": _primitive("foxglove.ModelPrimitive", "A 3D model from a URL or embedded data", {
            "pose": _pose_schema("Origin of the model"),
            "scale": vec3("foxglove.Vector3", "Scale factor along each axis"),
            "color": _color_schema("Color used if override_color"),
            "override_color": {"type": "boolean"}, "url": {"type": "string"},
            "media_type": {"type": "string"},
            "data": {"type": "string", "contentEncoding": "base64"}}),
    }
    entity = _primitive("foxglove.SceneEntity", "A visual element in a 3D scene", {
        "timestamp": _time_schema("Timestamp of the entity"),
        "frame_id": {"type": "string", "description": "Frame of reference"},
        "id": {"type": "string", "description": "Replaces a prior entity with the same id"},
        "lifetime": _duration_schema("Removal after this long; zero keeps it"),
        "frame_locked": {"type": "boolean"},
        "metadata": _array(_primitive("foxglove.KeyValuePair", "A key with its value", {
            "key": {"type": "string"}, "value": {"type": "string"}}), "User metadata"),
        **{name: _array(schema, name.capitalize()) for name, schema in primitives.items()}})
    deletion = _primitive("foxglove.SceneEntityDeletion", "Removes entities", {
        "timestamp": _time_schema("Only entities earlier than this are deleted"),
        "type": _enum_schema("foxglove.SceneEntityDeletionType", "Deletion action",
                             ("MATCHING_ID", "ALL")),
        "id": {"type": "string", "description": "Entity id for MATCHING_ID"}})
    log = _primitive("foxglove.Log", "A log message", {
        "timestamp": _time_schema("Timestamp of log message"),
        "level": _enum_schema("foxglove.LogLevel", "Log level", LOG_LEVELS),
        "message": {"type": "string"}, "name": {"type": "string"},
        "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}})
    return {
        "foxglove.FrameTransforms": _primitive("foxglove.FrameTransforms",
                                               "An array of FrameTransform messages", {
            "transforms": _array(frame_transform, "Array of transforms")}),
        "foxglove.SceneUpdate": _primitive("foxglove.SceneUpdate",
                                           "An update to the entities displayed in a 3D scene", {
            "deletions": _array(deletion, "Scene entities to delete"),
            "entities": _array(entity, "Scene entities to add or replace")}),
        "foxglove.Log": log,
    }


LOG_LEVELS = ("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL")
FOXGLOVE_SCHEMAS: Mapping[str, Mapping[str, Any]] = _foxglove_schemas()
TRACKER_FRAME = "tracker"
SMR_DIAMETER_M = 0.0381  # a 1.5" SMR
SMR_MEASURED_RGBA = (0.15, 0.75, 0.25, 1.0)
SMR_PREDICTED_RGBA = (1.0, 0.55, 0.1, 0.45)


# --------------------------------------------------------------------------------------------
# Foxglove message builders (metres, {"sec", "nsec"} timestamps)


def foxglove_time(timestamp_ns: int) -> dict[str, int]:
    """Nanoseconds since the epoch as Foxglove's {"sec", "nsec"} (both non-negative)."""
    ns = int(timestamp_ns)
    if ns < 0:
        raise ValueError("Foxglove timestamps are non-negative")
    sec, nsec = divmod(ns, NS_PER_S)
    return {"sec": sec, "nsec": nsec}


def _finite(values: Sequence[float], n: int, what: str) -> list[float]:
    out = [float(v) for v in values]
    if len(out) != n or not all(math.isfinite(v) for v in out):
        raise ValueError(f"{what} must be {n} finite numbers, got {values!r}")
    return out


def _vec3(xyz: Sequence[float], what: str = "vector") -> dict[str, float]:
    x, y, z = _finite(xyz, 3, what)
    return {"x": x, "y": y, "z": z}


def _quat(xyzw: Sequence[float]) -> dict[str, float]:
    q = _finite(xyzw, 4, "quaternion (x, y, z, w)")
    norm = math.sqrt(sum(v * v for v in q))
    if norm < 1e-12:
        raise ValueError("quaternion has zero norm")
    x, y, z, w = (v / norm for v in q)
    return {"x": x, "y": y, "z": z, "w": w}


def _rgba(rgba: Sequence[float]) -> dict[str, float]:
    r, g, b, a = _finite(rgba, 4, "colour (r, g, b, a)")
    if not all(0.0 <= v <= 1.0 for v in (r, g, b, a)):
        raise ValueError("colour components are between 0 and 1")
    return {"r": r, "g": g, "b": b, "a": a}


def frame_transform(parent: str, child: str, translation_m: Sequence[float],
                    quaternion_xyzw: Sequence[float], timestamp_ns: int) -> dict[str, Any]:
    """A foxglove.FrameTransform: the child frame's pose in the parent, metres."""
    return {"timestamp": foxglove_time(timestamp_ns), "parent_frame_id": parent,
            "child_frame_id": child, "translation": _vec3(translation_m, "translation"),
            "rotation": _quat(quaternion_xyzw)}


def frame_transforms(transforms: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """A foxglove.FrameTransforms message."""
    return {"transforms": [dict(t) for t in transforms]}


def rotation_quaternion(rows: Sequence[Sequence[float]]) -> tuple[float, float, float, float]:
    """The unit quaternion (x, y, z, w) of a rotation matrix given as three rows (an orthonormal
    3x3, or the top-left of a 4x4). The branch on the largest of the trace and the diagonal
    (Shepperd's) as scipy's ``Rotation.from_matrix`` takes it, so the result is scipy's; scalar,
    because for the dozen links of one message scipy's call costs ten times the arithmetic."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = (row[:3] for row in rows[:3])
    trace = r00 + r11 + r22
    if trace > max(r00, r11, r22):      # ties go to the diagonal, as scipy's argmax sends them
        q = (r21 - r12, r02 - r20, r10 - r01, 1.0 + trace)
    elif r00 >= r11 and r00 >= r22:
        q = (1.0 - trace + 2.0 * r00, r10 + r01, r20 + r02, r21 - r12)
    elif r11 >= r22:
        q = (r01 + r10, 1.0 - trace + 2.0 * r11, r21 + r12, r02 - r20)
    else:
        q = (r02 + r20, r12 + r21, 1.0 - trace + 2.0 * r22, r10 - r01)
    norm = math.sqrt(sum(v * v for v in q))
    if not norm > 1e-12:                 # also NaN
        raise ValueError("not a rotation matrix")
    x, y, z, w = (v / norm for v in q)
    return x, y, z, w


def link_frames(links: Sequence[tuple[str, str, Any]], timestamp_ns: int) -> dict[str, Any]:
    """A foxglove.FrameTransforms of (parent, child, parent<-child 4x4 in mm) links, such as
    ``solver.urdf.link_transforms`` gives: the robot's URDF tree at one joint reading, so a 3-D
    panel that loads the URDF draws the arm where the cell's model puts it.

    What ``frame_transform`` builds with ``rotation_quaternion``, for all links at once (the cell
    publishes this at every configuration): finiteness is checked once, on all the numbers."""
    matrices = [m.tolist() if hasattr(m, "tolist") else m for _, _, m in links]
    if not all(math.isfinite(v) for m in matrices for row in m[:3] for v in row):
        raise ValueError("link transforms must be finite")
    stamp = foxglove_time(timestamp_ns)
    out = []
    for (parent, child, _), m in zip(links, matrices):
        qx, qy, qz, qw = rotation_quaternion(m)
        out.append({"timestamp": dict(stamp), "parent_frame_id": parent, "child_frame_id": child,
                    "translation": {"x": m[0][3] / 1000.0, "y": m[1][3] / 1000.0, "z": m[2][3] / 1000.0},
                    "rotation": {"x": qx, "y": qy, "z": qz, "w": qw}})
    return {"transforms": out}


def sphere_entity(entity_id: str, position_m: Sequence[float], diameter_m: float,
                  rgba: Sequence[float], timestamp_ns: int, *, frame_id: str = TRACKER_FRAME,
                  lifetime_ns: int = 0, frame_locked: bool = False,
                  metadata: Mapping[str, str] | None = None) -> dict[str, Any]:
    """A foxglove.SceneEntity holding one sphere (an SMR), metres, in ``frame_id``."""
    d = float(diameter_m)
    if not (math.isfinite(d) and d > 0):
        raise ValueError("sphere diameter must be positive")
    if lifetime_ns < 0:
        raise ValueError("lifetime must be >= 0 (0 keeps the entity)")
    sec, nsec = divmod(int(lifetime_ns), NS_PER_S)
    sphere = {"pose": {"position": _vec3(position_m, "position"),
                       "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
              "size": {"x": d, "y": d, "z": d}, "color": _rgba(rgba)}
    return {"timestamp": foxglove_time(timestamp_ns), "frame_id": frame_id, "id": entity_id,
            "lifetime": {"sec": sec, "nsec": nsec}, "frame_locked": frame_locked,
            "metadata": [{"key": str(k), "value": str(v)} for k, v in (metadata or {}).items()],
            "arrows": [], "cubes": [], "spheres": [sphere], "cylinders": [], "lines": [],
            "triangles": [], "texts": [], "models": []}


def smr_sphere(kind: str, smr: int, xyz_mm: Sequence[float], timestamp_ns: int,
               pose: int | None = None) -> dict[str, Any]:
    """A measured or predicted SMR as a sphere in the tracker frame (input in mm, as the cell's
    messages are; Foxglove wants metres). Id ``<kind>/smr<k>`` or ``<kind>/p<pose>/smr<k>``;
    give ``pose`` to keep one sphere per pose instead of replacing the previous one."""
    if kind not in ("measured", "predicted"):
        raise ValueError("kind is 'measured' or 'predicted'")
    xyz_m = [v / 1000.0 for v in _finite(xyz_mm, 3, "SMR position (mm)")]
    entity_id = f"{kind}/smr{smr}" if pose is None else f"{kind}/p{pose:04d}/smr{smr}"
    meta = {"kind": kind, "smr": str(smr)} | ({} if pose is None else {"pose": str(pose)})
    rgba = SMR_MEASURED_RGBA if kind == "measured" else SMR_PREDICTED_RGBA
    return sphere_entity(entity_id, xyz_m, SMR_DIAMETER_M, rgba, timestamp_ns, metadata=meta)


BEAM_RGBA = (0.9, 0.1, 0.1, 0.8)
BEAM_ID = "beam"


def beam_entity(xyz_mm: Sequence[float], timestamp_ns: int) -> dict[str, Any]:
    """The tracker's beam: a line from the tracker's origin to the SMR it last measured (mm in,
    metres out), one entity replaced at every reading."""
    end = _vec3([v / 1000.0 for v in _finite(xyz_mm, 3, "beam target (mm)")], "beam target")
    line = {"type": 0, "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
            "thickness": 0.004, "scale_invariant": False,
            "points": [{"x": 0.0, "y": 0.0, "z": 0.0}, end], "color": _rgba(BEAM_RGBA),
            "colors": [], "indices": []}
    entity = sphere_entity(BEAM_ID, [0.0, 0.0, 0.0], SMR_DIAMETER_M, BEAM_RGBA, timestamp_ns,
                           metadata={"kind": "beam"})
    return entity | {"spheres": [], "lines": [line]}


def entity_deletion(timestamp_ns: int, entity_id: str | None = None) -> dict[str, Any]:
    """A foxglove.SceneEntityDeletion of one entity id, or of all entities when id is None."""
    return {"timestamp": foxglove_time(timestamp_ns), "type": 0 if entity_id is not None else 1,
            "id": entity_id or ""}


def scene_update(entities: Sequence[Mapping[str, Any]],
                 deletions: Sequence[Mapping[str, Any]] = ()) -> dict[str, Any]:
    """A foxglove.SceneUpdate message."""
    return {"deletions": [dict(d) for d in deletions], "entities": [dict(e) for e in entities]}


def log_message(level: int | str, text: str, name: str, timestamp_ns: int, *,
                file: str = "", line: int = 0) -> dict[str, Any]:
    """A foxglove.Log message; ``level`` is 0..5 or its name (UNKNOWN, DEBUG, INFO, WARNING,
    ERROR, FATAL; "WARN" is accepted for WARNING)."""
    if isinstance(level, str):
        key = level.upper()
        key = "WARNING" if key == "WARN" else key
        if key not in LOG_LEVELS:
            raise ValueError(f"unknown log level {level!r}")
        value = LOG_LEVELS.index(key)
    else:
        value = int(level)
        if not 0 <= value < len(LOG_LEVELS):
            raise ValueError(f"log level {level!r} is not 0..5")
    if line < 0:
        raise ValueError("line is >= 0")
    return {"timestamp": foxglove_time(timestamp_ns), "level": value, "message": str(text),
            "name": str(name), "file": str(file), "line": int(line)}


__all__ = [
    "FOXGLOVE_SCHEMAS", "LOG_LEVELS", "TRACKER_FRAME", "entity_deletion", "foxglove_time", "frame_transform",
    "frame_transforms", "link_frames", "log_message", "rotation_quaternion", "scene_update", "smr_sphere",
    "sphere_entity",
]
