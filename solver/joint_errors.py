"""Joint-space error terms: what the geometric model cannot see, as a correction of the readings.

Every term says the true joint angles differ from the readings by dq = Phi(q, approach) c, linear
in its coefficients c: the chain is walked at q + dq (``solver.kinematics``), and d p / d c is
(d p / d q_i) Phi_i, exact. Each term is one parameter block of ``ParameterLayout``
(``comp.*``, ``per.*``, ``bl.*``), in that order; a model holds any combination.

- ``Compliance`` (``solver.compliance``): gravity deflection, Phi from the frames at the readings.
- ``Periodic``: first and second harmonics of a joint's angle, dq_i = s1 sin x + c1 cos x +
  s2 sin 2x + c2 cos 2x, the usual model of gear and encoder eccentricity (one revolution of
  the output, or of a gear stage, per period). Over a small range cos x is nearly constant and
  indistinguishable from the theta offset; pivoted QR then holds what the data cannot separate.
  ``harmonics=1`` keeps the first harmonic only (model part ``periodic1``): on cable- and
  gear-driven arms the eccentricity is mostly once per revolution, and the second harmonic's
  columns then add variance and no accuracy.
- ``Backlash``: play in gears and cables, dq_i = h_i * ramp(x_i - x_from_i), where x_from is where
  the joint came from (the approach). h_i is half the play, signed: a joint that lags behind its
  encoder (the usual case) has h_i < 0. ``ramp(d) = clip(d / BACKLASH_RAMP_RAD, -1, 1)``: a joint
  that did not move gets no correction (its direction is unknown), and a move within encoder
  jitter (a re-visit of the same configuration, a retry) counts only in part instead of flipping
  the sign on noise. Any real move takes up the play fully: a reversal shorter than the play
  itself (which would leave the joint inside its dead band) is not modelled; calibration plans
  move much farther, and a wider ramp costs accuracy on the rare short moves of random plans.

Coupled drives: a robot file may declare ``transmission`` (motor angles m = T q, n x n,
invertible). A term then acts on the motors when the robot file says ``joint_errors_on: motor``
(the default with a transmission): its design is built from the motor angles m = T q (and the
motor approach T q_from) and maps back to the joints, dq = T^-1 dm. A motor-side compliance
bends each motor's gear under the torque the motor carries, tau_m = T^-T tau (``solver.compliance``).

Coefficients of periodic and backlash terms are angles (radians inside, degrees in files, one
milliradian as the scaling unit), like every other angle of the layout.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Literal

import numpy as np

from solver.frames import ChainFrames
from solver.model import RobotModel

if TYPE_CHECKING:
    from typing_extensions import Self      # typing's own from Python 3.11

Side = Literal["joint", "motor"]
SIDES: tuple[str, ...] = ("joint", "motor")
HARMONICS = ("s1", "c1", "s2", "c2")
# A move this long or longer takes up the play fully; shorter moves count in proportion
# (0.01 deg: tens of encoder counts, far below the play of any gear and any move a plan makes).
BACKLASH_RAMP_RAD = math.radians(0.01)
ANGLE_UNIT = 1e-3            # rad: the scaling unit of an angular coefficient (as ANGLE_SCALE)


def transmission(model: RobotModel) -> np.ndarray | None:
    """The robot file's transmission T (n, n), motor = T @ joint, or None."""
    t = model.extra.get("transmission")
    return None if t is None else np.asarray(t, dtype=float)


def error_side(model: RobotModel) -> Side:
    """Where the robot file's joint-error terms act: ``joint_errors_on``, else motor with a
    transmission and joint without."""
    side = model.extra.get("joint_errors_on")
    if side is None:
        return "motor" if "transmission" in model.extra else "joint"
    return "motor" if side == "motor" else "joint"


def _on_side(model: RobotModel, side: Side, x: np.ndarray) -> np.ndarray:
    """Angles (N, n) on ``side``: the joints themselves, or the motors T @ q."""
    t = transmission(model)
    return x if side == "joint" or t is None else x @ t.T


def _to_joints(model: RobotModel, side: Side, phi: np.ndarray) -> np.ndarray:
    """A design (N, n, C) on ``side`` as joint deflections: dq = T^-1 dm on the motor side."""
    t = transmission(model)
    if side == "joint" or t is None:
        return phi
    return np.einsum("ij,njc->nic", np.linalg.inv(t), phi)


class _AngularTerm:
    """What periodic and backlash terms share: angles (one milliradian weighs as one unit), no
    frames needed, coefficients replaced whole."""

    angular = True
    needs_frames = False

    def scale(self) -> float:
        return ANGLE_UNIT

    def with_coefficients(self, values: np.ndarray) -> Self:
        return replace(self, coefficients=np.asarray(values, dtype=float))  # type: ignore[type-var]


