"""Process-wide memory settings for the long-running processes (ground station, onboard, simulator).

Camera frames are allocated and freed at 30 Hz in blocks of ~300 kB. glibc serves blocks that size
from ``mmap`` at first, but after the first free it raises its mmap threshold (up to 32 MB) and serves
them from the heap, where a burst (a recorder's backlog, a slow browser) leaves memory that is never
given back: the soak benchmark saw the ground station grow from 250 to 930 MB that way. Pinning the
threshold keeps such blocks in ``mmap``, returned to the system as soon as they are freed.
A command's module may set ``MMAP_THRESHOLD_BYTES`` to pin another value (``sewerdrone.cli`` reads it).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import sys

log = logging.getLogger(__name__)

_M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter number
DEFAULT_MMAP_THRESHOLD_BYTES = 128 * 1024
#: for a process that makes fixed-size frames at a steady rate and never queues them (the simulator):
#: frames then come from the heap and are reused at once, without a page fault per frame (in `bench
#: sim` the 128 kB pin cost ~15 % of the CPU), and with no backlog there is nothing for the heap to keep
STEADY_FRAMES_MMAP_THRESHOLD_BYTES = 4 * 1024 * 1024


def pin_mmap_threshold(threshold_bytes: int = DEFAULT_MMAP_THRESHOLD_BYTES) -> bool:
    """Fix glibc's mmap threshold (which also stops its dynamic growth); False where not glibc."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        ok = bool(libc.mallopt(_M_MMAP_THRESHOLD, int(threshold_bytes)))
    except (OSError, AttributeError):
        return False
    if not ok:
        log.debug("mallopt(M_MMAP_THRESHOLD) refused")
    return ok
