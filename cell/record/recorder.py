"""The recorder: everything on ``kincell/<cell>/**`` into the campaign's MCAP segments.

Measurements and campaign events are the durable record: each is flushed and fsynced before the
recorder publishes its acknowledgement on ``recorder/ack``; the sequencer moves on only then.
Everything else (joints, progress, tf, scene, log) is written without waiting for the disk.

The recorder learns where to write from the sequencer's ``started`` / ``resumed`` / ``announce``
events (they carry the campaign directory), so it runs the same in the cell's process (the
default) or as its own process (``cell record``), and a recorder restarted mid-campaign picks up
at the next announcement — the sequencer repeats it while acknowledgements are missing.
Each recorder run on a campaign writes a new segment; resume reads them all.
"""
from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

from cell.record import messages as msg
from cell.record.foxglove import FOXGLOVE_SCHEMAS
from cell.record.segments import LogWriteError, SegmentWriter

log = logging.getLogger(__name__)

FOXGLOVE_TOPICS = {msg.TF: "foxglove.FrameTransforms", msg.SCENE: "foxglove.SceneUpdate",
                   msg.LOG: "foxglove.Log"}
DURABLE_TOPICS = (msg.MEASUREMENT, msg.EVENT)


class Recorder:
    """Subscribes on ``bus`` and records; ``close()`` ends the open segment cleanly."""

    def __init__(self, bus: Any, segment_options: dict | None = None) -> None:
        self._bus = bus
        self._prefix = bus.prefix + "/"
        self._options = segment_options or {}
        self._lock = threading.Lock()
        self._writer: SegmentWriter | None = None
        self._directory: Path | None = None
        self._durable_keys: set[str] = set()
        self._error: LogWriteError | None = None
        self._subscription = bus.subscribe("**", self._on_sample)

    @property
    def segment(self) -> Path | None:
        return None if self._writer is None else self._writer.path

    def close(self) -> None:
        with self._lock:
            self._close_segment()
        undeclare = getattr(self._subscription, "undeclare", None)
        if undeclare:
            undeclare()

    # ------------------------------------------------------------------------ receiving
    def _on_sample(self, key: str, message: dict) -> None:
        topic = key[len(self._prefix):] if key.startswith(self._prefix) else key
        if topic == msg.ACK or topic.startswith(msg.CMD + "/"):
            return                                    # our own acks; commands are not data
        kind = message.get("kind") if topic == msg.EVENT else None
        kind = kind if isinstance(kind, str) else None   # a stray payload's list is no kind
        with self._lock:
            if kind in msg.OPENING_EVENTS:
                self._open_for(message)
            if self._writer is None:
                return                                # nothing announced yet: not a campaign's data
            if topic in DURABLE_TOPICS:
                self._write_durable(key, topic, message)
            else:
                self._write(key, topic, message, durable=False)
            if kind in msg.CLOSING_EVENTS:
                self._close_segment()

    def _open_for(self, event: dict) -> None:
        directory = event.get("directory")
        if not directory:
            return
        directory = Path(directory)
        if self._writer is not None and self._directory == directory:
            return
        self._close_segment()
        self._writer = SegmentWriter.create_next(
            directory / "log", metadata={"campaign": {"campaign": str(event.get("campaign", "")),
                                                       "plan_fingerprint": str(event.get("plan_fingerprint", ""))}},
            **self._options)
        self._directory = directory
        self._durable_keys.clear()
        self._error = None
        log.info("recording %s", self._writer.path)

    def _write_durable(self, key: str, topic: str, message: dict) -> None:
        ack_key = _ack_key(topic, message)
        if ack_key in self._durable_keys:            # a repeat after a lost ack: just ack again
            self._ack(message, ack_key)
            return
        if self._write(key, topic, message, durable=True):
            self._durable_keys.add(ack_key)
            self._ack(message, ack_key)

    def _write(self, key: str, topic: str, message: dict, durable: bool) -> bool:
        assert self._writer is not None
        if self._error is not None:
            return False
        if topic in FOXGLOVE_TOPICS:
            schema_name, schema = FOXGLOVE_TOPICS[topic], FOXGLOVE_SCHEMAS[FOXGLOVE_TOPICS[topic]]
        elif topic in msg.MESSAGE_TYPES:
            cls = msg.MESSAGE_TYPES[topic]
            schema_name, schema = msg.schema_name(cls), msg.schema_of(cls)
        else:
            schema_name, schema = "kincell.Any", {"type": "object"}
        try:
            self._writer.write(key, message, time.time_ns(), durable=durable,
                               schema_name=schema_name, schema=schema)
            return True
        except LogWriteError as err:
            # A full disk must pause the campaign, not corrupt it: stop acknowledging and say why.
            self._error = err
            log.error("recording failed: %s", err)
            self._bus.publish(msg.EVENT, msg.to_dict(msg.EventMessage(
                campaign=str(message.get("campaign", "")), kind=msg.EventKind.RECORDER_ERROR,
                detail=f"cannot write {self._writer.path}: {err}", timestamp_ns=time.time_ns(),
                reason="disk_full" if err.errno in (28, 27) else "write_failed")))
            return False

    def _ack(self, message: dict, ack_key: str) -> None:
        assert self._writer is not None
        self._bus.publish(msg.ACK, msg.to_dict(msg.AckMessage(
            campaign=str(message.get("campaign", "")), key=ack_key, segment=self._writer.path.name)))

    def _close_segment(self) -> None:
        if self._writer is not None:
            try:
                self._writer.close()
            except OSError as err:
                log.error("closing %s: %s", self._writer.path, err)
            self._writer = None
            self._directory = None


def _ack_key(topic: str, message: dict) -> str:
    """The key a durable message is acknowledged under (its dataclass's ``key``)."""
    if topic == msg.MEASUREMENT:
        return msg.from_dict(msg.MeasurementMessage, message).key
    return msg.from_dict(msg.EventMessage, message).key
