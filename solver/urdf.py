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
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin

from solver.model import RobotModel
from solver.pinocchio_model import (EFFORT_PLACEHOLDER, MM_PER_M, VELOCITY_PLACEHOLDER,
                                    chain_placements)


def _floats(values: np.ndarray) -> str:
    """Space-separated exact decimals (``+ 0.0`` turns -0.0 into 0.0 for readability)."""
    return " ".join(repr(float(v) + 0.0) for v in values)


def _origin(parent: ET.Element, matrix_mm: np.ndarray) -> None:
    """Append <origin xyz rpy> for a homogeneous matrix in mm."""
    rpy = pin.rpy.matrixToRpy(np.asarray(matrix_mm[:3, :3], dtype=float))
    ET.SubElement(parent, "origin", xyz=_floats(matrix_mm[:3, 3] / MM_PER_M), rpy=_floats(rpy))


def _fixed(robot_el: ET.Element, name: str, parent: str, child: str, matrix_mm: np.ndarray) -> None:
    joint = ET.SubElement(robot_el, "joint", name=name, type="fixed")
    ET.SubElement(joint, "parent", link=parent)
    ET.SubElement(joint, "child", link=child)
    _origin(joint, matrix_mm)
    ET.SubElement(robot_el, "link", name=child)


def robot_to_urdf(robot: RobotModel, include_tracker: bool = True) -> str:
    """The URDF document (layout in the module docstring) of ``robot`` as a string."""
    chain = chain_placements(robot)
    root = ET.Element("robot", name=robot.name)
    if include_tracker:
        ET.SubElement(root, "link", name="tracker")
        _fixed(root, "base_joint", "tracker", "base_link", chain.base)
    else:
        ET.SubElement(root, "link", name="base_link")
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
        ET.SubElement(root, "link", name=child)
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
