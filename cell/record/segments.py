"""The MCAP layer of the recorder: crash-safe segment files, reading and recovering them,
(the Foxglove message types are in cell.record.foxglove).

A segment (``<campaign>/log/NNNN.mcap``) is the durable record of one sequencer run; resume
rebuilds progress from segments alone. So the writer is built for a SIGKILL at any instant:

* unchunked MCAP: every message is a top-level record, so everything up to the last complete
  record before a cut is readable with mcap's own stream reader (a chunk would be lost whole);
* bytes reach the file only through our own ``os.write`` calls, in whole records, and a failed
  write is cut back to the last whole record, so no half-record is followed by good data;
* ``durable=True`` writes are flushed and ``os.fsync``ed before ``write`` returns: that is the
  moment the recorder may acknowledge a measurement;
* ``close()`` appends the summary/index/footer, so a cleanly stopped segment opens with
  ``mcap.reader.make_reader``; a cut one is rewritten by ``recover_segment``.
"""
from __future__ import annotations

import errno
import json
import os
import re
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Iterator, Mapping

try:
    import fcntl
except ImportError:  # not POSIX: no advisory locks, recovery then trusts the caller
    fcntl = None  # type: ignore[assignment]

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, DataEnd, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, IndexType, Writer

from cell.record.codec import decode_object, encode_json
from cell.record.foxglove import FOXGLOVE_SCHEMAS

MCAP_MAGIC = b"\x89MCAP0\r\n"
FOOTER_RECORD_SIZE = 1 + 8 + 20  # opcode, length, summary_start, summary_offset_start, crc
FOOTER_OPCODE = 0x02
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
WRITER_LIBRARY = "kincell.mcaplog"
SEGMENT_RE = re.compile(r"^(\d{4,})\.mcap$")
SEGMENT_FAMILY_RE = re.compile(r"^(\d{4,})\.mcap(?:\..+)?$")  # NNNN.mcap plus .damaged etc.
DAMAGED_SUFFIX = ".damaged"
RECOVERING_SUFFIX = ".recovering"
RECOVERY_CHUNK_SIZE = 1024 * 1024
NS_PER_S = 1_000_000_000


# --------------------------------------------------------------------------------------------
# errors and reports


class LogWriteError(OSError):
    """A segment write failed (disk full, file too large, I/O error, too little free space).

    ``recoverable`` is True when the write was refused before anything was touched (free space
    below the reserve): the writer is still usable and can be closed cleanly. Otherwise the
    writer is dead, its file has been cut back to the last whole record and is salvageable with
    ``recover_segment``; ``lost_messages`` counts buffered non-durable messages that did not
    reach the file.
    """

    def __init__(self, err: int, message: str, path: Path, *, durable_bytes: int,
                 lost_messages: int = 0, recoverable: bool = False) -> None:
        super().__init__(err, message, str(path))
        self.path = path
        self.durable_bytes = durable_bytes
        self.lost_messages = lost_messages
        self.recoverable = recoverable


class SegmentFormatError(ValueError):
    """The file is not an MCAP segment this module can read (bad magic, non-JSON channel)."""


class SegmentInUseError(RuntimeError):
    """A live SegmentWriter holds the segment (its advisory lock): it must not be recovered."""


@dataclass(frozen=True)
class SegmentMessage:
    """One logged message, decoded."""

    topic: str
    schema_name: str
    message: dict[str, Any]
    log_time_ns: int
    publish_time_ns: int
    sequence: int = 0


@dataclass(frozen=True)
class SegmentContents:
    """Everything readable in a segment, in file order.

    ``complete``: the file ends with a valid footer and opens with ``make_reader``.
    ``readable_bytes``: offset just past the last whole record that was read;
    ``trailing_bytes``: what follows it and could not be read (0 for a complete file).
    """

    path: Path
    complete: bool
    messages: tuple[SegmentMessage, ...]
    metadata: tuple[tuple[str, dict[str, str]], ...]
    file_size: int
    readable_bytes: int
    trailing_bytes: int
    error: str | None = None

    def topics(self) -> dict[str, int]:
        """Message count per topic, in order of first appearance."""
        counts: dict[str, int] = {}
        for m in self.messages:
            counts[m.topic] = counts.get(m.topic, 0) + 1
        return counts


