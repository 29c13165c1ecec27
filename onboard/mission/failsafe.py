"""The mission's failsafe monitor: a pure function from what the mission sees to a reaction with its cause.

:func:`check_failsafes` takes a frozen :class:`FailsafeInputs` (the vehicle's state, the links, the
sensors' freshness, the histories the mission keeps) and the monitor's own :class:`FailsafeMemory` (what
it must remember between ticks: since when the ground station is lost, whether the geofence tripped, which
sensor HOLD it entered), and returns a :class:`FailsafeVerdict`: the :class:`Reaction`, a machine-readable
:class:`Cause`, the human reason and the new memory. The mission applies the reaction; the monitor does
nothing itself. The table fault → detection → reaction is docs/failsafes.md.

Checks, in order (the first that fires wins): autopilot heartbeat (lost → FAILSAFE; back → ABORT inside
the shaft, HOLD outside), ground station liveliness, geofence, battery reserve
(:func:`battery_reserve`), the autopilot's drift against the shaft localizer (:func:`drift_reason`), depth
frames in DESCEND / AT_BOTTOM, tracking camera and detector in SEARCH … ALIGN.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from sewerdrone.messages import MissionStateName as S

from onboard.mission.settings import MissionSettings
from onboard.mission.states import AIRBORNE, INTERRUPTIBLE


class Reaction(str, enum.Enum):
    """What the mission does."""

    NONE = "none"
    FAILSAFE = "failsafe"  # hover where it is (setpoints keep streaming), wait for the heartbeat
    HOLD = "hold"
    RESUME = "resume"  # back to the state HOLD interrupted
    ABORT = "abort"  # climb out along the flown path, return, land
    ASCEND = "ascend"  # from the bottom: climb out along the flown path


class Cause(str, enum.Enum):
    """Why: the name a report or a test can match (the reason text says it to a person)."""

    NONE = ""
    HEARTBEAT_LOST = "heartbeat_lost"
    HEARTBEAT_BACK = "heartbeat_back"
    GROUND_STATION_LOST = "ground_station_lost"
    GEOFENCE = "geofence"
    BATTERY_RESERVE = "battery_reserve"
    DRIFT_BOUND = "drift_bound"
    DRIFT_RATE = "drift_rate"
    DEPTH_STALE = "depth_stale"
    DEPTH_BACK = "depth_back"
    TRACKING_LOST = "tracking_lost"
    TRACKING_BACK = "tracking_back"


@dataclass(frozen=True)
class FailsafeMemory:
    """What the monitor remembers between ticks (start with ``FailsafeMemory()``; reset at take-off)."""

    gs_lost_since_s: float | None = None  # math.inf: lost, and the ABORT for it was given already
    fence_tripped: bool = False
    sensor_hold: str = ""  # "tracking": the HOLD was the tracking check's, it resumes on its own
    sensor_hold_since_s: float = 0.0


@dataclass(frozen=True)
class FailsafeInputs:
    """One tick's view (metres and seconds, ``map``; times on the mission's clock)."""

    now_s: float
    state: S
    held_state: S
    connected: bool
    heartbeat_age_s: float
    position_m: tuple[float, float, float]
    battery_pct: float
    battery_need_pct: float  # from battery_reserve
    battery_need_why: str
    home_m: tuple[float, float, float]
    street_z_m: float
    in_shaft: bool  # a descent began and the drone has not come out yet
    inside: bool  # inside the shaft now (below the street, or descending / at the bottom)
    goal_xy_m: tuple[float, float] | None
    drift_hist: tuple[tuple[float, tuple[float, float]], ...]  # (time, shaft axis x, y in map)
    use_descent_node: bool
    depth_stale_since_s: float | None  # HOLD entered in DESCEND for stale depth frames: since when
    depth_fresh: bool  # a new good descent plan this tick (only asked in HOLD-after-DESCEND and AT_BOTTOM)
    depth_age_s: float  # AT_BOTTOM: seconds since the last good shaft estimate or plan
    entered_s: float
    gs_seen: bool
    gs_alive: bool
    tracking_seen: bool
    tracking_ok_s: float
    tracking_bad: str
    detection_running: bool
    detections_seen_s: float | None
    # the drift rate compares only sightings from this time on: those with the body below the rim (above
    # it the ToF fits the rim's edge, whose fits scatter by ±10 cm from frame to frame)
    drift_rate_from_s: float = -math.inf


@dataclass(frozen=True)
class FailsafeVerdict:
    reaction: Reaction
    cause: Cause
    reason: str
    memory: FailsafeMemory
    note: str = ""  # something to log that is no reaction ("ground station link back")

    def __bool__(self) -> bool:
        return self.reaction != Reaction.NONE


def battery_reserve(
    position_m: Sequence[float],
    home_m: Sequence[float],
    street_z_m: float,
    in_shaft: bool,
    battery_hist: Sequence[tuple[float, float]],
    settings: MissionSettings,
) -> tuple[float, str]:
    """The battery (%) needed to climb out of the shaft, fly home and land from ``position_m``, with the
    margins, above the ``battery_reserve_pct`` floor; and how it was computed.

    Time: the climb to take-off altitude (at the shaft speed while below the street), the flight home at
    cruise speed, the landing; × ``battery_margin`` + ``battery_margin_s``. Drain: the faster of the
    nominal hover drain (100 % in ``battery_hover_life_s``) and the drain measured over
    ``battery_hist`` ((time s, %) over the last minute).
    """
    s = settings
    pos = np.asarray(position_m, dtype=float)
    home = np.asarray(home_m, dtype=float)
    alt = street_z_m + s.takeoff_altitude_m
    depth = max(0.0, street_z_m - float(pos[2])) if in_shaft else 0.0
    climb = max(0.0, alt - float(pos[2]))
    t_climb = depth / s.shaft_speed_m_s + max(0.0, climb - depth) / s.climb_speed_m_s
    dist = float(np.hypot(*(pos[:2] - home[:2])))
    t_home = dist / s.cruise_speed_m_s
    t_land = max(0.0, alt - float(home[2])) / s.land_speed_m_s
    t = (t_climb + t_home + t_land) * s.battery_margin + s.battery_margin_s
    rate = 100.0 / s.battery_hover_life_s
    hist = battery_hist
    if len(hist) >= 2 and hist[-1][0] - hist[0][0] >= 20.0:
        measured = (hist[0][1] - hist[-1][1]) / (hist[-1][0] - hist[0][0])
        rate = max(rate, measured)
    need = s.battery_reserve_pct + rate * t
    why = (f"{depth:.1f} m deep, {dist:.1f} m from home: {t:.0f} s to climb out, return and land "
           f"at {rate:.3f} %/s + the {s.battery_reserve_pct:.0f} % floor")
    return need, why


def drift_reason(
    drift_hist: Sequence[tuple[float, Sequence[float]]],
    goal_xy_m: Sequence[float] | None,
    now_s: float,
    settings: MissionSettings,
    rate_from_s: float = -math.inf,
) -> tuple[Cause, str]:
    """The shaft does not move: its axis, as the ToF sees it in the autopilot's ``map``, moves only by the
    autopilot's drift. Too far from the goal (``drift_bound_m``) or moving too fast
    (``drift_rate_bound_m_s``: the median of the fits of the last 0.5 s against that of 1.5–2 s earlier;
    single fits jitter by centimetres, and at the rim one in a few is 10–15 cm off: a mean made a drift of
    them, field seed 1050) → the cause and why; else ``(Cause.NONE, "")``. The rate reads only sightings
    from ``rate_from_s`` on (the body below the rim: above it, against PX4 SITL, runs of rim fits 5–13 cm
    off aborted descents that had not begun, at 0.10 m/s)."""
    s = settings
    if not drift_hist or now_s - drift_hist[-1][0] > s.tof_stale_s or goal_xy_m is None:
        return Cause.NONE, ""
    axis = np.asarray(drift_hist[-1][1], dtype=float)
    off = float(np.hypot(*(axis - np.asarray(goal_xy_m, dtype=float))))
    if off > s.drift_bound_m:
        return Cause.DRIFT_BOUND, f"drift: the shaft localizer puts the axis {off:.2f} m from the goal (bound {s.drift_bound_m:.2f} m)"
    new_ = [a for t, a in drift_hist if now_s - t <= 0.5 and t >= rate_from_s]
    old = [a for t, a in drift_hist if 1.5 <= now_s - t <= 2.0 and t >= rate_from_s]
    if len(new_) >= 2 and len(old) >= 2:
        rate = float(np.hypot(*(np.median(new_, axis=0) - np.median(old, axis=0)))) / 1.5
        if rate > s.drift_rate_bound_m_s:
            return Cause.DRIFT_RATE, (f"drift: the autopilot's estimate moves {rate:.2f} m/s against the shaft "
                                      f"localizer (bound {s.drift_rate_bound_m_s:.2f} m/s)")
    return Cause.NONE, ""


def _gs_lost(inp: FailsafeInputs, mem: FailsafeMemory, s: MissionSettings) -> FailsafeVerdict:
    """Ground station's liveliness: lost → HOLD (outside the shaft) or climb out at once (inside), still
    lost after ``gs_loss_abort_s`` → ABORT; back → a note."""
    st, now = inp.state, inp.now_s
    if inp.gs_seen and not inp.gs_alive:
        if mem.gs_lost_since_s is None:
            mem = replace(mem, gs_lost_since_s=now)
            if inp.inside and st in INTERRUPTIBLE and st not in (S.ABORT, S.ASCEND, S.RETURN):
                return FailsafeVerdict(Reaction.ABORT, Cause.GROUND_STATION_LOST, "ground station link lost inside the shaft: climbing out", mem)
            if st in INTERRUPTIBLE and st not in (S.HOLD, S.ABORT, S.RETURN, S.ASCEND):
                return FailsafeVerdict(Reaction.HOLD, Cause.GROUND_STATION_LOST, "ground station link lost", mem)
        elif st == S.HOLD and s.gs_loss_abort_s > 0 and now - mem.gs_lost_since_s >= s.gs_loss_abort_s:
            mem = replace(mem, gs_lost_since_s=math.inf)  # once
            return FailsafeVerdict(Reaction.ABORT, Cause.GROUND_STATION_LOST, f"ground station link lost for {s.gs_loss_abort_s:.0f} s", mem)
        return FailsafeVerdict(Reaction.NONE, Cause.NONE, "", mem)
    if inp.gs_alive and mem.gs_lost_since_s is not None:
        return FailsafeVerdict(Reaction.NONE, Cause.NONE, "", replace(mem, gs_lost_since_s=None), note="ground station link back")
    return FailsafeVerdict(Reaction.NONE, Cause.NONE, "", mem)


def _tracking(inp: FailsafeInputs, mem: FailsafeMemory, s: MissionSettings) -> FailsafeVerdict:
    """SEARCH … ALIGN need the tracking camera and the detector: no usable frame (or no Detections) for
    ``tracking_stale_s`` → HOLD; back → resume; not back within ``tracking_loss_abort_s`` → ABORT."""
    st, now = inp.state, inp.now_s
    why = ""
    if inp.tracking_seen and now - inp.tracking_ok_s > s.tracking_stale_s:
        why = inp.tracking_bad or f"no tracking frame for {now - inp.tracking_ok_s:.1f} s"
    elif inp.detection_running and inp.detections_seen_s is not None and now - inp.detections_seen_s > s.detection_stale_s:
        why = f"no detections for {now - inp.detections_seen_s:.1f} s (detection node down?)"
    if st in (S.SEARCH, S.AWAIT_TARGET, S.APPROACH, S.ALIGN) and why:
        mem = replace(mem, sensor_hold="tracking", sensor_hold_since_s=now)
        return FailsafeVerdict(Reaction.HOLD, Cause.TRACKING_LOST, f"tracking camera: {why}", mem)
    if st == S.HOLD and mem.sensor_hold == "tracking":
        if not why:
            return FailsafeVerdict(Reaction.RESUME, Cause.TRACKING_BACK, "tracking camera back: resuming", replace(mem, sensor_hold=""))
        if now - mem.sensor_hold_since_s >= s.tracking_loss_abort_s:
            return FailsafeVerdict(Reaction.ABORT, Cause.TRACKING_LOST, f"tracking camera: {why} for {s.tracking_loss_abort_s:.0f} s", replace(mem, sensor_hold=""))
    return FailsafeVerdict(Reaction.NONE, Cause.NONE, "", mem)


def check_failsafes(inp: FailsafeInputs, mem: FailsafeMemory, settings: MissionSettings) -> FailsafeVerdict:
    """Detect the first fault of this tick and name the reaction (see the module docstring)."""
    s = settings
    st, now = inp.state, inp.now_s
    airborne = st in AIRBORNE and st != S.LAND
    quiet = FailsafeVerdict(Reaction.NONE, Cause.NONE, "", mem)
    if not inp.connected:
        if airborne and st != S.FAILSAFE:
            return FailsafeVerdict(Reaction.FAILSAFE, Cause.HEARTBEAT_LOST, f"autopilot heartbeat lost ({inp.heartbeat_age_s:.1f} s)", mem)
        return quiet
    if st == S.FAILSAFE:
        if inp.in_shaft:  # a descent began: do not wait over (or in) the shaft for the operator
            return FailsafeVerdict(Reaction.ABORT, Cause.HEARTBEAT_BACK, "autopilot heartbeat back during the descent: climbing out", mem)
        return FailsafeVerdict(Reaction.HOLD, Cause.HEARTBEAT_BACK, "autopilot heartbeat back: holding for the operator", mem)
    gs = _gs_lost(inp, mem, s)
    if not airborne or st in (S.ABORT, S.RETURN, S.ASCEND) or gs:
        return gs
    mem, note = gs.memory, gs.note

    def out(reaction: Reaction, cause: Cause, reason: str, memory: FailsafeMemory = mem) -> FailsafeVerdict:
        return FailsafeVerdict(reaction, cause, reason, memory, note)

    pos = np.asarray(inp.position_m, dtype=float)
    dist = float(np.hypot(*(pos[:2] - np.asarray(inp.home_m[:2], dtype=float))))
    height = float(pos[2]) - inp.street_z_m
    fence = ""
    if dist > s.geofence_radius_m:
        fence = f"geofence: {dist:.1f} m from the take-off point (limit {s.geofence_radius_m:.0f} m)"
    elif height > s.max_altitude_m:
        fence = f"geofence: {height:.1f} m above the street (limit {s.max_altitude_m:.1f} m)"
    elif -height > s.max_depth_m:
        fence = f"geofence: {-height:.1f} m below the street (limit {s.max_depth_m:.1f} m)"
    if fence and not mem.fence_tripped:
        return out(Reaction.ABORT, Cause.GEOFENCE, fence, replace(mem, fence_tripped=True))
    if 0.0 <= inp.battery_pct <= 100.0 and inp.battery_pct < inp.battery_need_pct:
        return out(Reaction.ABORT, Cause.BATTERY_RESERVE,
                   f"battery at {inp.battery_pct:.0f} %, below the {inp.battery_need_pct:.0f} % needed ({inp.battery_need_why})")
    if inp.inside:
        cause, why = drift_reason(inp.drift_hist, inp.goal_xy_m, now, s, inp.drift_rate_from_s)
        if cause != Cause.NONE:
            if st == S.AT_BOTTOM:
                return out(Reaction.ASCEND, cause, why + ": climbing out on the shaft's axis")
            return out(Reaction.ABORT, cause, why)
    if st == S.HOLD and inp.held_state == S.DESCEND and inp.depth_stale_since_s is not None:
        if inp.depth_fresh:
            return out(Reaction.RESUME, Cause.DEPTH_BACK, "depth frames back: descending again")
        if now - inp.depth_stale_since_s >= s.tof_stale_abort_s:
            return out(Reaction.ABORT, Cause.DEPTH_STALE, f"no usable depth frames for {s.tof_stale_abort_s:.0f} s while descending")
        return out(Reaction.NONE, Cause.NONE, "")
    if st == S.AT_BOTTOM and inp.use_descent_node and inp.depth_age_s >= s.tof_stale_abort_s:
        return out(Reaction.ASCEND, Cause.DEPTH_STALE,
                   f"no usable depth frames for {inp.depth_age_s:.0f} s at the bottom: climbing out along the flown path")
    tr = _tracking(inp, mem, s)
    return FailsafeVerdict(tr.reaction, tr.cause, tr.reason, tr.memory, note)