@dataclass(frozen=True)
class Periodic(_AngularTerm):
    """The first ``harmonics`` (1 or 2) harmonics of each of ``joints`` (0-based) on ``side``."""

    joints: tuple[int, ...]
    coefficients: np.ndarray                 # in ``names`` order: s1, c1[, s2, c2] per joint
    side: Side = "joint"
    harmonics: int = 2

    prefix = "per"

    @property
    def per_joint(self) -> int:
        """Coefficients per joint: sin and cos of each harmonic."""
        return 2 * self.harmonics

    def names(self, n_joints: int) -> list[str]:
        tag = "m" if self.side == "motor" else "j"
        return [f"per.{tag}{i + 1}.{h}" for i in self.joints for h in HARMONICS[:self.per_joint]]

    def joint_design(self, model: RobotModel, frames: ChainFrames | None, q: np.ndarray,
                     approach: np.ndarray) -> np.ndarray:
        """Phi (N, n, w k), w = 2 per harmonic: each joint's harmonics deflect it (or, on the
        motor side, its motor)."""
        x = _on_side(model, self.side, q)[:, list(self.joints)]          # (N, k)
        joints = np.asarray(self.joints, dtype=int)
        w = self.per_joint
        phi = np.zeros((q.shape[0], model.n_joints, w * joints.size))
        waves = [np.sin(x), np.cos(x), np.sin(2 * x), np.cos(2 * x)][:w]
        cols = w * np.arange(joints.size)[:, None] + np.arange(w)        # (k, w)
        phi[:, joints[:, None], cols] = np.stack(waves, axis=2)          # (N, k, w)
        return _to_joints(model, self.side, phi)


@dataclass(frozen=True)
class Backlash(_AngularTerm):
    """A hysteresis h_i per joint of ``joints`` (0-based) on ``side``: dq_i = h_i ramp(x_i - x_from_i)."""

    joints: tuple[int, ...]
    coefficients: np.ndarray                 # rad, in ``names`` order
    side: Side = "joint"

    prefix = "bl"

    def names(self, n_joints: int) -> list[str]:
        tag = "m" if self.side == "motor" else "j"
        return [f"bl.{tag}{i + 1}" for i in self.joints]

    def joint_design(self, model: RobotModel, frames: ChainFrames | None, q: np.ndarray,
                     approach: np.ndarray) -> np.ndarray:
        """Phi (N, n, k): the approach direction of each joint (motor), ramped for tiny moves."""
        joints = np.asarray(self.joints, dtype=int)
        moved = _on_side(model, self.side, q) - _on_side(model, self.side, approach)
        phi = np.zeros((q.shape[0], model.n_joints, joints.size))
        phi[:, joints, np.arange(joints.size)] = direction(moved[:, joints])
        return _to_joints(model, self.side, phi)


def direction(moved_rad: np.ndarray) -> np.ndarray:
    """The backlash design of a move: clip(d / BACKLASH_RAMP_RAD, -1, 1) (0 for no move)."""
    return np.clip(np.asarray(moved_rad, dtype=float) / BACKLASH_RAMP_RAD, -1.0, 1.0)


def periodic_for(model: RobotModel, harmonics: int = 2) -> Periodic:
    """Zero harmonics (the first ``harmonics``) on every joint (or motor), on the robot file's side."""
    if harmonics not in (1, 2):
        raise ValueError(f"harmonics must be 1 or 2, not {harmonics}")
    n = model.n_joints
    return Periodic(tuple(range(n)), np.zeros(2 * harmonics * n), error_side(model), harmonics)


def backlash_for(model: RobotModel) -> Backlash:
    """Zero hysteresis on every joint (or motor), on the robot file's side."""
    n = model.n_joints
    return Backlash(tuple(range(n)), np.zeros(n), error_side(model))


def design(model: RobotModel, q: np.ndarray, approach: np.ndarray | None,
           frames: ChainFrames | None = None) -> np.ndarray:
    """Phi (N, n, C) of all the model's terms, columns in layout order (``layout.joint_errors``);
    ``frames``: the (deflection-free) frames at ``q``, needed by compliance. ``approach`` None:
    each configuration approached from itself (no backlash information)."""
    approach = q if approach is None else np.broadcast_to(approach, q.shape)
    parts = [t.joint_design(model, frames, q, approach) for t in model.joint_errors]
    return np.concatenate(parts, axis=2) if parts else np.zeros((q.shape[0], model.n_joints, 0))