@dataclass(frozen=True)
class RecoveryReport:
    """What ``recover_segment`` did. ``action`` is "none" (file was complete) or "recovered"."""

    path: Path
    action: str
    messages: int
    dropped_bytes: int
    damaged_path: Path | None = None
    error: str | None = None

    @property
    def nothing_to_do(self) -> bool:
        return self.action == "none"


# --------------------------------------------------------------------------------------------
# segment numbering


def list_segments(log_dir: str | Path) -> list[Path]:
    """The segments ``NNNN.mcap`` of a log directory in numeric order (0001 first)."""
    log_dir = Path(log_dir)
    if not log_dir.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in log_dir.iterdir()
             if (m := SEGMENT_RE.match(p.name)) and p.is_file()]
    return [p for _, p in sorted(found)]


def next_segment_path(log_dir: str | Path) -> Path:
    """The next free segment name: one past the highest number used by any ``NNNN.mcap*`` file
    (a ``.damaged`` copy keeps its number taken, so numbers are never reused)."""
    log_dir = Path(log_dir)
    highest = 0
    if log_dir.is_dir():
        for p in log_dir.iterdir():
            if m := SEGMENT_FAMILY_RE.match(p.name):
                highest = max(highest, int(m.group(1)))
    return log_dir / f"{highest + 1:04d}.mcap"


# --------------------------------------------------------------------------------------------
# writing


class _RecordSink:
    """The stream mcap's Writer writes to. It only collects: bytes reach the file when the
    SegmentWriter commits them. mcap's unchunked Writer hands over whole records per call
    (``add_message`` passes any pending schema/channel records plus the message in one call),
    so every piece ends on a record boundary and a failed commit can be cut back to one."""

    def __init__(self) -> None:
        self.offset = 0            # bytes already committed to the file
        self.pieces: list[bytes] = []
        self.piece_messages: list[int] = []
        self.nbytes = 0

    def write(self, data: bytes) -> int:
        if data:
            self.pieces.append(bytes(data))
            self.piece_messages.append(0)
            self.nbytes += len(data)
        return len(data)

    def tell(self) -> int:
        return self.offset + self.nbytes

    def flush(self) -> None:
        """Nothing: committing is the SegmentWriter's decision."""

    def mark_message(self) -> None:
        self.piece_messages[-1] += 1

    @property
    def messages(self) -> int:
        return sum(self.piece_messages)

    def clear(self) -> None:
        self.pieces.clear()
        self.piece_messages.clear()
        self.nbytes = 0


