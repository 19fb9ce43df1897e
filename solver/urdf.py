"""URDF export of a robot model, so a calibrated arm can be used by ROS, Pinocchio, viewers, etc.

URDF is in metres and radians (the solver's millimetres are converted here). Frame layout:

  tracker                      root link, the laser tracker frame (only with ``include_tracker``)
   └ base_joint (fixed)        origin = robot.base (tracker <- base)
  base_link                    robot base frame (root link without ``include_tracker``)
   └ joint1 (revolute, z)      origin = placement of joint 1, limits = robot.limits[0]
  link1
   └ ... jointN (revolute, z)
  linkN
   └ flange (fixed)            origin = fixed part of the last link
  flange                       flange frame of docs/design.md
   ├ smr1_joint (fixed)        origin xyz = robot.smrs[0]
   │ smr1
   └ ... smrK

Joint placements are those of ``solver.pinocchio_model.chain_placements`` (the DH / MDH chain
split at each joint rotation), so the URDF joint value is the controller reading in radians; the
``theta`` offsets are in the origins. Floats are written with ``repr`` (shortest exact round trip)
and rotations as URDF rpy from ``pin.rpy.matrixToRpy``, which stays exact near pitch = ±90°
(the nominal IRB 2600 has that at joint 2). Effort and velocity limits are placeholders.

``visuals=True`` adds simple geometry (a cylinder along each link, a sphere at each joint) so a
viewer without meshes draws the arm; ``link_transforms`` gives the pose of every link of that
tree at a joint reading, so a live view (``cell.live``) can move it.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin

from solver.model import RobotModel
from solver.pinocchio_model import (EFFORT_PLACEHOLDER, MM_PER_M, VELOCITY_PLACEHOLDER,
                                    ChainPlacements, chain_placements)


def _floats(values: np.ndarray) -> str:
    """Space-separated exact decimals (``+ 0.0`` turns -0.0 into 0.0 for readability)."""
    return " ".join(repr(float(v) + 0.0) for v in values)


def _origin(parent: ET.Element, matrix_mm: np.ndarray) -> None:
    """Append <origin xyz rpy> for a homogeneous matrix in mm."""
    rpy = pin.rpy.matrixToRpy(np.asarray(matrix_mm[:3, :3], dtype=float))
    ET.SubElement(parent, "origin", xyz=_floats(matrix_mm[:3, 3] / MM_PER_M), rpy=_floats(rpy))


def _fixed(robot_el: ET.Element, name: str, parent: str, child: str, matrix_mm: np.ndarray) -> ET.Element:
    """A fixed joint from ``parent`` to the new link ``child``; returns the link."""
    joint = ET.SubElement(robot_el, "joint", name=name, type="fixed")
    ET.SubElement(joint, "parent", link=parent)
    ET.SubElement(joint, "child", link=child)
    _origin(joint, matrix_mm)
    return ET.SubElement(robot_el, "link", name=child)


LINK_RADIUS_MM = 40.0         # the visuals' cylinder radius (a schematic arm, not the real one)


def _along(direction_mm: np.ndarray) -> np.ndarray:
    """A rotation taking z onto ``direction_mm`` (Rodrigues about z x d; z itself for d ~ -z)."""
    d = direction_mm / np.linalg.norm(direction_mm)
    axis, c = np.cross([0.0, 0.0, 1.0], d), float(d[2])
    if np.linalg.norm(axis) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + k + k @ k / (1.0 + c)


def _visuals(link: ET.Element, to_next_mm: np.ndarray) -> None:
    """A sphere at the link's origin and a cylinder from it to the next joint's origin."""
    sphere = ET.SubElement(link, "visual")
    ET.SubElement(ET.SubElement(sphere, "geometry"), "sphere", radius=repr(1.5 * LINK_RADIUS_MM / MM_PER_M))
    length = float(np.linalg.norm(to_next_mm))
    if length < 1.0:
        return
    place = np.eye(4)
    place[:3, :3], place[:3, 3] = _along(to_next_mm), to_next_mm / 2.0
    cylinder = ET.SubElement(link, "visual")
    _origin(cylinder, place)
    ET.SubElement(ET.SubElement(cylinder, "geometry"), "cylinder", radius=repr(LINK_RADIUS_MM / MM_PER_M),
                  length=repr(length / MM_PER_M))


def link_transforms(robot: RobotModel, q_rad: np.ndarray,
                    chain: ChainPlacements | None = None) -> list[tuple[str, str, np.ndarray]]:
    """(parent, child, parent<-child 4x4 in mm) of every joint of ``robot_to_urdf``'s tree at the
    joint reading ``q_rad`` (n,): tracker -> base_link -> link1 ... linkN -> flange -> smrK.

    ``chain``: ``chain_placements(robot)``, when the caller keeps it (the cell publishes these
    frames at every configuration of one model; the placements are a per-model constant). The
    joint rotation about z mixes only the first two columns of each placement, so all joints
    turn at once, without a 4x4 product each."""
    chain = chain_placements(robot) if chain is None else chain
    q = np.asarray(q_rad, dtype=float)
    c, s = np.cos(q)[:, None], np.sin(q)[:, None]
    turned = chain.joints.copy()
    turned[:, :, 0] = chain.joints[:, :, 0] * c + chain.joints[:, :, 1] * s
    turned[:, :, 1] = chain.joints[:, :, 1] * c - chain.joints[:, :, 0] * s
    out = [("tracker", "base_link", chain.base)]
    parents = ["base_link"] + [f"link{i}" for i in range(1, robot.n_joints)]
    out += [(parent, f"link{i + 1}", turned[i]) for i, parent in enumerate(parents)]
    out.append((f"link{robot.n_joints}" if robot.n_joints else "base_link", "flange", chain.flange))
    mounts = np.broadcast_to(np.eye(4), (len(robot.smrs), 4, 4)).copy()
    mounts[:, :3, 3] = robot.smrs
    out += [("flange", f"smr{k + 1}", mounts[k]) for k in range(len(robot.smrs))]
    return out


def robot_to_urdf(robot: RobotModel, include_tracker: bool = True, visuals: bool = False) -> str:
    """The URDF document (layout in the module docstring) of ``robot`` as a string."""
    chain = chain_placements(robot)
    ahead = [chain.joints[i][:3, 3] for i in range(robot.n_joints)] + [chain.flange[:3, 3]]
    root = ET.Element("robot", name=robot.name)
    if include_tracker:
        ET.SubElement(root, "link", name="tracker")
        base = _fixed(root, "base_joint", "tracker", "base_link", chain.base)
    else:
        base = ET.SubElement(root, "link", name="base_link")
    if visuals:
        _visuals(base, ahead[0])
    parent = "base_link"
    for i in range(robot.n_joints):
        child = f"link{i + 1}"
        joint = ET.SubElement(root, "joint", name=f"joint{i + 1}", type="revolute")
        ET.SubElement(joint, "parent", link=parent)
        ET.SubElement(joint, "child", link=child)
        _origin(joint, chain.joints[i])
        ET.SubElement(joint, "axis", xyz="0 0 1")
        lo, hi = robot.limits[i]
        ET.SubElement(joint, "limit", lower=repr(float(lo)), upper=repr(float(hi)),
                      effort=repr(EFFORT_PLACEHOLDER), velocity=repr(VELOCITY_PLACEHOLDER))
        link = ET.SubElement(root, "link", name=child)
        if visuals:
            _visuals(link, ahead[i + 1])
        parent = child
    _fixed(root, "flange", parent, "flange", chain.flange)
    for k, smr in enumerate(robot.smrs):
        mount = np.eye(4)
        mount[:3, 3] = smr
        _fixed(root, f"smr{k + 1}_joint", "flange", f"smr{k + 1}", mount)
    ET.indent(root)
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def write_urdf(robot: RobotModel, path: str | Path, include_tracker: bool = True) -> Path:
    """Write ``robot_to_urdf(robot)`` to ``path`` and return the path."""
    path = Path(path)
    path.write_text(robot_to_urdf(robot, include_tracker), encoding="utf-8")
    return path
