"""Per-thread scratch buffers shared by the AAMED stages (:mod:`onboard.detection.aamed`)."""

from __future__ import annotations

import threading

import numpy as np

_SCRATCH = threading.local()


def _scratch_index_image(n: int) -> np.ndarray:
    """A per-thread int32 buffer of at least ``n`` entries, reused across frames: a fresh image-sized
    array per frame costs page faults that show in the timings. Contents are garbage."""
    buf = getattr(_SCRATCH, "buf", None)
    if buf is None or len(buf) < n:
        buf = np.empty(n, dtype=np.int32)
        _SCRATCH.buf = buf
    return buf

