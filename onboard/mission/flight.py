"""What the mission does in each state, one tick at a time (:func:`step`), and the goal's checks.

The handlers read and steer the :class:`~onboard.mission.core.Mission` they are given; transitions go
through its table-checked ``_transition``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import replace
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import numpy as np

from sewerdrone.geometry import yaw_from_quat_wxyz
from sewerdrone.messages import LogLevel, MissionStateName as S, VehicleState

from onboard.mission.jobs import arm_sequence

from onboard.mission.settings import MissionSettings
from onboard.mission.states import TARGET_STATES
from onboard.mission.steering import v3, vec3

log = logging.getLogger(__name__)

if TYPE_CHECKING:  # pragma: no cover
    from onboard.mission.core import Mission


def check_goal(state: S, held_state: S, below_street: bool, goal: np.ndarray, home: np.ndarray, pos: np.ndarray,
               settings: MissionSettings, detections: Any = None) -> str:
    """Why ``goal`` (map x, y, z) cannot be flown to now ("" when it can). With ``detections`` (the
    detector's newest), the goal must lie within ``max_goal_track_m`` of a confirmed manhole."""
    if state not in TARGET_STATES:
        return f"targets are taken in SEARCH, AWAIT_TARGET or HOLD, the drone is in {state.value}"
    if state == S.HOLD and held_state not in (S.SEARCH, S.AWAIT_TARGET, S.APPROACH, S.ALIGN):
        return f"holding during {held_state.value}: resume or abort first"
    if below_street:
        return "the drone is inside the shaft"
    s = settings
    from_home = float(np.hypot(*(goal[:2] - home[:2])))
    if from_home > s.geofence_radius_m:
        return f"goal is {from_home:.1f} m from the take-off point, outside the {s.geofence_radius_m:.0f} m geofence"
    dist = float(np.hypot(*(goal[:2] - pos[:2])))
    if dist > s.max_target_distance_m:
        return f"goal is {dist:.1f} m away, farther than the {s.max_target_distance_m:.1f} m limit"
    if detections is not None:
        found = confirmed_manholes(detections)
        if not found:
            return "no confirmed manhole: the goal is not one the detector has confirmed"
        d = [float(np.hypot(*(np.asarray(x.center_map_m, dtype=float)[:2] - goal[:2]))) for x in found]
        i = int(np.argmin(d))
        if d[i] > s.max_goal_track_m:
            return (f"the goal is {d[i]:.2f} m from the nearest confirmed manhole (track {found[i].track_id}), "
                    f"farther than {s.max_goal_track_m:.2f} m: not a manhole")
    return ""


def detector_manholes(m: "Mission") -> Any:
    """The detector's newest manholes: its live tracks where it offers them (a track the operator chose a
    moment ago is there before any Detections carries it), else its last Detections."""
    tracks = getattr(m.detection, "tracks", None)
    if callable(tracks):
        try:
            return SimpleNamespace(manholes=tuple(tracks(confirmed_only=True)))
        except Exception:  # a detector's failure must not take the mission down: fall back
            log.exception("the detector's tracks failed")
    return m.io.detections


def look_closer(m: "Mission", request: Any, why: str) -> str:
    """A click in SEARCH or AWAIT_TARGET that found no manhole (``why``): where the click's ray meets
    the ground (the detector's ``ground_point``) farther than ``look_standoff_m`` + 0.5 m, hold
    ``look_standoff_m`` short of it at take-off altitude, within the geofence, so that a manhole too small
    to be detected from here is seen. Returns what it does ("" when it does nothing)."""
    s = m.settings
    ground_point = getattr(m.detection, "ground_point", None)
    if (s.look_standoff_m <= 0 or ground_point is None or request.pixel_uv is None or request.track_id > 0
            or m.state not in (S.SEARCH, S.AWAIT_TARGET) or "not confirmed yet" in why or m._below_street()):
        return ""
    try:
        spot = ground_point(tuple(float(x) for x in request.pixel_uv))
    except Exception:  # the detector's failure must not take the mission down
        log.exception("ground_point failed")
        return ""
    if spot is None:
        return ""
    pos = m._position()
    d_xy = np.asarray(spot[:2], dtype=float) - pos[:2]
    d = float(np.hypot(*d_xy))
    if d <= s.look_standoff_m + 0.5 or d > s.max_target_distance_m:
        return ""
    stop = pos[:2] + d_xy * ((d - s.look_standoff_m) / d)
    if float(np.hypot(*(stop - m._home[:2]))) > s.geofence_radius_m:
        return ""
    m.fly.hold_point = m.fly.above(np.array([stop[0], stop[1], 0.0]))
    return f"flying {d - s.look_standoff_m:.1f} m closer to look (the spot is {d:.1f} m away): click again when it is marked"


def on_enter(m: "Mission", new: S) -> None:
    """What entering ``new`` starts: routes, the arm and land jobs, the flight's and the shaft's resets."""
    s = m.settings
    pos = m._position()
    if new == S.ARMING:
        m._home = pos.copy()
        vs = m._last_state
        yaw = yaw_from_quat_wxyz(vs.orientation_wxyz) if vs is not None else None
        m.fly.new_flight(float(pos[2]) if s.street_z_m is None else float(s.street_z_m), yaw)
        m.shaft.reset()
        m._fs = replace(m._fs, fence_tripped=False)
        m._battery_hist = []
        m._fixed_goal_used = False
        m._land_in_offboard = False
        m.jobs.start("arm", lambda: arm_sequence(m.bridge, m.fly.yaw, lambda: m._now_s, m.settings.arm_retry_s, m._closing))
    elif new == S.TAKEOFF:
        m.fly.set_route([np.array([m._home[0], m._home[1], m.fly.street_z + s.takeoff_altitude_m])], s.climb_speed_m_s)
    elif new == S.APPROACH and m._goal is not None:
        if m.previous in (S.SEARCH, S.AWAIT_TARGET, S.HOLD):
            m._vantage = m.fly.above(m._position())  # where the operator chose from: back there to choose again
        m.fly.set_route([m.fly.above(m._goal)], s.cruise_speed_m_s)
    elif new == S.DESCEND:
        m.fly.descent_start_index = len(m.fly.path)
        m.fly.in_shaft = True
        m.shaft.reset()
        if m.controller is not None and hasattr(m.controller, "reset"):
            m.controller.reset()  # a new descent: forget the last one's holds and path
        if not m._use_descent_node() and m._goal is not None:
            bottom = np.array([m._goal[0], m._goal[1], m.fly.street_z - s.fallback_depth_m])
            m.fly.set_route([bottom], s.descent_speed_m_s)
        m._plan_stamp = None
        m._plan_seen_s = None
    elif new == S.AT_BOTTOM:
        m._bottom_point = pos.copy()
    elif new == S.RETURN:
        m.fly.in_shaft = False
        alt = m.fly.street_z + s.takeoff_altitude_m
        home = m._home[:2] + _drift_seen_at_the_shaft(m)
        m.fly.set_route([np.array([pos[0], pos[1], alt]), np.array([home[0], home[1], alt])], s.cruise_speed_m_s)
    elif new == S.LAND:
        m.jobs.start("land", m.bridge.land)
    elif new in (S.HOLD, S.FAILSAFE):
        if m.fly.hold_point is None:
            m.fly.hold_point = pos.copy()


def on_resume(m: "Mission", new: S) -> None:
    """Back in ``new`` after a HOLD: re-aim its route from where the drone is now (the route itself is kept)."""
    m.fly.hold_point = None
    if new == S.DESCEND:
        m._plan_seen_s = None  # the staleness clock restarts at the resume
    if new == S.LAND:
        m.jobs.start("land", m.bridge.land)


def confirmed_manholes(detections: Any) -> list[Any]:
    return [] if detections is None else [m for m in detections.manholes if m.confirmed]


def speed(vs: VehicleState) -> float:
    return float(np.linalg.norm(vs.velocity_m_s))


def step(m: "Mission", vs: VehicleState, now: float) -> None:
    """The current state's work for this tick."""
    s = m.settings
    st = m.state
    fly = m.fly
    pos = v3(vs.position_m)
    if st in (S.IDLE, S.ARMING, S.LANDED):
        return
    if st in (S.HOLD, S.FAILSAFE):
        hp = fly.hold_point if fly.hold_point is not None else pos
        if fly.inside_shaft(pos):
            fly.hold_in_shaft(hp, pos, now)
        else:
            fly.hold_at(hp)
        return
    if st == S.TAKEOFF:
        if fly.follow_route(pos):
            m._transition(S.SEARCH, f"reached {s.takeoff_altitude_m:.1f} m")
        elif now - m._entered_s > s.takeoff_timeout_s:
            m._transition(S.LAND, f"take-off did not reach {s.takeoff_altitude_m:.1f} m within {s.takeoff_timeout_s:.0f} s", cause="take_off")
        return
    if st in (S.SEARCH, S.AWAIT_TARGET):
        fly.hold_at(fly.hover_point(pos))
        if s.fixed_goal_xy is not None and not m._fixed_goal_used:
            m._fixed_goal_used = True
            m.fly_to_goal(s.fixed_goal_xy, why="fixed goal from the settings")
            return
        if st == S.SEARCH:
            found = confirmed_manholes(m.io.detections)
            if found:
                ids = ", ".join(str(x.track_id) for x in found)
                m._transition(S.AWAIT_TARGET, f"manhole(s) found (track {ids}): waiting for the operator's choice")
        return
    if st == S.APPROACH:
        _update_goal_from_track(m)
        if fly.follow_route(pos) and speed(vs) < s.settle_speed_m_s:
            m._transition(S.ALIGN, "over the target")
        return
    if st == S.ALIGN:
        _align(m, vs, now)
        return
    if st == S.DESCEND:
        _descend(m, vs, now)
        return
    if st == S.AT_BOTTOM:
        # hover on the shaft's free centre as the ToF sees it, not on the drifting estimate
        fly.hold_in_shaft(m._bottom_point if m._bottom_point is not None else pos, pos, now)
        if s.auto_ascend and now - m._entered_s >= s.bottom_dwell_s:
            m._start_ascend(f"{s.bottom_dwell_s:.0f} s at the bottom")
        return
    if st == S.ASCEND:
        if fly.climb_step(pos, now):
            m._transition(S.RETURN, "out of the shaft")
        return
    if st == S.ABORT:
        if fly.climb_step(pos, now):
            m._transition(S.RETURN, "out of the shaft after abort" if fly.descent_start_index else "abort: returning")
        return
    if st == S.RETURN:
        if fly.follow_route(pos) and speed(vs) < s.settle_speed_m_s:
            m._transition(S.LAND, "over the take-off point")
        return
    if st == S.LAND:
        if m._land_in_offboard:
            fly.follow_route(pos)
        if m.jobs.current is None and (vs.landed and not vs.armed):
            m._transition(S.LANDED, "landed and disarmed")
        elif m.jobs.current is None and vs.landed and now - m._entered_s > 10.0:
            m._transition(S.LANDED, "on the ground")
        return


def _align(m: "Mission", vs: VehicleState, now: float) -> None:
    s = m.settings
    pos = v3(vs.position_m)
    _correct_goal_from_shaft(m, pos)
    goal = _align_point(m)
    m.bridge.set_position_target(vec3(goal), m.fly.yaw, max_speed_m_s=s.cruise_speed_m_s)
    err = float(np.hypot(*(pos[:2] - goal[:2])))
    level = abs(float(pos[2]) - float(goal[2])) <= s.arrive_tolerance_m
    if err <= s.align_tolerance_m and level and speed(vs) < s.settle_speed_m_s:
        if m._aligned_since is None:
            m._aligned_since = now
    else:
        m._aligned_since = None
    aligned = m._aligned_since is not None and now - m._aligned_since >= s.align_dwell_s
    opening = _opening_under(m, err, now)
    if opening is False:
        return
    if aligned and opening and (m._descend_requested or s.auto_descend):
        why = "start_descent" if m._descend_requested and not s.auto_descend else "auto descent"
        m._transition(S.DESCEND, f"aligned within {err * 1000:.0f} mm ({why})")


def _align_point(m: "Mission") -> np.ndarray:
    """Where ALIGN holds: over the goal at the approach altitude until the ToF camera has sighted the
    shaft's axis ``align_sightings`` times (the goal corrected by them), then ``align_height_m`` above the
    street, where a tilt of the camera's calibration or of the attitude estimate moves a sighting less
    (17 mm per degree and metre of height)."""
    s = m.settings
    goal = m.fly.above(m._goal)
    if m._goal_sightings >= s.align_sightings and s.align_height_m < s.takeoff_altitude_m:
        goal[2] = m.fly.street_z + s.align_height_m
    return goal


def _opening_under(m: "Mission", err: float, now: float) -> bool | None:
    """Over the goal, does the ToF camera see an opening to descend into (a good descent plan)? True: yes
    (or no descent node to ask); None: not known yet; False: it has seen none for ``no_opening_s``, and
    the mission went back to AWAIT_TARGET saying so."""
    if not m._use_descent_node():
        return True
    s = m.settings
    plan = m.descent.latest_plan()
    if err > s.arrive_tolerance_m or plan is None:
        m._no_opening_since = None
        return None
    if plan.ok:
        m._no_opening_since = None
        return True
    if m._no_opening_since is None:
        m._no_opening_since = now
    if now - m._no_opening_since < s.no_opening_s:
        return None
    m._no_opening_since = None
    why = (plan.reason or "no reason given").split(";")[0]
    m._refuse_goal("no_opening", f"the ToF camera finds no opening under the goal for {s.no_opening_s:.0f} s ({why}): not descending")
    return False


def _descend(m: "Mission", vs: VehicleState, now: float) -> None:
    s = m.settings
    pos = v3(vs.position_m)
    if not m._use_descent_node():
        if m.fly.follow_route(pos):
            m._transition(S.AT_BOTTOM, f"{s.fallback_depth_m:.1f} m below the street (no descent node)")
        return
    plan = m.descent.latest_plan()
    shaft = m.descent.latest_shaft() if hasattr(m.descent, "latest_shaft") else None
    m._plan_fresh(now)
    if m._plan_seen_s is None:
        m._plan_seen_s = m._entered_s  # no plan yet: the clock starts at DESCEND
    age = now - m._plan_seen_s
    if age > s.tof_stale_s:
        if plan is not None and not plan.ok:
            why = f"no usable descent plan for {age:.1f} s: {plan.reason or 'no reason given'}"
        else:
            why = f"descent plan stale ({age:.1f} s without a new depth frame)"
        m._enter_hold(why, cause="depth_stale")
        m._stale_since = now
        return
    m._shaft_axis_xy(pos, now)  # keeps the shaft filter (flown path's drift, drift check) current
    sp = m.controller.update(plan, shaft, vs, now)
    reason = getattr(sp, "reason", "")
    if getattr(sp, "climb_out", False):
        m._start_abort(f"descent controller: {reason or 'climb out'}", cause="descent_controller")
        return
    if getattr(sp, "done", False):
        m._transition(S.AT_BOTTOM, f"descent done: {reason}" if reason else "descent done")
        return
    target = getattr(sp, "position_m", None)
    if target is None or not np.all(np.isfinite(np.asarray(target, dtype=float))):
        if m.fly.hold_point is None:
            m.fly.hold_point = pos.copy()
        m.fly.hold_at(m.fly.hold_point)
        return
    m.fly.hold_point = None
    # Lateral corrections go straight to the autopilot (a rate-limited carrot would lag them in the shaft's
    # gusts); the descent speed is bounded by keeping the vertical setpoint within one lead of travel at
    # the controller's speed (the autopilot's z gain is about 1/s).
    t = np.asarray(target, dtype=float).copy()
    v = max(0.0, float(getattr(sp, "max_descent_speed_m_s", 0.0) or 0.0))
    t[2] = max(t[2], pos[2] - v * s.descent_lead_s) if t[2] < pos[2] else t[2]
    yaw = getattr(sp, "yaw_rad", None)
    if yaw is not None and math.isfinite(float(yaw)):
        m.fly.yaw = float(yaw)  # (facing the ladder: a hold, the bottom and the climb keep the heading)
    m.bridge.set_position_target(vec3(t), m.fly.yaw)


def _correct_goal_from_shaft(m: "Mission", pos: np.ndarray) -> None:
    """Over the manhole the ToF camera sees the shaft: move the goal towards the axis it sights (the
    visual odometry drifts; the shaft does not), by ``shaft_correction_gain`` of the difference for each
    new sighting. The sighting's axis is taken in ``map`` as the frame's pose put it (not the drone's
    position now plus the frame's offset: the drone has moved since the frame was taken). Once the
    sightings' heights span ``align_tilt_span_m``, the goal is their line read at the street
    (:func:`_tilt_free_axis`)."""
    s = m.settings
    if m.descent is None or not hasattr(m.descent, "latest_shaft") or s.shaft_correction_gain <= 0:
        return
    shaft = m.descent.latest_shaft()
    if shaft is None or not getattr(shaft, "ok", False) or shaft is m._goal_sighting:
        return
    m._goal_sighting = shaft
    axis = np.asarray(shaft.axis_xy_m, dtype=float)
    delta = axis - m._goal[:2]
    dist = float(np.hypot(*delta))
    if not math.isfinite(dist) or dist > s.max_shaft_correction_m:
        return
    m._align_obs.append((float(pos[2]) - m.fly.street_z, float(axis[0]), float(axis[1])))
    line = _tilt_free_axis(m._align_obs, s)
    if line is None:
        m._goal[:2] += s.shaft_correction_gain * delta
        return
    axis0, slope = line
    if m._tof_tilt_rad is None:  # the first line of this ALIGN: say what the camera's tilt is
        h = [o[0] for o in m._align_obs]
        m._log(LogLevel.INFO, "tof_tilt",
               f"the ToF camera sees the shaft's axis move {math.degrees(math.atan(float(np.hypot(*slope)))):.2f}° with height "
               f"({len(h)} sightings from {max(h):.2f} to {min(h):.2f} m above the street): the goal is the line at the street, "
               f"{float(np.hypot(*(axis0 - m._goal[:2]))) * 1000:.0f} mm from the filtered sightings")
    m._tof_tilt_rad = math.atan(float(np.hypot(*slope)))
    m._goal[:2] = axis0


def _tilt_free_axis(obs: list[tuple[float, float, float]], s: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """The axis where a tilt of the camera moves nothing, and the tilt: a line fitted to the sightings
    (axis x, y against the camera's height above the street), its value at height 0 and its slope
    (m/m). A camera tilted by an angle a (its mount or principal point off, the attitude estimate) sees
    the rim h·tan(a) off at height h, so sightings from different heights measure the tilt as parallax. None until the heights span
    ``align_tilt_span_m`` (with two sightings at least in each third of the span), or when the line is
    steeper than ``align_max_tilt_rad``. One pass drops sightings over 3 median deviations off the
    line (a frame whose pose was off) and fits again."""
    if len(obs) < 6:
        return None
    a = np.asarray(obs, dtype=float)
    h = a[:, 0]
    lo, hi = float(h.min()), float(h.max())
    span = hi - lo
    if span < s.align_tilt_span_m or np.sum(h <= lo + span / 3) < 2 or np.sum(h >= hi - span / 3) < 2:
        return None
    A = np.column_stack((np.ones(len(h)), h))
    coef, *_ = np.linalg.lstsq(A, a[:, 1:], rcond=None)
    res = np.hypot(*(a[:, 1:] - A @ coef).T)
    mad = float(np.median(res))
    keep = res <= max(3.0 * mad, 0.005)
    if keep.sum() >= 6 and not keep.all():
        coef, *_ = np.linalg.lstsq(A[keep], a[keep, 1:], rcond=None)
    if float(np.hypot(*coef[1])) > math.tan(s.align_max_tilt_rad):
        return None
    return coef[0].copy(), coef[1].copy()


def _drift_seen_at_the_shaft(m: "Mission") -> np.ndarray:
    """How far the position estimate has drifted since the goal was set over the shaft, as the shaft (a
    landmark that does not move) says on the way out: the newest raw axis sightings (the last 2 s) minus
    the goal, which ALIGN pulled onto the axis. Home (recorded before the drift) is moved by it, so the
    drone lands where it took off and not where its drifted estimate says. Zero without fresh sightings
    or after the VIO's own correction (which moves the sightings onto the goal). Beyond ``drift_bound_m``
    the sightings must agree (at least three, all within 5 cm of their mean: a drift, not a stray fit)
    and the correction stops at the bound: a long dark shaft drifts the estimate more than half a metre
    (field seed 3134: 0.53 m by the top of the climb), and dropping the correction there landed the drone
    0.50 m from its take-off point."""
    hist = getattr(getattr(m, "shaft", None), "history", None)
    if not hist or m._goal is None or vio_corrects(m):
        return np.zeros(2)
    t_last = hist[-1][0]
    recent = np.array([a for t, a in hist if t_last - t <= 2.0], dtype=float)
    mean = recent.mean(axis=0)
    d = mean - np.asarray(m._goal[:2], dtype=float)
    n = float(np.hypot(*d))
    if not math.isfinite(n):
        return np.zeros(2)
    bound = m.settings.drift_bound_m
    if n <= bound:
        return d
    if len(recent) < 3 or float(np.max(np.hypot(*(recent - mean).T))) > 0.05:
        return np.zeros(2)
    return d * (bound / n)


def _update_goal_from_track(m: "Mission") -> None:
    """APPROACH: refine the goal from the chosen manhole's track as the drone comes nearer. Only a
    sighting from nearer than the one the goal came from counts, at most 0.9 × that range: the
    back-projection's error grows with the square of the range, and the worst sightings are the far
    ones the drone takes as it pitches into its first acceleration. A chosen track the tracker dropped
    (its centre jumped beyond the gate) is taken up again by the confirmed manhole nearest the goal,
    within ``track_update_max_m``."""
    det = m.io.detections
    if det is None or not m._track_id or m._goal is None or det is m._goal_detections:
        return
    m._goal_detections = det  # each frame's sightings once, at the range the drone had when they came
    pos = m._position()
    d_now = float(np.hypot(*(m._goal[:2] - pos[:2])))
    if m._goal_range_m is not None and d_now > 0.9 * m._goal_range_m:
        return
    found = [(float(np.hypot(*(np.asarray(x.center_map_m, dtype=float)[:2] - m._goal[:2]))), x) for x in det.manholes
             if x.confirmed and np.all(np.isfinite(np.asarray(x.center_map_m, dtype=float)))]
    found = [(d, x) for d, x in found if d <= m.settings.track_update_max_m]
    chosen = next((x for _, x in found if x.track_id == m._track_id), None)
    if chosen is None and found:
        chosen = min(found, key=lambda dx: dx[0])[1]
        m._track_id = int(chosen.track_id)
        if hasattr(m.detection, "set_selected"):
            m.detection.set_selected(m._track_id)
    if chosen is None:
        return
    m._goal[:2] = np.asarray(chosen.center_map_m, dtype=float)[:2]
    m._goal_range_m = d_now
    m.fly.route = [m.fly.above(m._goal)]


def vio_corrects(m: "Mission") -> bool:
    """A VIO correction moves the autopilot's estimate: the odometry is forwarded and the autopilot fuses
    its horizontal position (``bridge.fuses_vision_xy``; a bridge that does not say is taken at its word).
    Otherwise a correction would shift the mission's route and held points but not the estimate, and so
    move the drone by it: the way home is corrected by the drift the shaft shows instead."""
    return getattr(m, "vio", None) is not None and bool(getattr(getattr(m, "bridge", None), "fuses_vision_xy", True))


def correct_vio(m: "Mission", now: float) -> None:
    """At the bottom and in the climb (where the descent controller no longer keeps map positions of its
    own), correct the VIO's drift as the shaft localizer sees it: the goal is where the shaft's axis is, so
    ``goal − axis`` is how far the estimate has drifted. The forwarder adds it to the odometry as a reset
    (:meth:`onboard.vio.VioForwarder.correct`), and everything the mission keeps in ``map`` moves with the
    estimate: the shaft filter and its history, the flown path and its axes, the route, the held points."""
    s = m.settings
    if not vio_corrects(m) or s.vio_correction_m <= 0 or m.state not in (S.AT_BOTTOM, S.ASCEND) or m._goal is None:
        return
    if now - m._last_vio_correction_s < s.vio_correction_interval_s or not m.shaft.fresh(now):
        return
    d = m._goal[:2] - m.shaft.filtered
    n = float(np.hypot(*d))
    if n < s.vio_correction_m or n > s.drift_bound_m:
        return
    if n > 0.1:  # at most 0.1 m a step: depth frames in flight still carry the old frame's poses
        d = d * (0.1 / n)
    m._last_vio_correction_s = now
    why = f"the shaft localizer sees the axis {n * 1000:.0f} mm from the goal ({m.state.value})"
    try:
        m.vio.correct((float(d[0]), float(d[1])), why)
    except Exception:  # the forwarder's failure must not stop the mission: nothing was shifted
        import logging

        logging.getLogger(__name__).exception("VIO correction failed")
        return
    shift = np.array([d[0], d[1], 0.0])
    m.shaft.filtered = m.shaft.filtered + d
    m.shaft.history = [(t, a + d) for t, a in m.shaft.history]
    fly = m.fly
    fly.path = [p + shift for p in fly.path]
    fly.path_axis = [None if a is None else a + d for a in fly.path_axis]
    fly.route = [p + shift for p in fly.route]
    if fly.hold_point is not None:
        fly.hold_point = fly.hold_point + shift
    if fly.climb_xy is not None:
        fly.climb_xy = fly.climb_xy + d
    if m._bottom_point is not None:
        m._bottom_point = m._bottom_point + shift
    m._log(LogLevel.INFO, "vio_correction", f"VIO corrected by ({d[0]:+.3f}, {d[1]:+.3f}) m as a reset: {why}")
