"""What a kincell segment is on disk, for its writer, its reader and its recovery alike: the log
directory's file names and numbering, the encodings a segment uses, the tag its writer leaves in
the header, and making a directory entry durable.

A segment (``<campaign>/log/NNNN.mcap``) is the durable record of one sequencer run; resume
rebuilds progress from segments alone. Numbers come from ``cell.names`` (the one name rule) and
are never reused: a ``.damaged`` copy keeps its number taken.
"""
from __future__ import annotations

from pathlib import Path

from cell.names import segment_family_number, segment_number

MCAP_MAGIC = b"\x89MCAP0\r\n"
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
WRITER_LIBRARY = "kincell.mcaplog"
DAMAGED_SUFFIX = ".damaged"          # recovery keeps a damaged original as NNNN.mcap.damaged
RECOVERING_SUFFIX = ".recovering"    # ... and builds its copy as NNNN.mcap.recovering


def list_segments(log_dir: str | Path) -> list[Path]:
    """The segments ``NNNN.mcap`` of a log directory in numeric order (0001 first)."""
    log_dir = Path(log_dir)
    if not log_dir.is_dir():
        return []
    found = [(n, p) for p in log_dir.iterdir()
             if (n := segment_number(p.name)) is not None and p.is_file()]
    return [p for _, p in sorted(found)]


def next_segment_path(log_dir: str | Path) -> Path:
    """The next free segment name: one past the highest number used by any ``NNNN.mcap*`` file
    (a ``.damaged`` copy keeps its number taken, so numbers are never reused)."""
    log_dir = Path(log_dir)
    highest = 0
    if log_dir.is_dir():
        for p in log_dir.iterdir():
            if (n := segment_family_number(p.name)) is not None:
                highest = max(highest, n)
    return log_dir / f"{highest + 1:04d}.mcap"

