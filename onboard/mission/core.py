"""The mission's orchestration: :class:`Mission` ties the state table, the failsafe monitor, the steering,
the vehicle jobs and the link together (see the package docstring for the flow)."""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass, replace
from typing import Any, Protocol, Sequence

import numpy as np

from sewerdrone import messages
from sewerdrone.messages import (
    Command,
    CommandAck,
    CommandName,
    Header,
    Keys,
    LogLevel,
    MissionState,
    MissionStateName as S,
    TargetReply,
    TargetRequest,
    VehicleState,
)
from sewerdrone.airframe import AIRFRAME
from sewerdrone.settings import check_name

from onboard.mission.ascent import AscentGuide
from onboard.mission.adapters import MissionLink
from onboard.mission.failsafe import Cause, FailsafeInputs, FailsafeMemory, Reaction, battery_reserve, check_failsafes
from onboard.mission.jobs import VehicleJobs
from onboard.mission.settings import MissionSettings
from onboard.mission.shaft import ShaftAxis
from onboard.mission.states import AIRBORNE, TARGET_STATES, Action, CommandContext, check_transition, decide_command
from onboard.mission.steering import Steering, v3, vec3
from onboard.mission import flight

log = logging.getLogger(__name__)

NODE = "mission"


class Bridge(Protocol):
    """What the mission needs from :class:`onboard.mavlink_bridge.MavlinkBridge`."""

    def state(self) -> VehicleState: ...
    def arm(self) -> None: ...
    def set_offboard(self) -> None: ...
    def land(self) -> None: ...
    def set_position_target(self, position_map_m: Sequence[float], yaw_rad: float | None = None, *, max_speed_m_s: float | None = None) -> None: ...


@dataclass(frozen=True)
class Incident:
    """Something that turned the mission since the take-off: the cause (a :class:`Cause` value, or
    ``operator``, ``descent_controller``, ``no_opening``, ``not_a_manhole``, ``take_off``, ``arming``),
    the state it was in, the state it went to and the reason."""

    cause: str
    state: str
    to: str
    reason: str


