"""The campaign directory (docs/design.md) and what its MCAP record says has been done.

    <campaign>/plan.yaml          frozen copy of the plan (its robot model beside it)
    <campaign>/robot.yaml         the plan's robot model, frozen with it
    <campaign>/run.yaml           the run options it was created with (cell.intent.RunOptions)
    <campaign>/cell.yaml          the cell config it was created with (run.yaml has its fingerprint)
    <campaign>/campaign.yaml      id, cell, state, segments (informational; MCAP is the record)
    <campaign>/campaign.lock      flock'ed by the one process driving it: {pid, host, since}
    <campaign>/log/NNNN.mcap      one segment per sequencer run
    <campaign>/measurements.csv   exported from the segments
    <campaign>/calibration.yaml   the solver's result
    <campaign>/report/            the report

Progress is rebuilt from the segments alone: a measurement counts once it is in a segment,
acknowledged or not (the recorder fsyncs before it acknowledges, so every acknowledged one is),
and passes its integrity check: a damaged record is left out, so resume measures it again, and
is listed (``CampaignRecord.damaged``) for ``cell resume`` and the report.

A campaign directory exists complete or not at all: it is built beside its final name, fsynced
(every file and directory) and renamed into place, so a kill or a power cut during creation
leaves nothing ``cell run`` or ``cell resume`` would trip over (at most a hidden
``.<name>.creating-*`` folder, which nothing reads).
"""
from __future__ import annotations

import datetime as dt
import errno
import fcntl
import json
import logging
import os
import shutil
import secrets
import socket
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import yaml

from cell.record import messages as msg
from cell.states import FINAL, CampaignState
from cell.record.segment_reader import DamagedRecord, SegmentContents, list_segments, read_segment
from cell.record.segment_writer import default_reserve
from cell.plan import Plan, load_plan
from solver.errors import InputError
from solver.fileio import fsync_directory, write_text_atomic
from solver.yamlio import load_located
from solver.measurements import Measurements, in_order_approach, measurements_csv

log = logging.getLogger(__name__)

LOCK_FILE = "campaign.lock"
INFO_FILE = "campaign.yaml"
FINISHED = CampaignState.FINISHED


def read_campaign_info(directory: Path) -> dict[str, Any]:
    """``directory``'s campaign.yaml: the one reader of that file kind (the store, the archive,
    the record server). Through the one YAML loader (``solver.yamlio``: bounded, no aliases,
    errors located); a mapping whose ``state``, where present, is a ``CampaignState``. A missing
    file is ``{}`` (a campaign being created has none yet); anything else is an InputError
    naming the file and line."""
    path = Path(directory) / INFO_FILE
    if not path.exists():
        return {}
    doc = load_located(path)
    if doc.data is None:
        return {}
    if not isinstance(doc.data, dict):
        raise doc.error("campaign.yaml is a mapping (id, cell, state, segments, ...)")
    state = doc.data.get("state")
    if state is not None and state not in CampaignState._value2member_map_:
        raise doc.error(f"state {state!r} is not a campaign state "
                        f"({', '.join(s.value for s in CampaignState)})", "state")
    return doc.data


class CampaignLock:
    """The exclusive right to drive a campaign: ``flock`` on its lock file, held while the
    process lives (the kernel drops it when the process dies, so a SIGKILL never wedges a
    campaign); the file says who holds it, for the refusal of a second driver."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._fd: int | None = None

    def acquire(self, directory_for_errors: Path, claim: bool = True) -> "CampaignLock":
        """Take the lock; ``claim``: also write who holds it. Without, the file is left as it
        was (a driver that may still refuse, e.g. a resume of a finished campaign, changes
        nothing) until ``claim()``."""
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EACCES):
                raise
            raise InputError(directory_for_errors, f"is driven by another process ({self.holder()}); "
                             "one campaign has one driver: stop that one first") from None
        self._fd = fd
        if claim:
            self.claim()
        return self

    def claim(self) -> None:
        """Say in the lock file who holds the lock (for a second driver's refusal)."""
        assert self._fd is not None, "claim() needs the lock held"
        holder = {"pid": os.getpid(), "host": socket.gethostname(),
                  "since": dt.datetime.now().isoformat(timespec="seconds")}
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, (json.dumps(holder) + "\n").encode(), 0)

    def holder(self) -> str:
        try:
            h = json.loads(self.path.read_text(encoding="utf-8"))
            return f"pid {h['pid']} on {h['host']} since {h['since']}"
        except (OSError, ValueError, KeyError, TypeError):
            return "holder unknown"

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)           # closing the descriptor drops the flock
            self._fd = None


