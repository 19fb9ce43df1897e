"""Gravity-induced joint deflection: the error the geometric model cannot see.

An arm's own weight bends its joints (gear and bearing compliance) by an amount that depends on
the configuration: q_true = q_reading + dq(q). With stiffness K_i of joint i and gravity torque
tau_i(q), dq_i = tau_i / K_i. Two models, both linear in their coefficients:

- ``masses`` — the robot file gives a link mass model (``links: [{mass: kg, com: [x, y, z] mm}]``
  per body, com in that link's frame): tau_i is computed, and one compliance c_i = 1/K_i
  (rad/N·m) per compliant joint is identified.
- ``lumped`` — from the robot file alone: the torque about joint i from body j >= i is
  z_i · ((R_j (m_j c_j) + m_j (o_j - o_i)) x g), linear in body j's first and zeroth mass
  moments; divided by K_i these become the coefficients w_ij (3, kg·m/N·m) and mu_ij
  (1, kg/N·m) identified directly. Pivoted QR then holds the ones the data cannot separate.

Which joints are compliant: the robot file may say ``compliant_joints: [2, 3]``. Otherwise, given
the readings' configurations, every joint whose gravity-torque design (the model's own columns,
lumped or masses) varies over them by more than ``RESOLVABLE_PIVOT`` of the largest joint's: a
constant torque is only a joint offset, and a joint whose torque never changes (joint 1 of an
upright arm) cannot be told apart from one. Wrist joints count: on an IRB 2600 whose wrist bends
too, shoulder and elbow alone leave ~3.3x the Cramér–Rao floor (tests/test_compliance_robust.py).
Pivoted QR in the fit then holds the coefficients the data cannot separate. Without readings
(a template for a robot file) the fallback is the arm's joints (the first n - 3) whose axes are
horizontal at home. Gravity is -z of the robot base frame, g = 9.81 N/kg.

A compliance is one of the joint-error terms (``solver.joint_errors``), block ``comp.*``. On a
coupled drive whose errors act on the motors (the robot file's ``transmission`` T, motor = T @
joint, and ``joint_errors_on: motor``) the springs are the motors' gears: motor k carries the
torque tau_m = T^-T tau (virtual work), bends by dm_k = tau_m_k / K_k, and the joints by
dq = T^-1 dm. Motor k's torque then involves every body from the first joint it drives, so its
lumped coefficients are ``comp.m<k>.l<j>.*`` for those bodies (``comp.m<k>`` with masses).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from solver.identifiability import RESOLVABLE_PIVOT
from solver.joint_errors import Side, error_side, transmission
from solver.frames import ChainFrames
from solver.kinematics import chain_frames
from solver.model import RobotModel

GRAVITY_N_PER_KG = 9.81
LUMPED_TERMS = ("wx", "wy", "wz", "m")
LUMPED_SCALE = 1e-4          # kg·m/(N·m): a unit moves a shoulder joint ~1 mrad
MASSES_SCALE = 1e-6          # rad/(N·m): ~1 mrad under a typical shoulder torque
COUPLING_EPS = 1e-12         # an entry of T^-1 this small is rounding: the motor does not drive that joint


@dataclass(frozen=True)
class Compliance:
    """Gravity deflection, linear in ``coefficients`` (a ``solver.joint_errors.JointErrorTerm``)."""

    kind: Literal["lumped", "masses"]
    joints: tuple[int, ...]                  # 0-based compliant joints
    coefficients: np.ndarray                 # in ``names`` order
    link_mass_kg: np.ndarray | None = None   # masses: per body (n,)
    link_com_mm: np.ndarray | None = None    # masses: per body (n, 3), link frame
    side: Side = "joint"                     # motor: ``joints`` are motors of the transmission
    first_bodies: tuple[int, ...] | None = None   # motor side: each motor's first driven joint

    prefix = "comp"
    angular = False          # rad/(N·m) or kg·m/(N·m): no file unit
    needs_frames = True

    def _firsts(self) -> tuple[int, ...]:
        """The first body each compliant joint's (motor's) torque involves."""
        return self.joints if self.first_bodies is None else self.first_bodies

    def names(self, n_joints: int) -> list[str]:
        tag = "m" if self.side == "motor" else "j"
        if self.kind == "masses":
            return [f"comp.{tag}{i + 1}" for i in self.joints]
        return [f"comp.{tag}{i + 1}.l{j + 1}.{t}" for i, f in zip(self.joints, self._firsts())
                for j in range(f, n_joints) for t in LUMPED_TERMS]

    def column_joints(self, n_joints: int) -> np.ndarray:
        """The joint (or motor, 0-based) each coefficient deflects, in ``names`` order."""
        if self.kind == "masses":
            return np.array(self.joints, dtype=int)
        return np.repeat(np.array(self.joints, dtype=int), [4 * (n_joints - f) for f in self._firsts()])

    def scale(self) -> float:
        return MASSES_SCALE if self.kind == "masses" else LUMPED_SCALE

    def with_coefficients(self, values: np.ndarray) -> "Compliance":
        return replace(self, coefficients=np.asarray(values, dtype=float))

    # ------------------------------------------------------------------------ the model
    def design(self, model: RobotModel, frames: ChainFrames) -> np.ndarray:
        """Phi (N, n, C): dq_joint = Phi[:, joint, :] @ coefficients, from frames at the readings."""
        phi = self.side_design(model, frames)
        t = transmission(model)
        if self.side == "joint" or t is None:
            return phi
        return np.einsum("ij,njc->nic", np.linalg.inv(t), phi)        # dq = T^-1 dm

    def side_design(self, model: RobotModel, frames: ChainFrames) -> np.ndarray:
        """Phi (N, n, C) on this compliance's side: the joints' deflection, or the motors'."""
        n_pose, n = frames.flange_t.shape[0], model.n_joints
        t = transmission(model)
        mix = np.eye(n) if self.side == "joint" or t is None else np.linalg.inv(t)   # tau_m = mix^T tau
        phi = np.zeros((n_pose, n, self.coefficients.size))
        torques: dict[int, np.ndarray] = {}
        col = 0
        for k, first in zip(self.joints, self._firsts()):
            driven = [i for i in range(n) if abs(mix[i, k]) > COUPLING_EPS]
            for i in driven:
                if i not in torques:
                    torques[i] = self._torque_columns(model, frames, i)
            combined = sum(mix[i, k] * torques[i] for i in driven)        # lumped (N, n, 4), masses (N,)
            if self.kind == "masses":
                phi[:, k, col] = combined
                col += 1
                continue
            width = 4 * (n - first)
            phi[:, k, col:col + width] = np.asarray(combined)[:, first:].reshape(n_pose, width)
            col += width
        return phi

    def _torque_columns(self, model: RobotModel, frames: ChainFrames, i: int) -> np.ndarray:
        """The gravity torque about joint i: (N,) with the link masses, or per body j (zero below
        i) its columns (N, n, 4) in the lumped coefficients w_j (3) and mu_j."""
        n_pose, n = frames.flange_t.shape[0], model.n_joints
        g = model.base[:3, :3] @ np.array([0.0, 0.0, -GRAVITY_N_PER_KG])   # tracker frame
        pivot = frames.joint_pivots[:, i]                                  # (N, 3) mm
        g_x_z = np.cross(g, frames.joint_axes[:, i])                       # (N, 3)
        if self.kind == "masses":
            assert self.link_mass_kg is not None and self.link_com_mm is not None
            torque = np.zeros(n_pose)
            for j in range(i, n):
                com = frames.joint_origins[:, j + 1] + np.einsum("nab,b->na", frames.joint_R[:, j],
                                                                 self.link_com_mm[j])
                lever_m = (com - pivot) / 1000.0
                torque += self.link_mass_kg[j] * np.einsum("na,na->n", lever_m, g_x_z)
            return torque
        out = np.zeros((n_pose, n, 4))
        # for every body j >= i at once: d(tau_i)/d(w_j) = R_j^T (g x z_i) and
        # d(tau_i)/d(mu_j) = (o_j - o_i) . (g x z_i), metres
        out[:, i:, :3] = np.einsum("njba,nb->nja", frames.joint_R[:, i:n], g_x_z)
        lever_m = (frames.joint_origins[:, i + 1:n + 1] - pivot[:, None, :]) / 1000.0
        out[:, i:, 3] = np.einsum("nja,na->nj", lever_m, g_x_z)
        return out

    def joint_design(self, model: RobotModel, frames: ChainFrames | None, q: np.ndarray,
                     approach: np.ndarray) -> np.ndarray:
        """``design`` as every joint-error term gives it (``solver.joint_errors``)."""
        assert frames is not None, "compliance needs the frames at the readings"
        return self.design(model, frames)

    def deflection(self, model: RobotModel, frames: ChainFrames) -> np.ndarray:
        """dq (N, n) rad at the readings whose (deflection-free) frames are ``frames``."""
        return self.design(model, frames) @ self.coefficients


