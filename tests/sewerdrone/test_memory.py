"""Freed camera-sized blocks go back to the system once the mmap threshold is pinned."""

from __future__ import annotations

import subprocess
import sys

import pytest

CHILD = """
import sys
from sewerdrone.memory import pin_mmap_threshold
if sys.argv[1] == "pin":
    assert pin_mmap_threshold()
def rss_kb():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
base = rss_kb()
# a burst: 2000 frame-sized blocks held at once (a recorder backlog), then freed, with a few kept
keep = []
for round_ in range(3):
    burst = [bytearray(307_200) for _ in range(2000)]
    keep.append(burst[::97])
    del burst
print(rss_kb() - base)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")
def test_pinned_threshold_returns_a_burst_to_the_system():
    def grown_kb(mode: str) -> int:
        out = subprocess.run([sys.executable, "-c", CHILD, mode], capture_output=True, text=True, check=True)
        return int(out.stdout.strip())

    pinned = grown_kb("pin")
    # only the kept blocks (3 × 21 × 300 kB ≈ 19 MB) stay resident
    assert pinned < 40_000, f"{pinned} kB still resident after the burst"