@dataclass
class CampaignRecord:
    """What the segments hold: each (pose, smr) reading once, and the configurations finished.
    ``damaged``: durable records that failed their integrity check (left out of everything else);
    ``unverified_segments``: segments written before seals existed, read without a check."""

    readings: dict[tuple[int, int], msg.MeasurementMessage] = field(default_factory=dict)
    done_poses: set[int] = field(default_factory=set)         # every SMR read or given up on
    skipped: dict[int, str] = field(default_factory=dict)      # pose -> reason
    skipped_smrs: dict[tuple[int, int], str] = field(default_factory=dict)
    fingerprints: set[str] = field(default_factory=set)
    segments: list[str] = field(default_factory=list)
    incomplete_segments: list[str] = field(default_factory=list)
    retries: int = 0
    finished: bool = False
    aborted: bool = False                                       # an aborted event is in a segment
    damaged: list[DamagedRecord] = field(default_factory=list)
    unverified_segments: list[str] = field(default_factory=list)
    # every started / resumed event that says who the devices were, in record order:
    # (kind, timestamp_ns, {"robot": DeviceIdentity.to_dict(), "tracker": ...})
    openings: list[tuple[str, int, dict[str, Any]]] = field(default_factory=list)
    # every started / resumed event that says which software ran it: (kind, timestamp_ns, label)
    software: list[tuple[str, int, str]] = field(default_factory=list)


def device_identities(record: CampaignRecord) -> list[tuple[str, dict[str, Any]]]:
    """Who the devices of ``record``'s runs were: ``(when, devices)`` with ``when`` the opening
    event's kind and UTC time (``"started 2026-12-24T01:40:00Z"``) and ``devices`` its
    ``{"robot": ..., "tracker": ...}`` (``DeviceIdentity.to_dict()`` each).

    One entry per change, oldest first, each named by the first run that saw those devices: one
    entry when every run saw the same devices, several when they changed between runs (a
    tracker swapped between a run and its resume); the last entry is always the latest devices.
    A run whose devices are those of the run before adds nothing. Empty for a record whose
    events predate device identities."""
    found: list[tuple[str, dict[str, Any]]] = []
    previous: dict[str, Any] | None = None
    for kind, timestamp_ns, devices in record.openings:
        when = f"{kind} {dt.datetime.fromtimestamp(timestamp_ns / 1e9, dt.timezone.utc):%Y-%m-%dT%H:%M:%SZ}"
        if devices != previous:
            found.append((when, devices))
            previous = devices
    return found


