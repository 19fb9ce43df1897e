"""Reading a user's input files within bounds, writing files so that a crash or an error never
leaves a half-written one, and the two small helpers every layer shares for that: making a
directory's entries durable (``fsync_directory``) and quoting a bounded prefix of a value
(``shorten``). The lowest module of the project: the record layer and the CLI import it too.

Input files are read whole, but only after they are known to be regular files of a sane size: a
FIFO or a device (``/dev/zero``) would otherwise be read forever, and a huge file would be held in
memory before a single line is checked.
"""
from __future__ import annotations

import csv
import errno
import io
import math
import os
import stat
from pathlib import Path
from typing import Any, Callable, Iterator

from solver.errors import InputError

# 16 MiB: a measurements row is ~150 characters, so this is ~100,000 readings (33,000 poses of 3
# SMRs, three times the largest run benchmarked), while the solver's Jacobian of that many
# readings (~100 MB) still fits beside it in memory.
MAX_INPUT_BYTES = 16 * 2**20
# A row is a few numbers (~150 characters for 6 joints); 4,096 leaves room for wide arms and
# extra columns, and bounds every field before the csv module or a number parser sees it.
MAX_LINE_CHARS = 4096


def read_input_bytes(path: str | Path, limit: int = MAX_INPUT_BYTES,
                     too_big: Callable[[int], InputError] | None = None) -> bytes:
    """The bytes of a user's input file — the one reader of every file kind (CSV here, YAML in
    ``solver.yamlio``). Anything that is not a regular file (FIFO, device, directory) or is larger
    than ``limit`` bytes is an InputError, raised before reading: the file is opened without
    blocking and checked on the open descriptor, so it cannot be swapped between the check and
    the read. ``too_big(size)`` words the size refusal for the file kind."""
    def oversize(size: int) -> InputError:
        return too_big(size) if too_big else InputError(
            path, f"is {size:,} bytes; input files are limited to {limit:,} bytes")
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0))
    except (FileNotFoundError, NotADirectoryError):
        raise InputError(path, "no such file") from None
    except IsADirectoryError:
        raise InputError(path, "is a directory, not a regular file") from None
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror or exc}") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise InputError(path, f"is {_kind(info.st_mode)}, not a regular file")
        if info.st_size > limit:
            raise oversize(info.st_size)
        with os.fdopen(fd, "rb", closefd=False) as fh:      # buffered: reads until EOF or the limit
            data = fh.read(limit + 1)
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    if len(data) > limit:                    # grew while we looked
        raise oversize(len(data))
    return data


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def read_input_text(path: str | Path, limit: int = MAX_INPUT_BYTES) -> str:
    """A user's input file as UTF-8 text (``read_input_bytes``); a leading byte-order mark, which
    spreadsheet programs write, is dropped. Bytes that are not UTF-8 are an InputError at their line."""
    data = read_input_bytes(path, limit)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise InputError(path, f"not UTF-8 text (byte 0x{data[exc.start]:02x})", line=line) from None


def csv_rows(path: str | Path) -> Iterator[tuple[int, list[str]]]:
    """(line, fields) of each row of a CSV input file, the header included; ``line`` is the row's
    last line in the file. Lines longer than MAX_LINE_CHARS and malformed CSV (a NUL byte, a stray
    quote) are InputErrors at their line."""
    text = read_input_text(path)
    # the lengths first, in C (a generator checking each line cost a third of reading 30,000 rows)
    if max(map(len, io.StringIO(text, newline="")), default=0) > MAX_LINE_CHARS:
        number, line = next((n, s) for n, s in enumerate(io.StringIO(text, newline=""), 1) if len(s) > MAX_LINE_CHARS)
        raise InputError(path, f"line is {len(line):,} characters long; a row may hold at most "
                               f"{MAX_LINE_CHARS:,}", line=number)
    reader = csv.reader(io.StringIO(text, newline=""))
    while True:
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as exc:
            raise InputError(path, f"not valid CSV: {exc}", line=reader.line_num) from None
        yield reader.line_num, row


def csv_records(path: str | Path, rows: Iterator[tuple[int, list[str]]], width: int) -> Iterator[tuple[int, list[str]]]:
    """The data rows left in ``rows`` (``csv_rows`` after its header): blank rows skipped, a row
    with fewer than the header's ``width`` values an InputError at its line."""
    for line, row in rows:
        if not any(map(str.strip, row)):
            continue
        if len(row) < width:
            raise InputError(path, f"{len(row)} values but the header has {width} columns", line=line)
        yield line, row


def parse_real(path: str | Path, line: int, field: str, text: str, limit: float | None = None,
               unit: str = "") -> float:
    """A finite number from a CSV cell, or an InputError at ``path:line: field``. With ``limit``,
    a magnitude above it is refused too (``unit`` names the cell's unit in the message)."""
    try:
        value = float(text.strip())
    except ValueError:
        raise InputError(path, f"must be a number, got {text!r}", line=line, field=field) from None
    if not math.isfinite(value):
        raise InputError(path, f"must be finite, got {text.strip()!r}", line=line, field=field)
    if limit is not None and abs(value) > limit:
        unit = f" {unit}" if unit else ""
        raise InputError(path, f"{value:g}{unit} is beyond any real reading (|value| <= {limit:g}{unit})",
                         line=line, field=field)
    return value


def plain(value: Any) -> Any:
    """``value`` with numpy scalars and arrays (np.bool_ from a comparison, ...) and tuples made
    plain Python lists and scalars, which is all yaml.safe_dump and json.dumps can write."""
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    import numpy as np                       # here only: this module is on `cell ctl`'s path
    if isinstance(value, np.ndarray):
        return plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


# characters of a value quoted back in an error, a reply or a log line (``shorten``)
SHORT_CHARS = 80


def shorten(value: Any, limit: int = SHORT_CHARS) -> str:
    """At most ``limit`` characters of ``value``, its length said when cut: what an error, a
    reply or a log line may quote of what someone else sent. A string is shown as it is when
    printable, else (and any other value) as its ``repr``, so a newline or a control character
    in a hostile payload can neither forge a log line nor hide a character."""
    text = value if isinstance(value, str) and value.isprintable() else repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def fsync_directory(path: str | Path) -> None:
    """Make ``path``'s entries (a file created or renamed into it) durable: POSIX makes a rename
    durable only once the directory is fsynced. An error is raised, as a file's fsync error is,
    since the caller would otherwise report as durable what is not; the one exception is EINVAL,
    a file system that cannot sync a directory at all (nothing more can be done there)."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno != errno.EINVAL:
            raise
    finally:
        os.close(fd)


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write via a temporary file and rename, so a failure never leaves a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
