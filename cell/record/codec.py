"""The cell's one JSON codec: what the bus puts on the wire is what a segment stores.

Encoding is compact, ASCII-only and NaN-free, so every JSON reader (Foxglove's included) reads
it; numpy scalars and arrays (anything with ``tolist``) become plain JSON values, because
messages are often built from numpy results. Decoding accepts a JSON object only: every cell
message is one.
"""
from __future__ import annotations

import json
from typing import Any, Mapping


def _plain(obj: Any) -> Any:
    """``json.dumps``'s ``default``: numpy values become Python ones, anything else is refused."""
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def encode_json(message: Mapping[str, Any]) -> bytes:
    """``message`` as compact ASCII JSON. ValueError for NaN or infinity (no JSON reader has
    to accept them), TypeError for a value JSON cannot hold."""
    try:
        return json.dumps(message, separators=(",", ":"), allow_nan=False, default=_plain).encode("ascii")
    except ValueError as err:
        raise ValueError(f"message is not valid JSON: {err}") from None


def decode_object(data: bytes | bytearray | memoryview | str) -> dict[str, Any]:
    """The JSON object in ``data``; ValueError (``json.JSONDecodeError`` and
    ``UnicodeDecodeError`` are ValueErrors) when it is not JSON or not an object."""
    message = json.loads(bytes(data) if isinstance(data, memoryview) else data)
    if not isinstance(message, dict):
        raise ValueError(f"expected a JSON object, got {type(message).__name__}")
    return message