def read_record(log_dir: Path, n_smrs: int,
                segments: Sequence[tuple[Path, SegmentContents]] | None = None) -> CampaignRecord:
    """The record of the segments in ``log_dir`` for a robot with ``n_smrs`` SMRs; ``segments``:
    those segments already read (path, contents), so a caller that reads them once for more than
    the record (the report) does not parse them again."""
    record = CampaignRecord()
    finished_in = damaged_in = -1            # the last segment with a finished event / damage
    read = segments if segments is not None else ((p, read_segment(p)) for p in list_segments(log_dir))
    for index, (path, contents) in enumerate(read):
        record.segments.append(path.name)
        if not contents.complete:
            record.incomplete_segments.append(path.name)
        damaged = [d for d in contents.damaged if d.durable]
        if damaged:
            record.damaged.extend(damaged)
            damaged_in = index
        durable_topics = ("/" + msg.MEASUREMENT, "/" + msg.EVENT)
        if not contents.sealed and any(m.topic.endswith(durable_topics) for m in contents.messages):
            record.unverified_segments.append(path.name)
            log.warning("%s has no seals (written before record integrity): read unverified", path)
        # the segment's metadata (fsynced when it opened) names the plan even before any event
        for name, values in contents.metadata:
            if name == "campaign" and values.get("plan_fingerprint"):
                record.fingerprints.add(values["plan_fingerprint"])
        for m in contents.messages:
            try:
                parsed = (msg.from_dict(msg.MeasurementMessage, m.message) if m.topic.endswith("/" + msg.MEASUREMENT)
                          else msg.from_dict(msg.EventMessage, m.message) if m.topic.endswith("/" + msg.EVENT)
                          else None)
            except (TypeError, ValueError) as err:   # sealed records verified; this is an unsealed one
                log.warning("%s: a record on %s does not read as its message (%s): left out", path, m.topic, err)
                continue
            if isinstance(parsed, msg.MeasurementMessage):
                reading = parsed
                record.readings.setdefault((reading.pose, reading.smr), reading)
            elif isinstance(parsed, msg.EventMessage):
                event = parsed
                if event.plan_fingerprint:
                    record.fingerprints.add(event.plan_fingerprint)
                if event.kind in (msg.EventKind.STARTED, msg.EventKind.RESUMED) and isinstance(event.devices, dict):
                    record.openings.append((event.kind.value, event.timestamp_ns, event.devices))
                if event.kind in (msg.EventKind.STARTED, msg.EventKind.RESUMED) and isinstance(event.software, str):
                    record.software.append((event.kind.value, event.timestamp_ns, event.software))
                if event.kind is msg.EventKind.SMR_SKIPPED and event.pose is not None and event.smr is not None:
                    record.skipped_smrs[(event.pose, event.smr)] = event.detail
                if event.kind is msg.EventKind.SMR_FAILED:
                    record.retries += 1
                if event.kind is msg.EventKind.FINISHED:
                    finished_in = index
                if event.kind is msg.EventKind.ABORTED:
                    record.aborted = True
    # a damaged record must be measured again: the campaign is finished only by a later run
    record.finished = finished_in > damaged_in
    # a configuration is done when each SMR was read or given up on; skipped if none was read
    poses = {p for p, _ in record.readings} | {p for p, _ in record.skipped_smrs}
    for pose in poses:
        states = [(pose, s) in record.readings or (pose, s) in record.skipped_smrs for s in range(1, n_smrs + 1)]
        if all(states):
            record.done_poses.add(pose)
            if not any((pose, s) in record.readings for s in range(1, n_smrs + 1)):
                record.skipped[pose] = "; ".join(record.skipped_smrs[(pose, s)] for s in range(1, n_smrs + 1))
    return record


def measurements_of(readings: Sequence[msg.MeasurementMessage]) -> Measurements:
    """The solver's ``Measurements`` of ``readings``, in their order (SMRs 0-based, joints in
    radians): what the sequencer refits on and what measurements.csv is exported from.

    The approach is the recorded one (the joints the sequencer read where the arm stood before
    the move: ``Sequencer._approach``); a reading recorded without it (an older record) is taken
    to be in measurement order (``in_order_approach``), and then the data's approach is inferred,
    not recorded (``Measurements.approach_recorded``). A pose whose SMRs were read in two
    sessions (a resumed campaign, a reading measured again) keeps the approach of its earliest
    reading; the sequencer approaches a configuration the same way each time (``Sequencer``)."""
    pose = np.array([r.pose for r in readings], dtype=int)
    q = np.radians(np.array([r.joints_deg for r in readings], dtype=float))
    approach = in_order_approach(pose, q)
    has = np.array([r.approach_deg is not None for r in readings], dtype=bool)
    if has.any():
        approach[has] = np.radians([r.approach_deg for r in readings if r.approach_deg is not None])
    if len(pose):
        by_time = np.lexsort((np.array([r.timestamp_ns for r in readings], dtype=np.int64), pose))
        ids, first = np.unique(pose[by_time], return_index=True)
        # each distinct pose's earliest reading, then every reading of it takes that approach
        approach = approach[by_time[first]][np.searchsorted(ids, pose)]
        has = has[by_time[first]]
    return Measurements(pose=pose, smr=np.array([r.smr - 1 for r in readings], dtype=int), q=q,
                        xyz=np.array([r.xyz_mm for r in readings], dtype=float), approach=approach,
                        approach_recorded=bool(has.all()))