def default_compliant_joints(model: RobotModel, q_rad: np.ndarray | None = None) -> tuple[int, ...]:
    """Joints whose gravity torque varies over the configurations ``q_rad`` (N, n) enough to be
    identified; without them, the arm's joints (the first n - 3 of a 6R) horizontal at home."""
    if q_rad is None:
        home = chain_frames(_rigid(replace(model, base=np.eye(4))), np.zeros((1, model.n_joints)))
        arm = range(max(model.n_joints - 3, 1))
        return tuple(i for i in arm if abs(home.joint_axes[0, i, 2]) < 0.5)
    every = _template(model, tuple(range(model.n_joints)))
    rigid = _rigid(model)
    phi = every.side_design(rigid, chain_frames(rigid, np.atleast_2d(np.asarray(q_rad, dtype=float))))
    columns = phi.sum(axis=1) * every.scale()        # each coefficient deflects one joint only
    spread = np.linalg.norm(columns - columns.mean(axis=0), axis=0)
    owner = every.column_joints(model.n_joints)
    per_joint = np.array([spread[owner == i].max() for i in range(model.n_joints)])
    if not per_joint.max() > 0:
        return ()
    return tuple(int(i) for i in np.flatnonzero(per_joint > RESOLVABLE_PIVOT * per_joint.max()))


