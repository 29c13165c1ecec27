"""The PX4 stand-in's clock: the simulation time given to :meth:`sim.autopilot.SimAutopilot.update`.

Every part reads the same :class:`Clock`, so the simulator's fast mode drives the autopilot with
simulated time; nothing reads the wall clock.
"""

from __future__ import annotations

__all__ = ["Clock"]


class Clock:
    """``now_s``: the latest (never decreasing) simulation time, s; ``boot_s``: the first one, or None
    before the first update."""

    def __init__(self) -> None:
        self.now_s = 0.0
        self.boot_s: float | None = None

    def advance(self, now_s: float) -> None:
        """Move to ``now_s`` (s, any origin); an earlier time leaves the clock where it is."""
        if self.boot_s is None:
            self.boot_s = now_s
        self.now_s = max(self.now_s, now_s)

    def since_boot_s(self) -> float | None:
        """Seconds since the first update, or None before it."""
        return None if self.boot_s is None else self.now_s - self.boot_s

    def boot_ms(self) -> int:
        """``time_boot_ms`` of MAVLink messages (uint32, wraps)."""
        return int(max(0.0, self.now_s - (self.boot_s or 0.0)) * 1000) & 0xFFFFFFFF