def measured_holdout(plan: Plan, data: Measurements) -> list[int]:
    """The plan's held-out configurations that gave readings, in plan order: the validation set
    of a campaign's calibration (the others cannot validate anything)."""
    measured = set(data.pose.tolist())
    return [int(h) for h in plan.spec.holdout if int(h) in measured]


class CampaignStore:
    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory)
        self._lock: CampaignLock | None = None

    def lock(self, claim: bool = True) -> None:
        """Take the campaign's exclusive lock (InputError naming the holder if another process
        has it); ``release()`` or the process's end gives it back. ``claim=False``: leave the
        lock file untouched until ``claim()`` (checks that may still refuse come between)."""
        if self._lock is None:
            self._lock = CampaignLock(self.directory / LOCK_FILE).acquire(self.directory, claim=claim)

    def claim(self) -> None:
        """Write this process into the lock file of the lock it holds."""
        assert self._lock is not None, "claim() needs lock()"
        self._lock.claim()

    def release(self) -> None:
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    @property
    def log_dir(self) -> Path:
        return self.directory / "log"

    @property
    def plan_path(self) -> Path:
        return self.directory / "plan.yaml"

    @property
    def id(self) -> str:
        return self.directory.name

    @classmethod
    def create(cls, plan: Plan, directory: Path | None, cell: str, run_options: str,
               config_text: bytes) -> "CampaignStore":
        """A new campaign directory with the plan, its robot, the run options (``run_options``,
        run.yaml's text) and the cell config (``config_text``) frozen in it, locked by this
        process. Built beside its final name, every file and directory of it fsynced, then
        renamed into place, so it exists complete and durable or not at all. Refuses to reuse a
        campaign or a directory holding anything, and a place where it cannot be made (read-only,
        no permission, too little free space to record anything): an ``InputError`` naming the
        path, with nothing left behind."""
        if directory is None:
            stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
            directory = Path("campaigns") / f"{plan.path.stem}-{stamp}"
        directory = Path(directory)
        if directory.is_symlink():
            raise InputError(directory, "is a symbolic link; name a new campaign directory")
        if directory.exists() and not directory.is_dir():
            raise InputError(directory, "exists and is not a directory; name a new campaign directory")
        if (directory / "plan.yaml").exists() or (directory / "log").exists():
            raise InputError(directory, "already holds a campaign; continue it with `cell resume`")
        if directory.is_dir() and any(directory.iterdir()):
            raise InputError(directory, "is not empty; name a new campaign directory")
        made = [p for p in directory.parents if not p.exists()]      # parents this creation makes
        building = directory.parent / f".{directory.name}.creating-{os.getpid()}-{secrets.token_hex(4)}"
        store = cls(building)
        try:
            with _refused_as_input(directory):
                _check_room(next(p for p in directory.parents if p not in made))
                directory.parent.mkdir(parents=True, exist_ok=True)
                building.mkdir()                   # (the umask applies, as to the final directory)
                store.lock()                       # the lock file's inode moves with the rename
                (building / "log").mkdir()
                robot_src = (plan.path.parent / plan.spec.robot).resolve()
                shutil.copyfile(robot_src, building / "robot.yaml")
                frozen = yaml.safe_load(plan.text)
                frozen["robot"] = "robot.yaml"    # the copy names the robot beside it
                write_text_atomic(building / "plan.yaml", f"# frozen copy of {plan.path} for campaign {directory.name}\n"
                                  + yaml.safe_dump(frozen, sort_keys=False))
                write_text_atomic(building / "run.yaml", run_options)
                (building / "cell.yaml").write_bytes(config_text)     # the config's own bytes
                store.directory = building
                store.write_info(cell, CampaignState.CREATED, id_=directory.name, plan_fingerprint=plan.fingerprint())
                _fsync_tree(building)              # every file's data and every entry, before it is visible
                os.rename(building, directory)     # replaces an empty directory of that name, atomically
                fsync_directory(directory.parent)
        except BaseException:
            store.release()
            shutil.rmtree(building, ignore_errors=True)
            for parent in made:                    # deepest first; only what stayed empty
                with suppress(OSError):
                    parent.rmdir()
            raise
        store.directory = directory
        return store

    def check_plan(self, plan: Plan, record: CampaignRecord | None = None) -> None:
        """Refuse a plan that differs from the one the campaign started with: the fingerprint in
        the segments (their metadata and started events), or, before the first segment reached
        the disk, the one campaign.yaml was created with."""
        record = record or self.record(plan)
        known = set(record.fingerprints) or {f for f in [self.info().get("plan_fingerprint")] if f is not None}
        now = plan.fingerprint()
        others = known - {now}
        if others:
            raise InputError(plan.path, "the plan differs from the one this campaign was started with "
                             f"(fingerprint {sorted(others)[0]} recorded, {now} now); a changed plan "
                             "needs a new campaign")

    def plan(self) -> Plan:
        return load_plan(self.plan_path)

    def info(self) -> dict[str, Any]:
        return read_campaign_info(self.directory)

    def write_info(self, cell: str, state: CampaignState, id_: str | None = None, **extra: object) -> bool:
        """Update campaign.yaml (what a person reads, and the state a finished campaign keeps;
        keys written before are kept). A final state (``finished``, ``aborted``) is never
        overwritten by another.

        Best effort once the file exists: it is informational (resume reads the segments), and
        the pause that a full disk causes must not fail for want of room to say so. A failed
        update keeps the previous file whole (atomic write), is logged, and returns False. The
        first write, when the campaign is created, must succeed: it holds the plan fingerprint
        until the first segment does."""
        path = self.directory / INFO_FILE
        state = CampaignState(state)
        current = self.state()
        if current in FINAL and state is not current:
            return True
        segments = [p.name for p in list_segments(self.log_dir)] if self.log_dir.exists() else []
        info = {**self.info(), "id": id_ or self.id, "cell": cell, "state": state.value, "segments": segments,
                "updated": dt.datetime.now().isoformat(timespec="seconds"), **extra}
        text = "# informational; the MCAP segments in log/ are the record\n" + yaml.safe_dump(info, sort_keys=False)
        if not path.exists():
            write_text_atomic(path, text)
            return True
        try:
            write_text_atomic(path, text)
        except OSError as err:
            log.error("cannot update %s to state %r (%s); it keeps the previous state, the "
                      "segments in log/ are the record", path, state, err.strerror or err)
            return False
        return True

    def state(self) -> CampaignState | None:
        """The state campaign.yaml says (None: no file, or a state this version does not know)."""
        try:
            return CampaignState(self.info().get("state"))
        except ValueError:
            return None

    def aborted(self, record: CampaignRecord) -> bool:
        """Whether the operator aborted the campaign (its record or campaign.yaml says so, the
        latter written first): final, nothing continues it."""
        return record.aborted or self.state() is CampaignState.ABORTED

    def unfinished(self, record: CampaignRecord) -> str:
        """Why a campaign that is not ``finished()`` is not, for a refusal: its state, or, when
        campaign.yaml says finished, what its record lacks."""
        if self.aborted(record):
            return "the campaign was aborted before it finished measuring (final: nothing continues it)"
        if self.state() is CampaignState.FINISHED:
            lacks = ([f"{len(record.damaged)} damaged record(s)"] if record.damaged else []) + \
                    ([f"segment(s) cut short: {', '.join(record.incomplete_segments)}"] if record.incomplete_segments else [])
            return (f"campaign.yaml says finished, but its record is missing readings ({'; '.join(lacks)}); "
                    f"`cell resume {self.directory}` measures them again")
        state = self.info().get("state") or "interrupted"
        return f"the campaign has not finished measuring (state: {state}); continue it with `cell resume {self.directory}`"

    def finished(self, record: CampaignRecord) -> bool:
        """Whether the campaign has finished: by its record, or by campaign.yaml (written before
        the finished event is sent, and kept even if that event never reached a segment) while
        the record is intact. A record found damaged since, or cut short, is missing readings: the
        campaign is then not finished, and resume measures them again."""
        if record.finished:
            return True
        intact = not record.damaged and not record.incomplete_segments
        return intact and self.info().get("state") == FINISHED

    def record(self, plan: Plan | None = None,
               segments: Sequence[tuple[Path, SegmentContents]] | None = None) -> CampaignRecord:
        """What the segments hold (``plan``: the campaign's, if already loaded; ``segments``: the
        segments, if already read)."""
        return read_record(self.log_dir, (plan or self.plan()).robot.n_smrs, segments)

    def export_measurements(self, plan: Plan, record: CampaignRecord | None = None) -> Measurements:
        """measurements.csv from the segments, in plan order, each (pose, smr) once."""
        data, text = self.measurements_export(plan, record)
        write_text_atomic(self.directory / "measurements.csv", text)
        return data

    def measurements_export(self, plan: Plan, record: CampaignRecord | None = None) -> tuple[Measurements, str]:
        """The readings of the segments, in plan order, each (pose, smr) once, and the text of
        measurements.csv made of them: what the export writes and a solve checks the file by."""
        record = record or self.record(plan)
        order = {pid: i for i, pid in enumerate(plan.ids)}
        keys = sorted(record.readings, key=lambda k: (order.get(k[0], len(order)), k[1]))
        if not keys:
            raise InputError(self.log_dir, "no measurements recorded")
        rows = [record.readings[k] for k in keys]
        data = measurements_of(rows)
        extra = {"sigma_mm": np.array([r.sigma_mm for r in rows]),
                 "attempt": np.array([r.attempt for r in rows]),
                 "prediction_error_mm": np.array([r.prediction_error_mm for r in rows])}
        return data, measurements_csv(data, extra=extra)


