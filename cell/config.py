"""The cell config: which drivers run the cell, how the simulation behaves, where faults are injected.

Without ``--config`` the cell runs on the embedded default (``default_config()``, the same as
``plans/cells/sim.yaml``): simulated robot and tracker on one simulated world.

Validation uses pydantic: typed models with exact error locations, which ``LocatedYaml`` turns
into ``file:line: field:`` messages. Driver sections are open: besides ``interface`` every key is
passed to the driver as a keyword (as python-can passes ``can.Bus(interface=..., **kwargs)``), and
the driver itself rejects what it does not know.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from pydantic import BaseModel, ConfigDict, Field, FiniteFloat

from cell.record.bus import BusConfig
from solver.yamlio import LocatedYaml, load_located

if TYPE_CHECKING:
    from drivers.base import DriverSpec


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DriverConfig(BaseModel):
    """``{interface: NAME, ...driver keyword options}``."""

    model_config = ConfigDict(extra="allow", frozen=True)
    interface: str

    def spec(self) -> DriverSpec:
        from drivers.base import DriverSpec    # numpy: not loaded for `cell ctl`, which reads the bus only
        return DriverSpec(self.interface, dict(self.model_extra or {}))


class CanDrivesConfig(_Strict):
    """Simulated CiA 402 drives behind the CAN robot driver (the stand-in for the real arm)."""

    silent_node_at_move: tuple[int, int] | None = None    # (node id, move number): node drops off


class SimulationConfig(_Strict):
    """The simulated world the simulated devices share."""

    compliance: bool = False                 # gravity-induced joint deflection (unmodelled)
    length_sigma_mm: float = Field(0.5, ge=0)
    angle_sigma_deg: float = Field(0.05, ge=0)
    tracker_distance_mm: float = Field(3000.0, gt=0)
    can_drives: CanDrivesConfig | None = None
    # Maintenance, simulated: the true robot moved by {parameter name: mm, or deg for angles}
    # after the world is drawn (e.g. {j2.theta: 0.05} after a motor swap), so `cell recalibrate`
    # can be shown a robot that drifted from its baseline. Names as in docs/solver.md.
    drift: dict[str, FiniteFloat] = Field(default_factory=dict)


class RecorderConfig(_Strict):
    in_process: bool = True                  # False: a separate `cell record` process records


class CellConfig(_Strict):
    cell: str = Field("sim", pattern=r"^[A-Za-z0-9_-]+$")   # the <cell> of the Zenoh keys
    seed: int = 0                            # the simulated world and its noise
    time_scale: float = Field(0.0, ge=0)     # simulated devices' clock: 1 real time, 0 no waiting
    robot: DriverConfig = DriverConfig(interface="sim")
    tracker: DriverConfig = DriverConfig(interface="sim")
    simulation: SimulationConfig = SimulationConfig()
    bus: BusConfig = BusConfig()
    recorder: RecorderConfig = RecorderConfig()

    @property
    def simulated(self) -> bool:
        return self.robot.interface == "sim" or self.tracker.interface == "sim" or \
            self.simulation.can_drives is not None


def default_config() -> CellConfig:
    """The embedded default: everything simulated, nothing injected."""
    return CellConfig()


def config_from_yaml(doc: LocatedYaml) -> CellConfig:
    if doc.data is None:
        return default_config()
    if not isinstance(doc.data, dict):
        raise doc.error("a cell config must be a mapping")
    return doc.validate(CellConfig)


def load_config(path: str | Path | None) -> CellConfig:
    """The cell config at ``path``, or the embedded default for None."""
    if path is None:
        return default_config()
    return config_from_yaml(load_located(path))