class Mission:
    """The mission state machine of one drone.

    Parameters
    ----------
    link : Link
        Zenoh (product) or in-memory (tests).
    drone_id : str
        This drone's name; keys are ``sewerdrone/<drone_id>/...``.
    bridge : Bridge
        The autopilot (:class:`onboard.mavlink_bridge.MavlinkBridge` or a test double).
    detection : object, optional
        ``resolve_target(TargetRequest) -> TargetReply`` and ``set_selected(track_id)``
        (:class:`onboard.detection.node.DetectionNode`). Without it, targets come from
        ``settings.fixed_goal_xy`` or :meth:`fly_to_goal`.
    descent, controller : object, optional
        ``latest_plan()``/``latest_shaft()`` (:class:`onboard.descent.node.DescentNode`) and
        ``update(plan, shaft, state, now_s) -> DescentSetpoint``
        (:class:`onboard.descent.controller.DescentController`). Without both, the descent follows the
        target's vertical axis down to ``settings.fallback_depth_m``.
    settings : MissionSettings
    vio : object, optional
        ``correct(delta_xy_m, reason)`` (:class:`onboard.vio.VioForwarder`): at the bottom of the shaft the
        VIO's drift, as the shaft localizer measures it, is corrected (a reset of the odometry).
    """

    def __init__(self, link: Any, drone_id: str, bridge: Bridge, *, detection: Any = None, descent: Any = None,
                 controller: Any = None, settings: MissionSettings = MissionSettings(), vio: Any = None,
                 clock_ns: Any = None) -> None:
        check_name("drone_id", drone_id)
        if not isinstance(settings, MissionSettings):
            raise ValueError(f"settings must be a MissionSettings, got {type(settings).__name__}")
        self.link = link
        self.drone_id = drone_id
        self.bridge = bridge
        self.detection = detection
        self.descent = descent
        self.controller = controller
        self.vio = vio
        self._last_vio_correction_s = -math.inf
        self._lock = threading.RLock()
        self._closing = threading.Event()
        self._now_s = 0.0
        self.io = MissionLink(link, drone_id, NODE, lambda: self._now_s, self._on_command, self._on_target, clock_ns=clock_ns)
        self.jobs = VehicleJobs(getattr(bridge, "spawn", None))
        self.shaft = ShaftAxis(settings)
        self.fly = Steering(bridge, settings, self._shaft_axis_xy, self._climb_lateral_xy)
        self.fly.ascent = AscentGuide(settings, lambda: self.descent, self._ascent_fallback) if settings.climb_by_top_tof else None
        self._settings = settings
        # state machine
        self.state = S.IDLE
        self.previous = S.IDLE
        self.reason = "waiting for take-off"
        self.incidents: list[Incident] = []  # since the last take-off
        self._entered_s = 0.0  # when the current state was entered (tick clock)
        self._held_state = S.IDLE
        self._home = np.zeros(3)
        self._goal: np.ndarray | None = None  # map x, y, z of the manhole centre
        self._track_id = 0
        self._goal_range_m: float | None = None  # how far the drone was from the goal when it was last estimated
        self._goal_detections: Any = None  # the Detections the goal was last refined from (each is used once)
        self._descend_requested = False
        self._fixed_goal_used = False
        self._land_in_offboard = False
        self._aligned_since: float | None = None
        self._goal_sighting: Any = None  # the ShaftEstimate ALIGN last corrected the goal from (each is used once)
        self._align_obs: list[tuple[float, float, float]] = []  # ALIGN's sightings: (height above the street, axis x, y)
        self._tof_tilt_rad: float | None = None  # the ToF camera's tilt as ALIGN's sightings measured it (None: not yet)
        self._no_opening_since: float | None = None
        self._vantage: np.ndarray | None = None  # where the drone was when the operator chose the target
        self._bottom_point: np.ndarray | None = None
        # inputs
        self._plan_stamp: int | None = None
        self._plan_seen_s: float | None = None
        self._stale_since: float | None = None
        self._rim_clear_s: float | None = None  # since when the body is below the rim (the drift rate's sightings)
        self._last_state: VehicleState | None = None
        self._fs = FailsafeMemory()
        self._sightings_key: tuple = ()
        self._sightings: tuple = ()  # the shaft's history as the failsafe monitor reads it (see _shaft_sightings)
        self._battery_hist: list[tuple[float, float]] = []
        # publishing
        self._last_state_pub = -math.inf
        self._last_health_pub = -math.inf
        self._tick_count = 0

    @property
    def settings(self) -> MissionSettings:
        return self._settings

    @settings.setter
    def settings(self, value: MissionSettings) -> None:
        if not isinstance(value, MissionSettings):
            raise ValueError(f"settings must be a MissionSettings, got {type(value).__name__}")
        self._settings = self.shaft.settings = self.fly.settings = value

    # -- lifecycle ----------------------------------------------------------------------------

    def start(self) -> None:
        """Declare the queryables, the liveliness token, and subscribe (see :class:`MissionLink`)."""
        self.io.start()
        with self._lock:
            self._queue_state()
        self.io.flush()

    def close(self) -> None:
        """Undeclare everything this mission declared (before the link's session is closed)."""
        self._closing.set()
        self.io.close()
        self.jobs.join(5.0)

    # -- operator commands and targets (link threads: validate, record, never block) ------------

    def _on_command(self, msg: Any) -> Any:
        if not isinstance(msg, Command):
            return CommandAck("", CommandName.HOLD, False, f"expected a Command, got {type(msg).__name__}", self.state)
        return self.command(msg.command, request_id=msg.request_id, operator=msg.operator)

    def _on_target(self, msg: Any) -> Any:
        if not isinstance(msg, TargetRequest):
            return TargetReply("", False, f"expected a TargetRequest, got {type(msg).__name__}")
        return self.select_target(msg)

    def command(self, command: CommandName | str, *, request_id: str = "", operator: str = "") -> CommandAck:
        """Apply an operator command if the current state allows it; the ack says why not otherwise."""
        try:
            cmd = CommandName(command)
        except ValueError:
            allowed = ", ".join(c.value for c in CommandName)
            return CommandAck(request_id, CommandName.HOLD, False, f"unknown command {command!r}; allowed: {allowed}", self.state)
        who = f" by {operator}" if operator else ""
        with self._lock:
            vs = self._last_state
            d = decide_command(cmd, CommandContext(
                self.state, self._held_state, self.jobs.busy, None if vs is None else bool(vs.connected),
                None if vs is None else float(vs.battery_pct), self.settings.min_takeoff_battery_pct, self._below_street()))
            if d.ok:
                self._apply(d.action, who)
            ack = CommandAck(request_id, cmd, d.ok, d.reason, self.state)
        self._log(LogLevel.INFO if d.ok else LogLevel.WARNING, "command", f"{cmd.value}{who}: {'accepted' if d.ok else 'rejected'}: {d.reason}")
        return ack

    def _apply(self, action: Action, who: str) -> None:
        if action == Action.ARM:
            self._transition(S.ARMING, f"take-off commanded{who}")
        elif action == Action.HOLD:
            self._enter_hold(f"hold commanded{who}")
        elif action == Action.RESUME:
            self._transition(self._held_state, f"resumed{who}", resume=True)
        elif action == Action.ASCEND:
            self._start_ascend(f"ascent commanded{who}")
        elif action == Action.ABORT:
            self._start_abort(f"abort commanded{who}", cause="operator")
        elif action == Action.LAND:
            self._transition(S.LAND, f"landing commanded{who}")
        elif action == Action.REQUEST_DESCENT:
            self._descend_requested = True

    def select_target(self, request: TargetRequest) -> TargetReply:
        """Resolve an operator's target with the detection node, validate it, and fly there."""
        if self.detection is None:
            return TargetReply(request.request_id, False, "no detection running on this drone: give a fixed goal (--goal X,Y)", request.track_id)
        try:
            reply = self.detection.resolve_target(request)
        except Exception as exc:  # the detector's failure must not take the mission down
            log.exception("resolve_target failed")
            return TargetReply(request.request_id, False, f"the detector could not resolve the target: {exc}", request.track_id)
        if not isinstance(reply, TargetReply):
            return TargetReply(request.request_id, False, "the detector gave no reply", request.track_id)
        if not reply.accepted or reply.goal_m is None:
            why = reply.reason or "the detector rejected the target"
            with self._lock:
                look = flight.look_closer(self, request, why)
            if look:
                self._log(LogLevel.INFO, "target", f"{why}: {look}")
            return TargetReply(request.request_id, False, f"{why}; {look}" if look else why, reply.track_id)
        out = self.fly_to_goal(reply.goal_m, track_id=reply.track_id, request_id=request.request_id, why=reply.reason)
        if out.accepted and reply.track_id and hasattr(self.detection, "set_selected"):
            try:
                self.detection.set_selected(reply.track_id)
            except Exception:
                log.exception("set_selected failed")
        return out

    def fly_to_goal(self, goal_m: Sequence[float], *, track_id: int = 0, request_id: str = "", why: str = "") -> TargetReply:
        """Validate a goal (the manhole centre in ``map``) against state, geofence, distance and the
        confirmed manholes, then APPROACH it at take-off altitude. ``goal_m`` may be (x, y) or (x, y, z)."""
        g = np.asarray(goal_m, dtype=float).reshape(-1)
        if g.shape not in ((2,), (3,)) or not np.all(np.isfinite(g)):
            return TargetReply(request_id, False, f"goal must be finite (x, y[, z]) in map, got {goal_m!r}", track_id)
        if g.shape == (2,):
            g = np.array([g[0], g[1], 0.0])
        with self._lock:
            reason = flight.check_goal(self.state, self._held_state, self._below_street(), g, self._home, self._position(), self.settings,
                                       flight.detector_manholes(self) if track_id and self.detection is not None else None)
            if reason and track_id:
                self.incidents.append(Incident("not_a_manhole" if "manhole" in reason else "target_refused", self.state.value,
                                               self.state.value, reason))
            ok = not reason
            if ok:
                self._goal = g
                self._goal_range_m = float(np.hypot(*(g[:2] - self._position()[:2])))
                self._track_id = int(track_id)
                self._descend_requested = self.settings.auto_descend
                text = f"target {('track %d' % track_id) if track_id else 'goal'} at ({g[0]:.2f}, {g[1]:.2f})"
                self._transition(S.APPROACH, text + (f": {why}" if why else ""))
                reason = f"approaching ({g[0]:.2f}, {g[1]:.2f}) at {self.settings.takeoff_altitude_m:.1f} m"
        self._log(LogLevel.INFO if ok else LogLevel.WARNING, "target", f"{'accepted' if ok else 'rejected'}: {reason}")
        return TargetReply(request_id, ok, reason, int(track_id), vec3(g) if ok else None)

    @property
    def _goal_sightings(self) -> int:
        """How many of the ToF camera's sightings corrected the goal since ALIGN began."""
        return len(self._align_obs)

    # -- transitions --------------------------------------------------------------------------

    def _transition(self, new: S, reason: str, *, resume: bool = False, cause: str = "") -> None:
        """Enter ``new`` (under the lock; it must be in the table); published at the next flush."""
        old = self.state
        check_transition(old, new)
        if new in (S.HOLD, S.FAILSAFE) and old not in (S.HOLD, S.FAILSAFE):
            self._held_state = old
        self.previous, self.state, self.reason = old, new, reason
        self._entered_s = self._now_s
        self._aligned_since = None
        if new == S.ALIGN and not resume:
            self._align_obs = []
            self._tof_tilt_rad = None
        self._stale_since = None
        if new != S.HOLD:
            self._fs = replace(self._fs, sensor_hold="")
        if new not in (S.HOLD, S.FAILSAFE):
            self.fly.hold_point = None
        if not resume:
            flight.on_enter(self, new)
        else:
            flight.on_resume(self, new)
        if new == S.ARMING:
            self.incidents = []
        if cause:
            self.incidents.append(Incident(cause, old.value, new.value, reason))
        level = LogLevel.WARNING if new in (S.HOLD, S.ABORT, S.FAILSAFE) else LogLevel.INFO
        log.info("mission %s → %s: %s", old.value, new.value, reason)
        self._queue_state()
        self._log(level, "transition", f"{old.value} → {new.value}: {reason}")

    def _enter_hold(self, reason: str, cause: str = "") -> None:
        self.fly.hold_point = self._position()
        self._transition(S.HOLD, reason, cause=cause)

    def _start_abort(self, reason: str, cause: str = "") -> None:
        self._transition(S.ABORT, reason, cause=cause)
        self.fly.set_route(self.fly.retrace_route(0, self._position(), self.shaft.filtered), self.settings.climb_speed_m_s)

    def _start_ascend(self, reason: str, cause: str = "") -> None:
        self._transition(S.ASCEND, reason, cause=cause)
        self.fly.set_route(self.fly.retrace_route(self.fly.descent_start_index, self._position(), self.shaft.filtered), self.settings.climb_speed_m_s)

    def _refuse_goal(self, cause: str, reason: str) -> None:
        """The goal is not (or no longer) a manhole to descend into: say so and ask the operator again,
        from where they chose it (the tracking camera looks ahead: over the wrong spot the manhole they
        want may be out of its view), else hovering where the drone is."""
        self._goal = None
        self._track_id = 0
        self._descend_requested = False
        back = self._vantage
        self._vantage = None
        pos = self._position()
        if back is not None and float(np.hypot(*(back[:2] - self._home[:2]))) <= self.settings.geofence_radius_m:
            where = f"back at ({back[0]:.2f}, {back[1]:.2f}), where it was chosen"
        else:
            back, where = pos, "from here"
        self._transition(S.AWAIT_TARGET, f"{reason}: choose the target again ({where})", cause=cause)
        self.fly.hold_point = np.asarray(back, dtype=float).copy()

    # -- the step -----------------------------------------------------------------------------

    def tick(self, now_s: float) -> None:
        """One step of the mission at time ``now_s`` (seconds; any monotonic clock)."""
        self._now_s = float(now_s)
        vs = self.bridge.state()
        with self._lock:
            self._last_state = vs
            self._tick_count += 1
            if self.state in AIRBORNE and self.state not in (S.ABORT, S.ASCEND, S.RETURN, S.LAND):
                self.fly.record_path(v3(vs.position_m), self.shaft.current(self._now_s))
            self._failsafes(vs, now_s)
            self._finish_job()
            flight.step(self, vs, now_s)
            flight.correct_vio(self, now_s)
            if now_s - self._last_state_pub >= 1.0 / self.settings.state_rate_hz:
                self._queue_state()
        self.io.vehicle_state(vs, now_s)
        self.io.pump_status_texts(self.bridge)
        if now_s - self._last_health_pub >= 1.0 / self.settings.health_rate_hz:
            self._last_health_pub = now_s
            self.io.health(vs, self.state, self.reason, ok=bool(vs.connected and self.state != S.FAILSAFE))
        self.io.standby.sync(self.state)
        self.io.flush()

    def _plan_fresh(self, now: float) -> bool:
        """A new, good plan (a new depth frame's capture stamp, ``ok``) since the last call: the staleness
        clock restarts. All-invalid depth frames give failed plans: those are not fresh."""
        if not self._use_descent_node():
            return False
        plan = self.descent.latest_plan()
        if plan is None:
            return False
        stamp = plan.header.stamp_ns
        if stamp == self._plan_stamp or not getattr(plan, "ok", False):
            return False
        self._plan_stamp, self._plan_seen_s = stamp, now
        return True

    def _use_descent_node(self) -> bool:
        return self.descent is not None and self.controller is not None

    def _ascent_fallback(self, cause: str, reason: str) -> None:
        """The top ToF camera failed in the climb (``top_tof_stale`` / ``top_tof_no_free_area``): record it as
        an incident and log it; the climb goes on along the flown path."""
        self.incidents.append(Incident(cause, self.state.value, self.state.value, reason))
        log.warning("climb: %s", reason)
        self._log(LogLevel.WARNING, "failsafe", reason)

    def _shaft_axis_xy(self, pos: np.ndarray, now: float) -> np.ndarray | None:
        return self.shaft.update(self.descent, pos, now)

    def _climb_lateral_xy(self, pos: np.ndarray, now: float) -> np.ndarray | None:
        """The climb steers laterally as the descent did: the descent controller's target from the newest
        plan and shaft fit of the bottom ToF camera (None without a fresh plan: the shaft's centre then)."""
        if not self._use_descent_node() or not hasattr(self.controller, "lateral_target"):
            return None
        shaft = self.descent.latest_shaft() if hasattr(self.descent, "latest_shaft") else None
        return self.controller.lateral_target(self.descent.latest_plan(), shaft, pos, now)

    def _position(self) -> np.ndarray:
        vs = self._last_state
        return v3(vs.position_m) if vs is not None else np.zeros(3)

    def _below_street(self) -> bool:
        """In the shaft: below the street after a descent began (an external PX4's ground may lie below the
        virtual street: climbing from it is not being in a shaft)."""
        return bool(self.fly.in_shaft and self._position()[2] < self.fly.street_z - 0.05 and self.state in AIRBORNE)

    @property
    def flown_path(self) -> list[tuple[float, float, float]]:
        """The recorded path (map, m) since the last take-off."""
        with self._lock:
            return [vec3(p) for p in self.fly.path]

    @property
    def outcome_reason(self) -> str:
        """Why the mission went as it did, naming the cause: the first incident since the take-off that
        turned it (``battery_reserve: battery at 68 %, below ...``, ``drift_rate: ...``, ``no_opening: ...``),
        else the last transition's reason."""
        with self._lock:
            first = next((i for i in self.incidents if i.to in ("ABORT", "ASCEND", "FAILSAFE", "LAND", "IDLE", "AWAIT_TARGET")), None)
            if first is None and self.incidents:
                first = self.incidents[0]
            return f"{first.cause}: {first.reason}" if first is not None else self.reason

    @property
    def goal_m(self) -> tuple[float, float, float] | None:
        g = self._goal
        return None if g is None else vec3(g)

    # -- failsafes ----------------------------------------------------------------------------

    def battery_reserve_pct(self, vs: VehicleState | None = None) -> tuple[float, str]:
        """The battery (%) needed to climb out, fly home and land from where the drone is now
        (:func:`onboard.mission.failsafe.battery_reserve`), and how it was computed."""
        vs = vs or self._last_state
        pos = v3(vs.position_m) if vs is not None else self._position()
        return battery_reserve(pos, self._home, self.fly.street_z, self.fly.in_shaft, self._battery_hist, self.settings)

    def _shaft_sightings(self) -> tuple:
        """The shaft filter's history as plain ``(t, (x, y))`` tuples for the failsafe monitor, made again
        only when the history changed (a sighting added, the old ones dropped, the list replaced by a
        correction or cleared), not on every tick."""
        h = self.shaft.history
        key = (id(h), len(h), h[0][0], h[-1][0]) if h else (id(h), 0)
        if key != self._sightings_key:
            self._sightings = tuple((t, (float(a[0]), float(a[1]))) for t, a in h)
            self._sightings_key = key
        return self._sightings

    def _failsafes(self, vs: VehicleState, now: float) -> None:
        """Ask the failsafe monitor and apply its reaction (see docs/failsafes.md)."""
        s, st = self.settings, self.state
        pos = v3(vs.position_m)
        inside = self._below_street() or (self.fly.in_shaft and st in (S.DESCEND, S.AT_BOTTOM))
        if self.fly.in_shaft and pos[2] < self.fly.street_z - AIRFRAME.height_m / 2:
            if self._rim_clear_s is None:
                self._rim_clear_s = now
        else:
            self._rim_clear_s = None
        if vs.connected and st in AIRBORNE and st not in (S.LAND, S.FAILSAFE, S.ABORT, S.RETURN, S.ASCEND) and 0.0 <= vs.battery_pct <= 100.0:
            self._battery_hist.append((now, float(vs.battery_pct)))
            while len(self._battery_hist) > 2 and now - self._battery_hist[0][0] > 60.0:
                self._battery_hist.pop(0)
        need, why = self.battery_reserve_pct(vs)
        fresh, age = False, 0.0
        if st == S.HOLD and self._held_state == S.DESCEND and self._stale_since is not None:
            fresh = self._plan_fresh(now)
        elif st == S.AT_BOTTOM and self._use_descent_node():
            self._plan_fresh(now)
            age = now - max(self.shaft.seen_s, self._plan_seen_s if self._plan_seen_s is not None else -math.inf, self._entered_s)
        g = self._goal
        io, tr = self.io, self.io.tracking
        v = check_failsafes(FailsafeInputs(
            now, st, self._held_state, bool(vs.connected), float(vs.heartbeat_age_s), vec3(pos), float(vs.battery_pct), need, why,
            vec3(self._home), self.fly.street_z, self.fly.in_shaft, inside, None if g is None else (float(g[0]), float(g[1])),
            self._shaft_sightings(), self._use_descent_node(), self._stale_since,
            fresh, age, self._entered_s, io.gs_seen, io.gs_alive, tr.seen, tr.ok_s, tr.bad, self.detection is not None,
            io.detections_seen_s, math.inf if self._rim_clear_s is None else self._rim_clear_s), self._fs, s)
        self._fs = v.memory
        if v.note:
            self._log(LogLevel.INFO, "failsafe", v.note)
        if v.cause in (Cause.DRIFT_BOUND, Cause.DRIFT_RATE):
            self.shaft.history = []
        c = v.cause.value
        if v.reaction == Reaction.FAILSAFE:
            self.fly.hold_point = pos
            self._transition(S.FAILSAFE, v.reason, cause=c)
        elif v.reaction == Reaction.HOLD:
            self._enter_hold(v.reason, cause=c)
        elif v.reaction == Reaction.RESUME:
            self._transition(self._held_state, v.reason, resume=True)
        elif v.reaction == Reaction.ABORT:
            self._start_abort(v.reason, cause=c)
        elif v.reaction == Reaction.ASCEND:
            self._start_ascend(v.reason, cause=c)

    # -- vehicle jobs -------------------------------------------------------------------------

    def _finish_job(self) -> None:
        job = self.jobs.poll()
        if job is None:
            return
        if job.name == "arm":
            if self.state != S.ARMING:
                return
            if job.error:
                self._transition(S.IDLE, f"arming failed: {job.error}", cause="arming")
            else:
                self._transition(S.TAKEOFF, "armed in OFFBOARD")
        elif job.name == "land" and job.error:
            self._log(LogLevel.ERROR, "land", f"land command failed: {job.error}; descending in OFFBOARD")
            pos = self._position()
            self._land_in_offboard = True
            self.fly.set_route([np.array([pos[0], pos[1], self._home[2] - 0.5])], self.settings.descent_speed_m_s)

    # -- publishing ---------------------------------------------------------------------------

    def _queue_state(self) -> None:
        self._last_state_pub = self._now_s
        g = self._goal
        self.io.queue(Keys.MISSION_STATE, MissionState(Header(self.io.clock_ns(), "map"), self.state, self.previous, self.reason,
                                                       None if g is None else vec3(g), self._track_id))

    def _log(self, level: LogLevel, event: str, message: str, node: str = NODE) -> None:
        self.io.log(level, event, message, node)


__all__ = ["Bridge", "Incident", "Mission", "MissionSettings", "NODE", "TARGET_STATES"]