def _fsync_dir(path: Path) -> None:
    """Make a created/renamed directory entry durable (POSIX needs the directory fsynced)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class SegmentWriter:
    """Appends JSON messages to one MCAP segment so that a SIGKILL at any instant leaves every
    whole record before the cut readable, and a durable write is on disk when it returns.

    Flush policy: a ``durable`` write commits everything pending and fsyncs before returning;
    other messages are buffered and committed (``os.write``, no fsync) once ``flush_messages``
    are pending, ``flush_bytes`` are pending, or the oldest has waited ``flush_interval_s``
    (a background thread enforces the interval when no further write comes). Committed but not
    fsynced data survives a crash of the process, not of the machine; any later durable write
    fsyncs it too.

    Free space: a write is refused with a *recoverable* LogWriteError (nothing touched) when the
    file system's free space would fall below ``reserve_bytes``, which keeps room for the
    summary so the segment can still be closed cleanly. A write the OS rejects (ENOSPC, EFBIG,
    EIO) kills the writer: the file is cut back to its last whole record (salvageable with
    ``recover_segment``) and LogWriteError is raised; so is every later call.

    Thread-safe: the recorder may call ``write`` from Zenoh callback threads.
    """

    def __init__(self, path: str | Path, *, flush_messages: int = 100,
                 flush_interval_s: float | None = 0.5, flush_bytes: int = 1 << 20,
                 reserve_bytes: int = 4 << 20, profile: str = "",
                 metadata: Mapping[str, Mapping[str, str]] | None = None) -> None:
        if flush_messages < 1 or flush_bytes < 1:
            raise ValueError("flush_messages and flush_bytes must be >= 1")
        if flush_interval_s is not None and flush_interval_s <= 0:
            raise ValueError("flush_interval_s must be > 0 or None")
        self.path = Path(path)
        self._flush_messages = flush_messages
        self._flush_interval_s = flush_interval_s
        self._flush_bytes = flush_bytes
        self._reserve_bytes = reserve_bytes
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._sink = _RecordSink()
        self._writer = Writer(self._sink, use_chunking=False, index_types=IndexType.ALL,
                              compression=CompressionType.NONE, enable_data_crcs=True)
        self._schemas: dict[tuple[str, bytes], int] = {}
        self._channels: dict[str, tuple[int, str]] = {}   # topic -> (channel id, schema name)
        self._counts: dict[str, int] = {}
        self._pending_since: float | None = None
        self._durable_bytes = 0
        self._messages_written = 0
        self._failure: LogWriteError | None = None
        self._closed = False
        # exclusive create: an existing segment is never overwritten
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL
                           | getattr(os, "O_CLOEXEC", 0), 0o644)
        try:
            if fcntl is not None:  # lets recover_segment see that this segment is live
                try:
                    fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    pass  # no flock on this file system: the lock is only a safeguard
            with self._lock:
                self._writer.start(profile=profile, library=WRITER_LIBRARY)
                for name, data in (metadata or {}).items():
                    self._writer.add_metadata(name, dict(data))
                self._commit(fsync=True)
        except BaseException:
            os.close(self._fd)
            raise
        _fsync_dir(self.path.parent)
        self._flusher: threading.Thread | None = None
        if flush_interval_s is not None:
            self._flusher = threading.Thread(target=self._flush_loop, daemon=True,
                                             name=f"mcap-flush-{self.path.name}")
            self._flusher.start()

    @classmethod
    def create_next(cls, log_dir: str | Path, **options: Any) -> "SegmentWriter":
        """Open the next free ``NNNN.mcap`` in ``log_dir`` (created if missing); a name taken
        by a concurrent writer in the meantime is skipped, never overwritten."""
        log_dir = Path(log_dir)
        log_dir.mkdir(parents=True, exist_ok=True)
        while True:
            try:
                return cls(next_segment_path(log_dir), **options)
            except FileExistsError:
                continue

    # -- public state ----------------------------------------------------------------------

    @property
    def size_bytes(self) -> int:
        """Logical size of the segment: committed bytes plus bytes still buffered."""
        with self._lock:
            return self._sink.tell()

    @property
    def durable_bytes(self) -> int:
        """Bytes known to be on stable storage (fsynced)."""
        with self._lock:
            return self._durable_bytes

    @property
    def messages_written(self) -> int:
        """Messages accepted by ``write`` (durable or buffered)."""
        with self._lock:
            return self._messages_written

    @property
    def message_counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    @property
    def failed(self) -> LogWriteError | None:
        """The error that killed this writer, if any."""
        return self._failure

    @property
    def closed(self) -> bool:
        return self._closed

    def free_bytes(self) -> int:
        """Free space on the segment's file system available to us (statvfs)."""
        st = os.fstatvfs(self._fd)
        return st.f_bavail * st.f_frsize

    # -- writing ---------------------------------------------------------------------------

    def write(self, topic: str, message: Mapping[str, Any], log_time_ns: int,
              publish_time_ns: int | None = None, durable: bool = False, *,
              schema_name: str | None = None, schema: Mapping[str, Any] | None = None,
              sequence: int = 0) -> int:
        """Append one message; returns its index in the segment (0-based).

        The topic's channel is registered on first use with ``schema_name`` and a JSON-Schema
        ``schema`` (looked up in cell.record.foxglove.FOXGLOVE_SCHEMAS when omitted). With ``durable=True`` the
        message and everything before it are fsynced when this returns.
        """
        if not isinstance(message, Mapping):
            raise TypeError("an MCAP JSON message must be a mapping")
        payload = encode_json(message if isinstance(message, dict) else dict(message))
        publish = log_time_ns if publish_time_ns is None else publish_time_ns
        # validated here: mcap's Writer would fail half-way through a record otherwise
        if not (0 <= log_time_ns < 1 << 64 and 0 <= publish < 1 << 64):
            raise ValueError("MCAP times are unsigned 64-bit nanoseconds")
        if not 0 <= sequence < 1 << 32:
            raise ValueError("MCAP sequence numbers are unsigned 32-bit")
        with self._lock:
            self._check_usable()
            known = self._channels.get(topic)
            schema_bytes = b""
            if known is None:
                schema_name, schema_bytes = self._resolve_schema(topic, schema_name, schema)
            elif schema_name is not None and schema_name != known[1]:
                raise ValueError(f"topic {topic!r} is registered with schema {known[1]!r}, "
                                 f"not {schema_name!r}")
            self._check_space(len(payload) + len(schema_bytes) + 2 * len(topic) + 256)
            # nothing below raises before the Writer has taken the message
            if known is None:
                assert schema_name is not None
                channel_id = self._register(topic, schema_name, schema_bytes)
            else:
                channel_id = known[0]
            self._writer.add_message(channel_id=channel_id, log_time=log_time_ns, data=payload,
                                     publish_time=publish, sequence=sequence)
            self._sink.mark_message()
            index = self._messages_written
            self._messages_written += 1
            self._counts[topic] = self._counts.get(topic, 0) + 1
            if durable:
                self._commit(fsync=True)
            elif self._flush_due():
                self._commit(fsync=False)
            elif self._pending_since is None:
                self._pending_since = time.monotonic()
                self._wake.notify_all()
            return index

    def add_channel(self, topic: str, schema_name: str,
                    schema: Mapping[str, Any] | None = None) -> None:
        """Register a topic ahead of its first message (optional; ``write`` does it lazily)."""
        with self._lock:
            self._check_usable()
            if topic in self._channels:
                if self._channels[topic][1] != schema_name:
                    raise ValueError(f"topic {topic!r} already has schema "
                                     f"{self._channels[topic][1]!r}")
                return
            name, data = self._resolve_schema(topic, schema_name, schema)
            self._check_space(len(data) + 2 * len(topic) + 256)
            self._register(topic, name, data)

    def flush(self) -> None:
        """Hand everything buffered to the OS (survives a process crash, not a power cut)."""
        with self._lock:
            self._check_usable()
            self._commit(fsync=False)

    def sync(self) -> None:
        """Make everything written so far durable (flush + fsync)."""
        with self._lock:
            self._check_usable()
            self._commit(fsync=True)

    def close(self) -> None:
        """Clean stop: write summary, indexes and footer, fsync, close. After a write failure
        the file is left cut at its last whole record (for ``recover_segment``) and closed."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._wake.notify_all()
        if self._flusher is not None:
            self._flusher.join()
        with self._lock:
            try:
                if self._failure is None:
                    self._writer.finish()
                    self._commit(fsync=True)
                else:
                    try:  # make the cut-back file durable as it is
                        os.fsync(self._fd)
                    except OSError:
                        pass
            finally:
                os.close(self._fd)

    def __enter__(self) -> "SegmentWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals (called with the lock held) ---------------------------------------------

    def _check_usable(self) -> None:
        if self._closed:
            raise ValueError(f"segment {self.path} is closed")
        if self._failure is not None:
            raise LogWriteError(self._failure.errno or errno.EIO,
                                f"segment writer failed earlier: {self._failure.strerror}",
                                self.path, durable_bytes=self._durable_bytes) from self._failure

    def _resolve_schema(self, topic: str, schema_name: str | None,
                        schema: Mapping[str, Any] | None) -> tuple[str, bytes]:
        if schema_name is None:
            raise ValueError(f"first message on {topic!r} needs a schema_name")
        if schema is None:
            schema = FOXGLOVE_SCHEMAS.get(schema_name)
            if schema is None:
                raise ValueError(f"no JSON-Schema given for {schema_name!r} (topic {topic!r})")
        return schema_name, json.dumps(schema, separators=(",", ":")).encode()

    def _register(self, topic: str, schema_name: str, schema_bytes: bytes) -> int:
        key = (schema_name, schema_bytes)
        schema_id = self._schemas.get(key)
        if schema_id is None:
            schema_id = self._writer.register_schema(schema_name, SCHEMA_ENCODING, schema_bytes)
            self._schemas[key] = schema_id
        channel_id = self._writer.register_channel(topic, MESSAGE_ENCODING, schema_id)
        self._channels[topic] = (channel_id, schema_name)
        return channel_id

    def _check_space(self, incoming: int) -> None:
        if self._reserve_bytes <= 0:
            return
        try:
            free = self.free_bytes()
        except OSError:
            return  # no statvfs here: rely on the write itself failing
        if free - self._sink.nbytes - incoming < self._reserve_bytes:
            raise LogWriteError(errno.ENOSPC,
                                f"only {free} bytes free, below the {self._reserve_bytes}-byte "
                                "reserve kept for closing the segment", self.path,
                                durable_bytes=self._durable_bytes, recoverable=True)

    def _flush_due(self) -> bool:
        sink = self._sink
        if sink.messages >= self._flush_messages or sink.nbytes >= self._flush_bytes:
            return True
        return (self._flush_interval_s is not None and self._pending_since is not None
                and time.monotonic() - self._pending_since >= self._flush_interval_s)

    def _commit(self, fsync: bool) -> None:
        """Write the buffered records with os.write; on failure cut the file back to the last
        whole record and kill the writer. Then fsync if asked."""
        sink = self._sink
        if sink.pieces:
            data = sink.pieces[0] if len(sink.pieces) == 1 else b"".join(sink.pieces)
            view = memoryview(data)
            done = 0
            try:
                while done < len(data):
                    done += os.write(self._fd, view[done:])
            except OSError as e:
                self._fail_write(e, done)
            sink.offset += len(data)
            sink.clear()
            self._pending_since = None
        if fsync:
            try:
                os.fsync(self._fd)
            except OSError as e:
                self._fail(LogWriteError(e.errno or errno.EIO, f"fsync failed: {e.strerror}",
                                         self.path, durable_bytes=self._durable_bytes), e)
            self._durable_bytes = sink.offset

    def _fail_write(self, err: OSError, written: int) -> None:
        sink = self._sink
        keep, kept_messages, end = 0, 0, 0
        for piece, n in zip(sink.pieces, sink.piece_messages):
            end += len(piece)
            if end > written:
                break
            keep, kept_messages = end, kept_messages + n
        lost = sink.messages - kept_messages
        good_size = sink.offset + keep
        try:
            os.ftruncate(self._fd, good_size)  # never leave a half record behind
        except OSError:
            pass
        sink.offset = good_size
        sink.clear()
        self._fail(LogWriteError(err.errno or errno.EIO,
                                 f"write failed: {err.strerror}; segment cut back to "
                                 f"{good_size} bytes, {lost} buffered message(s) lost",
                                 self.path, durable_bytes=self._durable_bytes,
                                 lost_messages=lost), err)

    def _fail(self, error: LogWriteError, cause: OSError) -> None:
        self._failure = error
        self._wake.notify_all()
        raise error from cause

    def _flush_loop(self) -> None:
        """Enforce flush_interval_s when no further write would trigger the flush."""
        assert self._flush_interval_s is not None
        with self._lock:
            while not self._closed and self._failure is None:
                if self._pending_since is None:
                    self._wake.wait()
                    continue
                wait = self._pending_since + self._flush_interval_s - time.monotonic()
                if wait > 0:
                    self._wake.wait(wait)
                    continue
                try:
                    self._commit(fsync=False)
                except LogWriteError:
                    return  # recorded in self._failure; the next call raises it


# --------------------------------------------------------------------------------------------
# reading


class _CountingReader:
    """A plain read() wrapper that counts consumed bytes, so record boundaries are known
    (mcap's StreamReader reads each record exactly, without read-ahead of its own)."""

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f
        self.count = 0

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        self.count += len(data)
        return data


@dataclass
class _Scan:
    """Raw records read from a segment, in file order (internal to reading and recovery)."""

    complete: bool
    file_size: int
    readable_bytes: int
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[tuple[Message, Any]] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    error: str | None = None


def _decode(channel: Channel, message: Message) -> Any:
    """Decoded JSON object, or raise ValueError for a garbled payload."""
    if channel.message_encoding != MESSAGE_ENCODING:
        return None
    return decode_object(message.data)


def _has_footer(path: Path, size: int) -> bool:
    """Cheap check that the file ends with a footer record and the closing magic
    (make_reader itself does not look at the trailing magic)."""
    if size < 2 * len(MCAP_MAGIC) + FOOTER_RECORD_SIZE:
        return False
    with open(path, "rb") as f:
        f.seek(size - len(MCAP_MAGIC) - FOOTER_RECORD_SIZE)
        tail = f.read()
    return tail[0] == FOOTER_OPCODE and tail[-len(MCAP_MAGIC):] == MCAP_MAGIC


def _scan_complete(path: Path, size: int) -> _Scan | None:
    """Read a cleanly closed segment with make_reader; None if it is not one."""
    if not _has_footer(path, size):
        return None
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
            header = reader.get_header()
            scan = _Scan(complete=True, file_size=size, readable_bytes=size, header=header)
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                if schema is not None:
                    scan.schemas[schema.id] = schema
                scan.channels[channel.id] = channel
                scan.messages.append((message, _decode(channel, message)))
            scan.metadata.extend(reader.iter_metadata())
    except (McapError, OSError, ValueError, KeyError, EOFError, IndexError, struct.error):
        return None
    if summary is not None:
        scan.schemas.update(summary.schemas)
        scan.channels.update(summary.channels)
        stats = summary.statistics
        if stats is not None:
            counts: dict[int, int] = {}
            for message, _ in scan.messages:
                counts[message.channel_id] = counts.get(message.channel_id, 0) + 1
            if stats.message_count != len(scan.messages) or any(
                    stats.channel_message_counts.get(cid, 0) != n for cid, n in counts.items()):
                return None  # footer fine, body not: treat as damaged
    return scan


def _scan_stream(path: Path, size: int) -> _Scan:
    """Read a segment record by record up to the first record that is cut or garbled."""
    scan = _Scan(complete=False, file_size=size, readable_bytes=0)
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
        if not MCAP_MAGIC.startswith(head):
            raise SegmentFormatError(f"{path}: not an MCAP file (bad magic)")
        if len(head) < len(MCAP_MAGIC):
            scan.error = "file ends inside the magic"
            return scan
        scan.readable_bytes = len(MCAP_MAGIC)
        f.seek(0)
        counter = _CountingReader(f)
        reader = StreamReader(counter, validate_crcs=True, record_size_limit=max(size, 1))
        records: Iterator[Any] = iter(reader.records)
        data_ended = False
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except Exception as e:  # noqa: BLE001 - any parse failure is the cut
                scan.error = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
                break
            end = counter.count
            if isinstance(record, Header):
                scan.header = record
            elif isinstance(record, Schema):
                scan.schemas[record.id] = record
            elif isinstance(record, Channel):
                if record.schema_id != 0 and record.schema_id not in scan.schemas:
                    scan.error = f"channel {record.id} refers to unknown schema {record.schema_id}"
                    break
                scan.channels[record.id] = record
            elif isinstance(record, Message) and not data_ended:
                channel = scan.channels.get(record.channel_id)
                if channel is None:
                    scan.error = f"message on unknown channel {record.channel_id}"
                    break
                try:
                    decoded = _decode(channel, record)
                except ValueError as e:
                    scan.error = f"garbled message at offset {scan.readable_bytes}: {e}"
                    break
                scan.messages.append((record, decoded))
            elif isinstance(record, Metadata) and not data_ended:
                scan.metadata.append(record)
            elif isinstance(record, DataEnd):
                data_ended = True
            scan.readable_bytes = end
    return scan


def _scan(path: Path) -> _Scan:
    size = path.stat().st_size
    return _scan_complete(path, size) or _scan_stream(path, size)


def read_segment(path: str | Path) -> SegmentContents:
    """Every message of a segment in file order, whether it was closed cleanly or cut by a
    crash (then: everything up to the last whole record before the cut)."""
    path = Path(path)
    scan = _scan(path)
    messages = []
    for message, decoded in scan.messages:
        channel = scan.channels[message.channel_id]
        if decoded is None:
            raise SegmentFormatError(f"{path}: channel {channel.topic!r} uses encoding "
                                     f"{channel.message_encoding!r}; kincell segments are JSON")
        schema = scan.schemas.get(channel.schema_id)
        messages.append(SegmentMessage(
            topic=channel.topic, schema_name=schema.name if schema else "", message=decoded,
            log_time_ns=message.log_time, publish_time_ns=message.publish_time,
            sequence=message.sequence))
    return SegmentContents(
        path=path, complete=scan.complete, messages=tuple(messages),
        metadata=tuple((m.name, dict(m.metadata)) for m in scan.metadata),
        file_size=scan.file_size, readable_bytes=scan.readable_bytes,
        trailing_bytes=scan.file_size - scan.readable_bytes, error=scan.error)


# --------------------------------------------------------------------------------------------
# recovery


def _write_recovered(scan: _Scan, out: IO[bytes], source: Path) -> None:
    """Write the scanned records as a complete, chunked and indexed MCAP."""
    writer = Writer(out, chunk_size=RECOVERY_CHUNK_SIZE, compression=CompressionType.ZSTD,
                    index_types=IndexType.ALL, use_chunking=True, enable_data_crcs=True)
    writer.start(profile=scan.header.profile if scan.header else "",
                 library=f"{WRITER_LIBRARY} (recovered)")
    schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data)
                  for sid, s in sorted(scan.schemas.items())}
    channel_ids = {cid: writer.register_channel(c.topic, c.message_encoding,
                                                schema_ids.get(c.schema_id, 0), dict(c.metadata))
                   for cid, c in sorted(scan.channels.items())}
    for message, _ in scan.messages:
        writer.add_message(channel_id=channel_ids[message.channel_id], log_time=message.log_time,
                           data=message.data, publish_time=message.publish_time,
                           sequence=message.sequence)
    for md in scan.metadata:
        writer.add_metadata(md.name, dict(md.metadata))
    writer.add_metadata("kincell.recovery", {
        "source": source.name, "original_size": str(scan.file_size),
        "readable_bytes": str(scan.readable_bytes),
        "dropped_bytes": str(scan.file_size - scan.readable_bytes),
        "messages": str(len(scan.messages)), "reason": scan.error or "",
        "recovered_at_ns": str(time.time_ns())})
    writer.finish()


