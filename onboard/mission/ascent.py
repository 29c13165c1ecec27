"""The climb guided by the top ToF camera: the free centre above the drone, re-planned every frame.

The descent node plans on every frame of the top ToF camera during the climb
(:func:`onboard.descent.planner.plan_ascent`, the descent planner looking up) and the mission reads its
newest plan through :class:`AscentGuide`: the accepted free-area centres above the drone (wall and ladder
dilated away by the airframe's radius) give the climb's lateral target, smoothed as the shaft's axis is.

Failsafe: when the top camera fails during the climb — no new frame for ``tof_stale_s`` (frames stale; the
first may take ``START_GRACE_S`` from the climb's start) or
only failed plans for ``tof_stale_s`` (no free area, too many invalid pixels) — the guide gives up for the
rest of this climb, says why once (``on_fallback(cause, reason)``: the mission records an incident and
logs it) and the climb steers as before: on the shaft's centre the bottom ToF camera sees, else the
drift-corrected flown path. Within ``RIM_M`` below the street the opening fills the camera's view and the
rim comes within its minimum range: there the bottom camera's target steers (the last good centre is
kept only without one); not a failure.

Calibration against the bottom camera: a mount or principal-point error of the top camera of a degree
moves its centres by 1–3 cm at the depths it plans on (the evaluation's field profile draws such errors;
measured in one field mission: a steady (−7, +30) mm bias with 4–8 mm scatter). Both cameras see the
same shaft: every top centre is compared with the bottom camera's target (the one the descent flew on)
and the running mean of their difference (at most ``CAL_MAX_M``) is taken off the top centres, once
``CAL_FRAMES`` frames are in; meanwhile the bottom target steers. Frames within ``CAL_SKIP_M`` above the
climb's start are not compared: at the bottom the bottom camera sees mostly the floor and its centre is
off by centimetres (a calibration there moved the top's bias instead of removing it). Without a bottom
target the top one steers uncalibrated.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from onboard.mission.settings import MissionSettings

__all__ = ["AscentGuide", "CAUSE_NO_FREE_AREA", "CAUSE_STALE", "RIM_M", "ascent_target_xy"]

#: incident causes of the climb's fallback to the flown path
CAUSE_STALE = "top_tof_stale"
CAUSE_NO_FREE_AREA = "top_tof_no_free_area"
#: within this many metres below the street the last good centre is kept
RIM_M = 1.0
#: accepted centres up to this far above the drone set the target (the nearer ones say where to be next)
LOOK_AHEAD_M = 2.0
#: from the climb's start, how long the first plan may take (the top camera is subscribed to, starts and
#: its first frame is planned on) before the frames count as stale
START_GRACE_S = 3.0
#: top frames compared with the bottom camera's centre at the climb's start, and the largest offset taken
CAL_FRAMES = 8
CAL_MAX_M = 0.08
#: frames this close above the climb's start are not used for the calibration
CAL_SKIP_M = 1.0


def ascent_target_xy(plan: Any, z_m: float) -> np.ndarray | None:
    """The lateral target (x, y in ``map``) of one ascent plan: the mean of its accepted centres up to
    ``LOOK_AHEAD_M`` above ``z_m`` (the nearest one when none is that close); None for a failed plan."""
    if plan is None or not getattr(plan, "ok", False):
        return None
    pts = [np.asarray(iv.point_m, dtype=float) for iv in plan.intervals if iv.accepted and iv.point_m is not None]
    pts = [p for p in pts if p.shape == (3,) and np.all(np.isfinite(p))]
    if not pts:
        return None
    near = [p for p in pts if p[2] - z_m <= LOOK_AHEAD_M]
    use = near if near else [min(pts, key=lambda p: p[2])]
    return np.mean([p[:2] for p in use], axis=0)


class AscentGuide:
    """The climb's lateral target from the top ToF camera's plans, or None (then the flown path).

    Parameters
    ----------
    settings : MissionSettings
        ``tof_stale_s`` (how long without a new frame or a good plan before falling back),
        ``shaft_smoothing``, ``max_shaft_correction_m``.
    descent : callable
        ``() -> node``: the descent node (``latest_ascent_plan()``); a node without it has no top camera.
    on_fallback : callable
        ``(cause, reason)``, called once per climb when the guide gives up.
    """

    def __init__(self, settings: MissionSettings, descent: Callable[[], Any], on_fallback: Callable[[str, str], None]) -> None:
        self.settings = settings
        self._descent = descent
        self._on_fallback = on_fallback
        self.reset()

    def reset(self) -> None:
        """A new climb: forget the target, the timers and the fallback."""
        self.xy: np.ndarray | None = None
        self.fallback_cause = ""
        self.fallback_reason = ""
        self.guided_ticks = 0
        self._stamp: int | None = None
        self._start_s: float | None = None
        self._new_s = -math.inf
        self._good_s = -math.inf
        self._last_reason = "no plan from the top ToF camera yet"
        self._cal: list[np.ndarray] = []
        self._start_z: float | None = None
        self.offset_xy: np.ndarray | None = None  # the top camera's offset against the bottom one (running mean)

    @property
    def fell_back(self) -> bool:
        return bool(self.fallback_cause)

    def target(self, pos: np.ndarray, now_s: float, street_z: float, below_xy: np.ndarray | None = None) -> np.ndarray | None:
        """The lateral target now, or None (no top camera, not yet a fresh plan, calibrating against
        ``below_xy`` (the bottom camera's fresh shaft centre), or fallen back)."""
        if self.fell_back:
            return None
        node = self._descent()
        get = getattr(node, "latest_ascent_plan", None)
        if get is None:
            return None  # no top camera on this drone: the flown path, as always (not a failure)
        s = self.settings
        if self._start_s is None:
            self._start_s, self._start_z = now_s, float(pos[2])
        plan = get()
        stamp = None if plan is None else plan.header.stamp_ns
        if plan is not None and stamp != self._stamp:
            self._stamp = stamp
            self._new_s = now_s
            xy = ascent_target_xy(plan, float(pos[2]))
            if xy is not None and float(np.hypot(*(xy - pos[:2]))) > s.max_shaft_correction_m:
                xy, self._last_reason = None, f"free centre {float(np.hypot(*(xy - pos[:2]))):.2f} m away: implausible"
            if xy is not None and below_xy is not None and float(pos[2]) - self._start_z >= CAL_SKIP_M:
                self._cal.append(xy - np.asarray(below_xy, dtype=float))
                if len(self._cal) >= CAL_FRAMES:
                    off = np.mean(self._cal, axis=0)
                    n = float(np.hypot(*off))
                    self.offset_xy = off if n <= CAL_MAX_M else off * (CAL_MAX_M / n)
            if xy is not None:
                fresh = now_s - self._good_s <= s.tof_stale_s and self.xy is not None
                self.xy = xy if not fresh else (1.0 - s.shaft_smoothing) * self.xy + s.shaft_smoothing * xy
                self._good_s = now_s
            elif not plan.ok:
                self._last_reason = (plan.reason or "no reason given").split(";")[0]
        if pos[2] > street_z - RIM_M and below_xy is not None and self.xy is not None:
            # at the rim the opening fills the top camera's view and the rim is within its minimum range:
            # the bottom camera's target (it sees the shaft below) steers the last metre (not a failure;
            # a field mission that kept the top's last centre there touched the rim)
            return None
        if now_s - self._good_s <= s.tof_stale_s or (self.xy is not None and pos[2] > street_z - RIM_M):
            # (at the rim without a bottom target the last good centre is kept)
            if self.offset_xy is None and below_xy is not None:
                return None  # calibrating against the bottom camera: its target steers meanwhile
            self.guided_ticks += 1
            return self.xy - (self.offset_xy if self.offset_xy is not None else 0.0)
        since = max(self._good_s, self._start_s)
        if now_s - since <= s.tof_stale_s or (self._stamp is None and now_s - self._start_s <= START_GRACE_S):
            return None  # the first frames are on their way (or a short gap): the flown path meanwhile
        if now_s - max(self._new_s, self._start_s) > s.tof_stale_s:
            cause = CAUSE_STALE
            reason = (f"top ToF frames stale: none for {now_s - max(self._new_s, self._start_s):.1f} s in the climb: "
                      "climbing along the flown path")
        else:
            cause = CAUSE_NO_FREE_AREA
            reason = (f"top ToF sees no free area above for {now_s - since:.1f} s ({self._last_reason}): "
                      "climbing along the flown path")
        self.fallback_cause, self.fallback_reason = cause, reason
        self._on_fallback(cause, reason)
        return None
