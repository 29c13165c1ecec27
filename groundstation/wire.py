"""What the ground station sends a browser: messages as plain JSON data, and binary frame messages.

:func:`jsonable` turns any message into JSON data the page can ``JSON.parse`` exactly;
:func:`frame_message` packs an encoded image behind a JSON header (``b"GSF1" | u32 LE header length |
JSON header | image bytes``), :func:`parse_frame_message` reads one back (tests and tools).
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import json
import math
import struct
from typing import Any

import numpy as np

FRAME_MAGIC = b"GSF1"
_JS_SAFE_INT = 2**53 - 1


def jsonable(obj: Any) -> Any:
    """A message (or any value) as plain JSON data for the browser.

    Enums become their values, ``bytes`` their length (pixels travel as binary frames), integers
    beyond JavaScript's 2**53 (nanosecond stamps) become decimal strings so they survive
    ``JSON.parse``, and non-finite floats become None.
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return {"bytes": len(obj)}
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, (int, np.integer)):
        v = int(obj)
        return str(v) if abs(v) > _JS_SAFE_INT else v
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, collections.deque)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    return str(obj)


def frame_message(header: dict[str, Any], payload: bytes) -> bytes:
    """A binary websocket message: ``b"GSF1" | u32 LE header length | JSON header | image bytes``."""
    h = json.dumps(header, separators=(",", ":")).encode()
    return FRAME_MAGIC + struct.pack("<I", len(h)) + h + payload


def parse_frame_message(data: bytes) -> tuple[dict[str, Any], bytes]:
    """Inverse of :func:`frame_message` (tests and tools); ValueError when malformed."""
    if len(data) < 8 or data[:4] != FRAME_MAGIC:
        raise ValueError("data is not a ground-station frame message")
    (n,) = struct.unpack_from("<I", data, 4)
    if 8 + n > len(data):
        raise ValueError("frame message truncated")
    return json.loads(data[8 : 8 + n]), data[8 + n :]
