"""Writing files so that a crash or an error never leaves a half-written one."""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from solver.errors import InputError


def read_input_text(path: str | Path) -> str:
    """A user's input file as text; a missing or unreadable file is an InputError naming it."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read: {exc}") from None


def parse_real(path: str | Path, line: int, field: str, text: str) -> float:
    """A finite number from a CSV cell, or an InputError at ``path:line: field``."""
    try:
        value = float(text.strip())
    except ValueError:
        raise InputError(path, f"must be a number, got {text!r}", line=line, field=field) from None
    if not math.isfinite(value):
        raise InputError(path, f"must be finite, got {text.strip()!r}", line=line, field=field)
    return value


def plain(value: Any) -> Any:
    """``value`` with numpy scalars and arrays (np.bool_ from a comparison, ...) and tuples made
    plain Python lists and scalars, which is all yaml.safe_dump and json.dumps can write."""
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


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
