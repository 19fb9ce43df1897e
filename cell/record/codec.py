"""The cell's one JSON codec: what the bus puts on the wire is what a segment stores.

Encoding is compact, ASCII-only and NaN-free, so every JSON reader (Foxglove's included) reads
it; numpy scalars and arrays (anything with ``tolist``) become plain JSON values, because
messages are often built from numpy results. Decoding accepts a JSON object only: every cell
message is one.

orjson encodes: with the stdlib's C encoder a scene update took 60-200 us, and the eight
encodes of a configuration a fifth of the cell's time on it. The stdlib's ``json`` stays the
reference for what orjson would say otherwise or cannot tell: non-ASCII text (orjson writes
UTF-8, not escapes); anything with a ``null`` (orjson writes NaN and infinity as null, where the
reference refuses them); a key that is not a string; an integer beyond 64 bits. Either way a
float is its shortest round-trip spelling, so a decoded message holds the same values whichever
encoded it.
"""
from __future__ import annotations

import json
from typing import Any, Mapping

import orjson

# dataclasses and datetimes go to ``_plain`` (refused), as the reference has them
_ORJSON = orjson.OPT_PASSTHROUGH_DATACLASS | orjson.OPT_PASSTHROUGH_DATETIME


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
        data: bytes | None = orjson.dumps(message, default=_plain, option=_ORJSON)
    except orjson.JSONEncodeError:              # the reference says what is wrong, or copes
        data = None
    if data is not None and b"null" not in data and data.isascii():
        return data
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
