"""Every message the cell publishes on Zenoh and records to MCAP, each defined once.

Key expression = MCAP topic = ``kincell/<cell>/<TOPIC>`` (DESIGN.md). Payloads are JSON; each
dataclass's JSON Schema (``schema_of``) is what its MCAP channel carries. The 3-D and log topics use
Foxglove's own schemas (``cell.record.segments.FOXGLOVE_SCHEMAS``).
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, TypeVar

from pydantic import TypeAdapter

# topic suffixes under kincell/<cell>/
JOINTS = "robot/joints"
MEASUREMENT = "tracker/measurement"
EVENT = "campaign/event"
PROGRESS = "campaign/progress"
LOG = "log"
TF = "tf"
SCENE = "scene"
ACK = "recorder/ack"           # the recorder's durable acknowledgements
CMD = "cmd"                    # cmd/start, cmd/pause, ... queryables of the daemon
ALIVE = "alive"                # the daemon's liveliness token


@dataclass(frozen=True)
class JointsMessage:
    """The arm at rest at a configuration, as its encoders read."""

    campaign: str
    pose: int                       # configuration id of the plan
    target_deg: list[float]
    joints_deg: list[float]
    timestamp_ns: int


@dataclass(frozen=True)
class MeasurementMessage:
    """One SMR reading: the record from which measurements.csv and resume are rebuilt."""

    campaign: str
    pose: int
    smr: int                        # 1-based
    attempt: int
    joints_deg: list[float]
    xyz_mm: list[float]             # tracker frame
    sigma_mm: float
    predicted_mm: list[float]       # where the cell aimed the tracker
    prediction_error_mm: float      # |xyz - predicted|: how good the cell's model was
    search_radius_mm: float
    duration_s: float               # the tracker's time, search included (simulated time in a sim)
    timestamp_ns: int

    @property
    def key(self) -> str:
        return f"{self.pose}/{self.smr}"


@dataclass(frozen=True)
class AckMessage:
    """The recorder made ``key`` (``pose/smr``) durable in ``segment``."""

    campaign: str
    key: str
    segment: str


@dataclass(frozen=True)
class EventMessage:
    """Something that happened to the campaign, for people and for resume.

    kinds: started, resumed, announce (where to record, repeated while acks are missing),
    pose_done, smr_failed (one attempt), smr_skipped (retries ran out), pose_skipped, robot_fault,
    paused, finished, aborted, solved, stopped, recorder_error.
    """

    campaign: str
    kind: str
    detail: str
    timestamp_ns: int
    pose: int | None = None
    smr: int | None = None
    attempt: int | None = None
    reason: str | None = None       # a failure kind (beam_broken, not_found, ...) or fault code
    directory: str | None = None    # the campaign directory (started / resumed / announce)
    plan_fingerprint: str | None = None

    @property
    def key(self) -> str:
        return f"e/{self.kind}/{self.pose}/{self.smr}/{self.attempt}"


@dataclass(frozen=True)
class ProgressMessage:
    campaign: str
    state: str                      # running, paused, finished, aborted, solving, idle
    done: int                       # configurations finished (measured or skipped)
    total: int
    measured: int                   # SMR readings durable
    skipped: int                    # configurations skipped
    retries: int
    elapsed_s: float
    eta_s: float | None
    timestamp_ns: int


T = TypeVar("T")
MESSAGE_TYPES: dict[str, type] = {JOINTS: JointsMessage, MEASUREMENT: MeasurementMessage,
                                  EVENT: EventMessage, PROGRESS: ProgressMessage, ACK: AckMessage}


def to_dict(message: Any) -> dict:
    """The payload of a message (fields are plain JSON types, so no deep copy is needed)."""
    return {f.name: getattr(message, f.name) for f in dataclasses.fields(message)}


def from_dict(cls: type[T], data: dict) -> T:
    """``cls`` from a payload; unknown fields (newer writers) are ignored, missing ones fail."""
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in data.items() if k in names})


def schema_name(cls: type) -> str:
    return f"kincell.{cls.__name__}"


@lru_cache(maxsize=None)
def _schema_text(cls: type) -> str:
    schema = TypeAdapter(cls).json_schema()
    schema["title"] = schema_name(cls)
    return json.dumps(schema, sort_keys=True)


def schema_of(cls: type) -> dict:
    """JSON Schema of a message dataclass, as its MCAP channel stores it (a fresh copy)."""
    return json.loads(_schema_text(cls))
