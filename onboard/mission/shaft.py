"""The shaft's free centre in ``map`` as the ToF camera sees it, filtered, with the sightings the drift
check reads."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from onboard.ladder import LadderTrack
from onboard.mission.settings import MissionSettings


class ShaftAxis:
    """Averages fresh, good ShaftEstimates into the free area's centre (x, y in ``map``).

    The estimate's ``axis_xy_m`` was computed with the pose at its frame's time (no latency error); new
    frames are averaged (exponentially, ``shaft_smoothing``) because single fits jitter by centimetres
    while the autopilot's drift against the shaft changes slowly. A ladder confirmed by repeated
    sightings moves the centre away from it by half its measured inset (``ladder_offset_m`` when the
    estimates carry none), as the descent controller steers. ``history`` keeps (time, raw axis) for
    the drift check.
    """

    def __init__(self, settings: MissionSettings) -> None:
        self.settings = settings
        self.ladder = LadderTrack()  # confirmed by sightings, then latched in this shaft (the ladder stays put)
        self.filtered: np.ndarray | None = None
        self.seen_s = -math.inf
        self.history: list[tuple[float, np.ndarray]] = []
        self._stamp: int | None = None

    def reset(self) -> None:
        """A new shaft (a new descent or take-off): forget the filter, the ladder and the history."""
        self.ladder.reset()
        self.filtered = None
        self.history = []

    def fresh(self, now_s: float) -> bool:
        return self.filtered is not None and now_s - self.seen_s <= self.settings.tof_stale_s

    def current(self, now_s: float) -> np.ndarray | None:
        """The filtered centre if fresh, else None."""
        return self.filtered.copy() if self.fresh(now_s) else None

    def update(self, descent: Any, pos: np.ndarray, now_s: float) -> np.ndarray | None:
        """Take the descent node's newest ShaftEstimate (if new) and return the filtered centre (None when
        there is no fresh, good estimate)."""
        s = self.settings
        if descent is None or not hasattr(descent, "latest_shaft"):
            return None
        sh = descent.latest_shaft()
        if sh is None or not getattr(sh, "ok", False):
            return self.current(now_s)
        stamp = sh.header.stamp_ns
        if stamp != self._stamp:
            self._stamp = stamp
            axis = np.asarray(sh.axis_xy_m, dtype=float)
            if axis.shape != (2,) or not np.all(np.isfinite(axis)):
                off = np.asarray(sh.offset_m, dtype=float)
                if off.shape != (2,) or not np.all(np.isfinite(off)):
                    return None
                axis = pos[:2] + off
            if float(np.hypot(*(axis - pos[:2]))) > s.max_shaft_correction_m:
                return None  # implausibly far: a bad fit, not the shaft we are in
            self.history.append((now_s, axis.copy()))
            if len(self.history) > 200:
                del self.history[:100]
            # circular average of the sightings, counted once confirmed by repeated ones (a single frame's
            # false ladder must not shift the target for the rest of the shaft)
            self.ladder.update(getattr(sh, "ladder_bearing_rad", None), getattr(sh, "ladder_inset_m", None))
            # the ladder narrows the shaft on its side: keep the free area's centre, not the axis (a frame
            # that does not see the ladder does not move it: it is still there)
            axis = self.ladder.free_centre(axis, 2.0 * s.ladder_offset_m)
            if self.filtered is None or now_s - self.seen_s > s.tof_stale_s:
                self.filtered = axis
            else:
                a = s.shaft_smoothing
                self.filtered = (1.0 - a) * self.filtered + a * axis
            self.seen_s = now_s
        if now_s - self.seen_s > s.tof_stale_s:
            return None
        return None if self.filtered is None else self.filtered.copy()