# room a campaign needs beyond the record's reserve (``default_reserve``, kept for closing a
# segment): its frozen files (a few KiB) and its first segment's opening records. A disk that
# fills later pauses the campaign (docs/cell.md); a quick campaign runs on a 1 MiB disk.
ROOM_BEYOND_RESERVE = 64 * 1024


@contextmanager
def _refused_as_input(path: Path) -> Iterator[None]:
    """A file system that refuses to make the campaign (read-only, no permission, full, a file or
    a dangling symlink in the way) as the user's ``InputError`` naming ``path``: a place the
    user chose, not a fault of the cell."""
    try:
        yield
    except InputError:
        raise
    except OSError as err:
        raise InputError(path, f"cannot create the campaign here: {err.strerror or err}") from None


def _check_room(parent: Path) -> None:
    """Refuse to create a campaign where the record could not open its first segment: less free
    space than the segment writer's reserve (``default_reserve``) plus ``ROOM_BEYOND_RESERVE``.
    Otherwise the run fails at its first write and leaves a campaign that never started."""
    fd = os.open(parent, os.O_RDONLY | os.O_DIRECTORY)
    try:
        st = os.fstatvfs(fd)
        need = default_reserve(fd) + ROOM_BEYOND_RESERVE
    finally:
        os.close(fd)
    free = st.f_bavail * st.f_frsize
    if free < need:
        raise InputError(parent, f"has {free:,} bytes free; a campaign needs at least {need:,} "
                         "(the record keeps a reserve for closing its segments): free some space "
                         "or name a campaign directory on another file system")


def _fsync_tree(root: Path) -> None:
    """fsync every file and directory under ``root`` (deepest first, ``root`` last), so a new
    campaign's contents are on disk before its rename makes them visible: whatever file the
    creation writes, however it writes it."""
    for top, dirs, files in os.walk(root, topdown=False):
        for name in files:
            fd = os.open(os.path.join(top, name), os.O_RDONLY | os.O_NOFOLLOW)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_directory(Path(top))