def _keep_damaged(path: Path) -> Path:
    """Keep the damaged original next to the segment, as a hard link where possible so that the
    segment name always holds all the data, even if recovery itself is interrupted."""
    n = 1
    while True:
        candidate = path.with_name(path.name + DAMAGED_SUFFIX + ("" if n == 1 else f".{n}"))
        if candidate.exists():
            if os.path.samefile(candidate, path):
                return candidate  # an interrupted earlier recovery already linked it
            n += 1
            continue
        try:
            os.link(path, candidate)
        except FileExistsError:
            continue
        except OSError:  # no hard links here: copy, durably
            with open(path, "rb") as src, open(candidate, "xb") as dst:
                while chunk := src.read(1 << 20):
                    dst.write(chunk)
                dst.flush()
                os.fsync(dst.fileno())
        return candidate


def _check_not_live(path: Path) -> None:
    """Refuse to touch a segment that a SegmentWriter (of any process) still has open."""
    if fcntl is None:
        return
    with open(path, "rb") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SegmentInUseError(f"{path} is being written by a live recorder") from None
        except OSError:
            return  # file system without flock support
        fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def recover_segment(path: str | Path) -> RecoveryReport:
    """Rewrite a cut segment as a complete, indexed MCAP holding every readable message.
    The damaged original is kept as ``NNNN.mcap.damaged``; a complete file is left alone;
    a segment still open in a live writer is refused (SegmentInUseError)."""
    path = Path(path)
    scan = _scan(path)
    if not scan.complete:
        _check_not_live(path)
    if scan.complete:
        return RecoveryReport(path=path, action="none", messages=len(scan.messages),
                              dropped_bytes=0)
    tmp = path.with_name(path.name + RECOVERING_SUFFIX)
    tmp.unlink(missing_ok=True)  # a leftover of an interrupted recovery: derived data only
    try:
        with open(tmp, "xb") as out:
            _write_recovered(scan, out, path)
            out.flush()
            os.fsync(out.fileno())
        check = _scan_complete(tmp, tmp.stat().st_size)
        if check is None or len(check.messages) != len(scan.messages):
            raise McapError(f"recovered copy of {path} does not read back")
        damaged = _keep_damaged(path)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return RecoveryReport(path=path, action="recovered", messages=len(scan.messages),
                          dropped_bytes=scan.file_size - scan.readable_bytes,
                          damaged_path=damaged, error=scan.error)


__all__ = [
    "LogWriteError", "RecoveryReport", "SegmentContents", "SegmentFormatError", "SegmentInUseError",
    "SegmentMessage", "SegmentWriter", "list_segments", "next_segment_path", "read_segment",
    "recover_segment",
]
