"""The ladder in a shaft as the ToF frames show it: confirmed by repeated sightings, then kept.

The shaft localizer reports a ladder bearing per frame when it sees one. A real ladder is seen in most
frames (the simulator's missions: 65–80 %) and stays where it is, so once confirmed it is kept through
frames that miss it. A single frame's false sighting (a cone where the diameter changes can look like a
protrusion) must not move the lateral target by half a ladder's inset for the rest of the descent, so a
bearing counts only after ``confirm`` of an exponential average of sightings (``alpha`` per frame): from
none, four sightings in a row or about six in a real ladder's ratio.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["LadderTrack"]


class LadderTrack:
    """Sightings of the ladder (bearing from the axis in ``map``, inset from the wall) frame by frame.

    :meth:`update` once per new frame; :attr:`bearing_rad` is None until the ladder is confirmed, then
    the circular average of the sightings (``bearing_gain`` per sighting), latched until :meth:`reset`.
    """

    def __init__(self, *, alpha: float = 0.1, confirm: float = 0.3, bearing_gain: float = 0.2) -> None:
        for name, v in (("alpha", alpha), ("confirm", confirm), ("bearing_gain", bearing_gain)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 < v <= 1.0):
                raise ValueError(f"{name} must be within (0, 1], got {v!r}")
        self.alpha = float(alpha)
        self.confirm = float(confirm)
        self.bearing_gain = float(bearing_gain)
        self.reset()

    def reset(self) -> None:
        """Forget the ladder (a new shaft, a new descent)."""
        self.score = 0.0
        self.confirmed = False
        self.sightings = 0
        self._bearing: float | None = None
        self.inset_m: float | None = None

    @property
    def bearing_rad(self) -> float | None:
        """The ladder's bearing once confirmed (None before)."""
        return self._bearing if self.confirmed else None

    def update(self, bearing_rad: float | None, inset_m: float | None = None) -> float | None:
        """One frame: its ladder bearing (None or NaN: not seen) and inset (optional). Returns :attr:`bearing_rad`."""
        seen = bearing_rad is not None and math.isfinite(float(bearing_rad))
        self.score = (1.0 - self.alpha) * self.score + (self.alpha if seen else 0.0)
        if seen:
            b = float(bearing_rad)
            self.sightings += 1
            if self._bearing is None:
                self._bearing = math.atan2(math.sin(b), math.cos(b))
            else:
                d = math.atan2(math.sin(b - self._bearing), math.cos(b - self._bearing))
                self._bearing = self._bearing + self.bearing_gain * d
            if inset_m is not None and math.isfinite(float(inset_m)) and inset_m > 0:
                self.inset_m = float(inset_m) if self.inset_m is None else 0.8 * self.inset_m + 0.2 * float(inset_m)
        if self.score >= self.confirm - 1e-12:
            self.confirmed = True
        return self.bearing_rad

    def free_centre(self, axis_xy, default_inset_m: float):
        """The free area's centre for a shaft axis ``axis_xy`` (x, y): the axis moved away from the
        confirmed ladder by half its inset (the free span runs from the far wall to the ladder's face),
        ``default_inset_m`` when no inset was measured; the axis itself before a ladder is confirmed."""
        axis = np.asarray(axis_xy, dtype=float)
        b = self.bearing_rad
        if b is None:
            return axis
        inset = self.inset_m if self.inset_m is not None else default_inset_m
        return axis - 0.5 * inset * np.array([math.cos(b), math.sin(b)])