def _rigid(model: RobotModel) -> RobotModel:
    """``model`` without joint errors: the frames every compliance design is computed from."""
    return replace(model, compliance=None, periodic=None, backlash=None)


def compliance_for(model: RobotModel, q_rad: np.ndarray | None = None) -> Compliance:
    """A zero compliance of the kind the robot file allows: ``masses`` if it gives link masses,
    otherwise ``lumped``; joints from ``compliant_joints``, else chosen from the configurations
    ``q_rad`` (N, n) the fit will see (``default_compliant_joints``)."""
    declared = model.extra.get("compliant_joints")
    joints = tuple(int(j) - 1 for j in declared) if declared else default_compliant_joints(model, q_rad)
    return _template(model, joints)


def _template(model: RobotModel, joints: tuple[int, ...]) -> Compliance:
    """Zero coefficients on ``joints`` (motors, on the motor side), of the kind the robot file
    allows, on the side it says (``solver.joint_errors.error_side``)."""
    side = error_side(model)
    t = transmission(model)
    firsts = None
    if side == "motor" and t is not None:
        inverse = np.linalg.inv(t)
        firsts = tuple(int(np.flatnonzero(np.abs(inverse[:, k]) > COUPLING_EPS).min()) for k in joints)
    links = model.extra.get("links")
    if links:
        mass = np.array([float(link["mass"]) for link in links])
        com = np.array([[float(v) for v in link.get("com", (0, 0, 0))] for link in links])
        return Compliance("masses", joints, np.zeros(len(joints)), mass, com, side, firsts)
    n = model.n_joints
    count = sum(4 * (n - f) for f in (joints if firsts is None else firsts))
    return Compliance("lumped", joints, np.zeros(count), side=side, first_bodies=firsts)
