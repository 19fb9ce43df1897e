"""The kinematic model of a robot arm with its tracker frame and SMRs.

Units inside: millimetres and radians. Robot files are in millimetres and degrees;
``solver.robotfile`` converts at the boundary and nowhere else.

The model's parameters, in the fixed order every solver vector uses (``parameter_names``):
  ``j<i>.a, j<i>.d, j<i>.theta, j<i>.alpha`` for each joint, plus ``j<i>.beta`` for a joint whose
  file row declares a Hayati ``beta`` (nearly parallel consecutive axes);
  ``base.x, base.y, base.z, base.rx, base.ry, base.rz``: a perturbation of the tracker<-base frame,
  applied on the right, B <- B · [Exp(r) | t], so it rotates about the robot's own base axes;
  ``smr<k>.x, smr<k>.y, smr<k>.z``: SMR k's position in the flange frame.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

if TYPE_CHECKING:
    from solver.compliance import Compliance

Convention = Literal["dh", "mdh"]
CONVENTIONS: tuple[str, ...] = ("dh", "mdh")
JOINT_KEYS = ("a", "d", "theta", "alpha", "beta")
ANGLE_KEYS = frozenset({"theta", "alpha", "beta"})
BASE_NAMES = ("base.x", "base.y", "base.z", "base.rx", "base.ry", "base.rz")
MAX_SMRS = 3


@dataclass(frozen=True)
class RobotModel:
    """A serial arm of revolute joints, the tracker<-base frame and the SMRs on its flange."""

    name: str
    convention: Convention
    a: np.ndarray          # (n,) mm
    d: np.ndarray          # (n,) mm
    theta: np.ndarray      # (n,) rad, offset added to the joint reading
    alpha: np.ndarray      # (n,) rad
    beta: np.ndarray       # (n,) rad, Hayati rotation about y (0 unless declared)
    has_beta: np.ndarray   # (n,) bool: the file declares beta for this joint (a candidate parameter)
    limits: np.ndarray     # (n, 2) rad
    smrs: np.ndarray       # (k, 3) mm, flange frame
    base: np.ndarray = field(default_factory=lambda: np.eye(4))  # (4, 4) tracker <- base
    base_given: bool = False   # the file carried a base.matrix (only a guess; nothing needs it)
    extra: dict[str, Any] = field(default_factory=dict)  # other top-level keys, kept on save
    compliance: "Compliance | None" = None   # gravity deflection model (solver.compliance)

    @property
    def n_joints(self) -> int:
        return int(self.a.shape[0])

    @property
    def n_smrs(self) -> int:
        return int(self.smrs.shape[0])

    def parameter_names(self) -> list[str]:
        names: list[str] = []
        for i in range(self.n_joints):
            keys = JOINT_KEYS if self.has_beta[i] else JOINT_KEYS[:4]
            names += [f"j{i + 1}.{k}" for k in keys]
        names += list(BASE_NAMES)
        for k in range(self.n_smrs):
            names += [f"smr{k + 1}.{c}" for c in "xyz"]
        if self.compliance is not None:
            names += self.compliance.names(self.n_joints)
        return names

    def parameter_scale(self) -> np.ndarray:
        """Unit of each parameter for scaling: 1 mm for lengths, 1 mrad for angles (1 mm ~ 1 mrad),
        and for compliance coefficients what deflects a shoulder joint ~1 mrad."""
        return np.array([self.compliance.scale() if n.startswith("comp.") else 1e-3 if _is_angle(n) else 1.0
                         for n in self.parameter_names()])

    def parameter_vector(self) -> np.ndarray:
        """Current values in parameter order; base entries are 0 (they are perturbations)."""
        values: list[float] = []
        for i in range(self.n_joints):
            values += [self.a[i], self.d[i], self.theta[i], self.alpha[i]]
            if self.has_beta[i]:
                values.append(self.beta[i])
        values += [0.0] * 6
        values += list(self.smrs.ravel())
        if self.compliance is not None:
            values += list(self.compliance.coefficients)
        return np.asarray(values, dtype=float)

    def retract(self, step: np.ndarray) -> "RobotModel":
        """The model moved by ``step`` (parameter order, mm / rad); base steps compose on the right."""
        step = np.asarray(step, dtype=float)
        a, d, theta, alpha, beta = (v.copy() for v in (self.a, self.d, self.theta, self.alpha, self.beta))
        at = 0
        for i in range(self.n_joints):
            a[i] += step[at]; d[i] += step[at + 1]; theta[i] += step[at + 2]; alpha[i] += step[at + 3]
            at += 4
            if self.has_beta[i]:
                beta[i] += step[at]
                at += 1
        base = self.base @ se3_exp(step[at + 3:at + 6], step[at:at + 3])
        at += 6
        smrs = self.smrs + step[at:at + 3 * self.n_smrs].reshape(-1, 3)
        at += 3 * self.n_smrs
        compliance = self.compliance
        if compliance is not None:
            compliance = compliance.with_coefficients(compliance.coefficients + step[at:at + compliance.coefficients.size])
        return replace(self, a=a, d=d, theta=theta, alpha=alpha, beta=beta, base=base, smrs=smrs,
                       compliance=compliance)

    def with_base(self, base: np.ndarray) -> "RobotModel":
        return replace(self, base=np.asarray(base, dtype=float), base_given=True)

    def with_smrs(self, smrs: np.ndarray) -> "RobotModel":
        return replace(self, smrs=np.asarray(smrs, dtype=float).reshape(-1, 3))

    def joint_value(self, i: int, key: str) -> float:
        return float(getattr(self, key)[i])


def _is_angle(name: str) -> bool:
    if name.startswith("comp."):
        return False
    leaf = name.rsplit(".", 1)[1]
    return leaf in ANGLE_KEYS or leaf in ("rx", "ry", "rz")


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w`` (Rodrigues)."""
    w = np.asarray(w, dtype=float)
    angle = float(np.linalg.norm(w))
    k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if angle < 1e-12:
        return np.eye(3) + k
    return np.eye(3) + math.sin(angle) / angle * k + (1 - math.cos(angle)) / angle**2 * (k @ k)


def se3_exp(w: np.ndarray, t: np.ndarray) -> np.ndarray:
    """[Exp(w) | t]: the rotation and translation the base step applies (translation not coupled)."""
    out = np.eye(4)
    out[:3, :3] = so3_exp(w)
    out[:3, 3] = t
    return out
