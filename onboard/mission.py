"""The onboard mission state machine: take off, find a manhole, fly over it, descend, come back, land.

::

    IDLE → ARMING → TAKEOFF → SEARCH → AWAIT_TARGET → APPROACH → ALIGN → DESCEND → AT_BOTTOM
         → ASCEND → RETURN → LAND → LANDED
    HOLD   from any airborne state (hover where it is; ``resume`` goes back)
    ABORT  from any airborne state: climb out of the shaft along the flown path (laterally on the
           shaft's centre as the ToF camera sees it, when it does), then RETURN and LAND
    FAILSAFE  the autopilot's heartbeat is lost (hover setpoints keep streaming; HOLD when it is back)

Every transition is published as :class:`~sewerdrone.messages.MissionState` on ``Keys.MISSION_STATE``
(and again at 2 Hz) and as a :class:`~sewerdrone.messages.LogEvent` on ``Keys.LOG``, always with a
reason. Operator commands arrive on the ``Keys.COMMAND`` queryable and are answered with a
:class:`~sewerdrone.messages.CommandAck`; target selections on ``Keys.TARGET`` with a
:class:`~sewerdrone.messages.TargetReply`.

:meth:`Mission.tick` does one step; the onboard process calls it at 20 Hz with ``time.monotonic()``,
tests call it with their own clock. Queryable handlers (on the link's threads) only validate and record a
transition under the lock; everything that blocks (arming, mode changes, landing) runs on one worker
thread, never on the link's threads and never in :meth:`tick`.

Failsafes (:meth:`Mission._failsafes`; the table fault → detection → reaction is docs/failsafes.md):
autopilot heartbeat lost → FAILSAFE (back: ABORT inside the shaft, HOLD outside); ground station's
liveliness lost → HOLD, ABORT after ``gs_loss_abort_s`` (inside the shaft: ABORT at once); depth frames
stale or all invalid in DESCEND → HOLD, resumed when they are back, ABORT after ``tof_stale_abort_s``
(at the bottom: ASCEND; in the climb: blind along the drift-corrected flown path); tracking camera black
or silent, or the detector silent, in SEARCH … ALIGN → HOLD, resumed when back, ABORT after
``tracking_loss_abort_s``; battery below the reserve computed from depth and distance
(:meth:`Mission.battery_reserve_pct`), geofence (distance, altitude, depth) or the shaft localizer
disagreeing with the autopilot's drift (bound or rate) → ABORT.

Inside the shaft the climb (ASCEND, ABORT) steers like the descent: the lateral setpoint (the shaft's free
centre seen by the ToF camera) goes straight to the autopilot with a lead, and the climb slows with the
lateral error and stops beyond ``shaft_lateral_stop_m``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from sewerdrone.geometry import yaw_from_quat_wxyz
from onboard.ladder import LadderTrack
from sewerdrone import messages
from sewerdrone.errors import CommandDenied, SettingsError, VehicleError
from sewerdrone.messages import (
    Command,
    CommandAck,
    CommandName,
    Header,
    Health,
    Keys,
    LogEvent,
    LogLevel,
    MissionState,
    MissionStateName as S,
    StreamStat,
    TargetReply,
    TargetRequest,
    VehicleState,
    key,
)
from sewerdrone.settings import check_name, check_range

log = logging.getLogger(__name__)

NODE = "mission"

#: States in which the drone is (or may be) in the air.
AIRBORNE = frozenset(
    {S.TAKEOFF, S.SEARCH, S.AWAIT_TARGET, S.APPROACH, S.ALIGN, S.DESCEND, S.AT_BOTTOM, S.ASCEND, S.RETURN, S.HOLD, S.ABORT, S.FAILSAFE, S.LAND}
)
#: States from which HOLD and ABORT are accepted.
INTERRUPTIBLE = frozenset(AIRBORNE - {S.LAND, S.FAILSAFE})
#: States in which a target may be chosen.
TARGET_STATES = frozenset({S.SEARCH, S.AWAIT_TARGET, S.HOLD})


class Bridge(Protocol):
    """What the mission needs from :class:`onboard.mavlink_bridge.MavlinkBridge`."""

    def state(self) -> VehicleState: ...
    def arm(self) -> None: ...
    def set_offboard(self) -> None: ...
    def land(self) -> None: ...
    def set_position_target(self, position_map_m: Sequence[float], yaw_rad: float | None = None, *, max_speed_m_s: float | None = None) -> None: ...


@dataclass(frozen=True)
class MissionSettings:
    """Tunables of the mission (metres, seconds, m/s; positions in ``map``).

    ``auto_descend`` starts the descent once aligned without the operator's ``start_descent``;
    ``auto_ascend`` leaves the bottom after ``bottom_dwell_s`` (else ``resume`` does).
    ``fixed_goal_xy`` flies to that goal when SEARCH is reached (no detection needed).
    ``fallback_depth_m`` is how far below the street the descent goes when there is no descent node
    (straight down the target's vertical axis). Inside the shaft routes fly at most
    ``shaft_speed_m_s`` and, with a fresh ShaftEstimate, laterally on the free area's centre (the axis,
    ``ladder_offset_m`` away from a seen ladder). ``descent_lead_s`` bounds how far below the drone the
    descent setpoint may be (speed × lead). ``street_z_m``: the street's ``map`` z, which altitudes
    refer to (None: the take-off height; 0 against an external PX4 whose ground lies below the
    virtual street, with the bridge's ``map_z_offset_m``).
    """

    takeoff_altitude_m: float = 2.0
    cruise_speed_m_s: float = 0.8
    climb_speed_m_s: float = 0.5
    descent_speed_m_s: float = 0.3
    descent_lead_s: float = 1.0
    shaft_speed_m_s: float = 0.3
    ladder_offset_m: float = 0.05
    shaft_smoothing: float = 0.3
    arrive_tolerance_m: float = 0.15
    align_tolerance_m: float = 0.08
    align_dwell_s: float = 2.0
    settle_speed_m_s: float = 0.15
    bottom_dwell_s: float = 5.0
    auto_descend: bool = False
    auto_ascend: bool = True
    fixed_goal_xy: tuple[float, float] | None = None
    street_z_m: float | None = None
    fallback_depth_m: float = 3.5
    geofence_radius_m: float = 30.0
    max_target_distance_m: float = 8.0
    shaft_correction_gain: float = 0.2
    max_shaft_correction_m: float = 0.4
    track_update_max_m: float = 0.5
    path_spacing_m: float = 0.1
    takeoff_timeout_s: float = 30.0
    arm_retry_s: float = 10.0
    tof_stale_s: float = 1.0
    tof_stale_abort_s: float = 3.0
    gs_loss_abort_s: float = 30.0
    battery_reserve_pct: float = 10.0
    min_takeoff_battery_pct: float = 30.0  # the reserve floor plus a whole inspection (~3 min) and margin
    battery_hover_life_s: float = 1200.0
    battery_margin: float = 1.5
    battery_margin_s: float = 30.0
    land_speed_m_s: float = 0.5
    max_altitude_m: float = 6.0
    max_depth_m: float = 12.0
    drift_bound_m: float = 0.5
    drift_rate_bound_m_s: float = 0.08
    tracking_stale_s: float = 2.0
    detection_stale_s: float = 5.0
    tracking_loss_abort_s: float = 10.0
    shaft_lead_gain: float = 2.0
    shaft_max_lead_m: float = 0.1
    shaft_lateral_tolerance_m: float = 0.05
    shaft_lateral_stop_m: float = 0.12
    state_rate_hz: float = 2.0
    health_rate_hz: float = 1.0

    def __post_init__(self) -> None:
        for name, lo, hi in (
            ("takeoff_altitude_m", 0.5, 20.0),
            ("cruise_speed_m_s", 0.05, 5.0),
            ("climb_speed_m_s", 0.05, 3.0),
            ("descent_speed_m_s", 0.05, 2.0),
            ("descent_lead_s", 0.1, 5.0),
            ("shaft_speed_m_s", 0.05, 2.0),
            ("ladder_offset_m", 0.0, 0.3),
            ("shaft_smoothing", 0.01, 1.0),
            ("arrive_tolerance_m", 0.01, 2.0),
            ("align_tolerance_m", 0.01, 1.0),
            ("align_dwell_s", 0.0, 60.0),
            ("settle_speed_m_s", 0.01, 2.0),
            ("bottom_dwell_s", 0.0, 600.0),
            ("fallback_depth_m", 0.0, 50.0),
            ("geofence_radius_m", 1.0, 1000.0),
            ("max_target_distance_m", 0.5, 1000.0),
            ("shaft_correction_gain", 0.0, 1.0),
            ("max_shaft_correction_m", 0.0, 2.0),
            ("track_update_max_m", 0.0, 5.0),
            ("path_spacing_m", 0.01, 1.0),
            ("takeoff_timeout_s", 1.0, 600.0),
            ("arm_retry_s", 0.0, 120.0),
            ("tof_stale_s", 0.1, 60.0),
            ("tof_stale_abort_s", 0.0, 600.0),
            ("gs_loss_abort_s", 0.0, 3600.0),
            ("battery_reserve_pct", 0.0, 100.0),
            ("min_takeoff_battery_pct", 0.0, 100.0),
            ("battery_hover_life_s", 10.0, 36000.0),
            ("battery_margin", 1.0, 10.0),
            ("battery_margin_s", 0.0, 3600.0),
            ("land_speed_m_s", 0.05, 5.0),
            ("max_altitude_m", 0.5, 500.0),
            ("max_depth_m", 0.5, 100.0),
            ("drift_bound_m", 0.05, 10.0),
            ("drift_rate_bound_m_s", 0.005, 5.0),
            ("tracking_stale_s", 0.1, 60.0),
            ("detection_stale_s", 0.1, 120.0),
            ("tracking_loss_abort_s", 0.0, 600.0),
            ("shaft_lead_gain", 0.0, 10.0),
            ("shaft_max_lead_m", 0.0, 0.5),
            ("shaft_lateral_tolerance_m", 0.005, 1.0),
            ("shaft_lateral_stop_m", 0.01, 2.0),
            ("state_rate_hz", 0.1, 50.0),
            ("health_rate_hz", 0.1, 50.0),
        ):
            check_range(f"mission.{name}", getattr(self, name), lo, hi)
        for name in ("auto_descend", "auto_ascend"):
            if not isinstance(getattr(self, name), bool):
                raise SettingsError(f"mission.{name}", f"must be true or false, got {getattr(self, name)!r}")
        if self.shaft_lateral_stop_m <= self.shaft_lateral_tolerance_m:
            raise SettingsError("mission.shaft_lateral_stop_m", f"must be larger than shaft_lateral_tolerance_m ({self.shaft_lateral_tolerance_m}), got {self.shaft_lateral_stop_m}")
        if self.max_altitude_m <= self.takeoff_altitude_m:
            raise SettingsError("mission.max_altitude_m", f"must be above takeoff_altitude_m ({self.takeoff_altitude_m}), got {self.max_altitude_m}")
        if self.street_z_m is not None:
            check_range("mission.street_z_m", self.street_z_m, -100.0, 100.0)
        g = self.fixed_goal_xy
        if g is not None and (
            len(g) != 2 or not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in g)
        ):
            raise SettingsError("mission.fixed_goal_xy", f"must be two finite numbers (x, y in map, m), got {g!r}")


@dataclass
class _Job:
    """One blocking vehicle action on the worker thread: its name, and its outcome once done."""

    name: str
    thread: threading.Thread
    done: bool = False
    error: str = ""


def _v(p: Sequence[float]) -> np.ndarray:
    return np.asarray(p, dtype=float).reshape(3)


def _vec3(p: Sequence[float]) -> tuple[float, float, float]:
    a = _v(p)
    return (float(a[0]), float(a[1]), float(a[2]))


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
    """

    def __init__(
        self,
        link: Any,
        drone_id: str,
        bridge: Bridge,
        *,
        detection: Any = None,
        descent: Any = None,
        controller: Any = None,
        settings: MissionSettings = MissionSettings(),
    ) -> None:
        check_name("drone_id", drone_id)
        if not isinstance(settings, MissionSettings):
            raise ValueError(f"settings must be a MissionSettings, got {type(settings).__name__}")
        self.link = link
        self.drone_id = drone_id
        self.bridge = bridge
        self.detection = detection
        self.descent = descent
        self.controller = controller
        self.settings = settings
        self._lock = threading.RLock()
        self._closing = threading.Event()
        self._outbox: list[tuple[str, Any]] = []
        self._handles: list[Any] = []
        self._token: Any = None
        # state machine
        self.state = S.IDLE
        self.previous = S.IDLE
        self.reason = "waiting for take-off"
        self._entered_s = 0.0  # when the current state was entered (tick clock)
        self._held_state = S.IDLE
        self._hold_point: np.ndarray | None = None
        self._home = np.zeros(3)
        self._street_z = 0.0  # map z of the street: the take-off height unless settings.street_z_m
        self._in_shaft = False  # a descent began and the drone has not come out yet
        self._yaw: float | None = None
        self._goal: np.ndarray | None = None  # map x, y, z of the manhole centre
        self._track_id = 0
        self._descend_requested = False
        self._fixed_goal_used = False
        self._land_in_offboard = False
        self._route: list[np.ndarray] = []
        self._route_speed = settings.cruise_speed_m_s
        self._aligned_since: float | None = None
        self._path: list[np.ndarray] = []  # flown path while airborne (for ABORT/ASCEND)
        self._descent_start_index = 0
        self._bottom_point: np.ndarray | None = None
        self._job: _Job | None = None
        self._pending_after_job: Callable[[], None] | None = None
        # inputs
        self._detections: Any = None
        self._gs_seen = False
        self._gs_alive = False
        self._gs_lost_since: float | None = None
        self._plan_stamp: int | None = None
        self._plan_stamp_any: int | None = None
        self._shaft_stamp: int | None = None
        self._shaft_seen_s = -math.inf
        self._shaft_filtered: np.ndarray | None = None
        self._plan_seen_s: float | None = None
        self._stale_since: float | None = None
        self._last_state: VehicleState | None = None
        self._ladder = LadderTrack()  # confirmed by sightings, then latched in this shaft (the ladder stays put)
        self._path_axis: list[np.ndarray | None] = []  # the filtered shaft axis when each path point was recorded
        self._climb_xy: np.ndarray | None = None  # the last lateral target of the climb inside the shaft
        self._tracking_seen = False
        self._tracking_ok_s = -math.inf  # tick time of the last usable tracking frame
        self._tracking_bad = ""  # why the last tracking frame was unusable
        self._det_seen_s: float | None = None  # tick time of the last Detections
        self._sensor_hold = ""  # HOLD entered by a sensor failsafe ("tracking", "depth"): resumes on its own
        self._sensor_hold_since = 0.0
        self._battery_hist: list[tuple[float, float]] = []
        self._fence_tripped = False
        self._drift_hist: list[tuple[float, np.ndarray]] = []
        # publishing
        self._last_state_pub = -math.inf
        self._last_health_pub = -math.inf
        self._tick_count = 0
        self._vs_count = 0
        self._rate_window: tuple[float, int] | None = None
        self._vs_rate_hz = 0.0
        self._now_s = 0.0

    # -- lifecycle ----------------------------------------------------------------------------

    def start(self) -> None:
        """Declare the queryables, the liveliness token, and subscribe to detections and to the ground
        station's liveliness."""
        d = self.drone_id
        self._handles.append(self.link.declare_queryable(key(d, Keys.COMMAND), self._on_command))
        self._handles.append(self.link.declare_queryable(key(d, Keys.TARGET), self._on_target))
        self._handles.append(self.link.subscribe(key(d, Keys.DETECTIONS), self._on_detections))
        self._handles.append(self.link.subscribe(key(d, Keys.TRACKING_IMAGE), self._on_tracking_image))
        self._handles.append(self.link.watch_liveliness(key(d, Keys.ALIVE + "/groundstation"), self._on_gs_liveliness))
        self._token = self.link.declare_token(key(d, Keys.ALIVE + "/onboard"))
        self._publish_state_now()
        self._flush()

    def close(self) -> None:
        """Undeclare everything this mission declared (before the link's session is closed)."""
        self._closing.set()
        handles, self._handles = self._handles, []
        if self._token is not None:
            handles.append(self._token)
            self._token = None
        for h in reversed(handles):
            try:
                h.close()
            except Exception:
                log.exception("closing a link handle failed")
        job = self._job
        if job is not None and job.thread.is_alive():
            job.thread.join(timeout=5.0)

    # -- link callbacks (link threads: validate, record, never block) -------------------------

    def _on_detections(self, _key: str, msg: Any) -> None:
        if isinstance(msg, messages.Detections):
            self._detections = msg
            self._det_seen_s = self._now_s

    def _on_tracking_image(self, _key: str, msg: Any) -> None:
        """Watch the tracking camera (cheaply: a sparse subsample): a black or flat frame is no frame
        for the detector and the visual odometry."""
        if not isinstance(msg, messages.Image):
            return
        try:
            arr = messages.image_to_array(msg)
        except Exception as exc:  # a bad frame is an unusable frame, not a crash
            self._tracking_bad = f"undecodable tracking frame: {exc}"
            self._tracking_seen = True
            return
        sub = np.asarray(arr[::16, ::16], dtype=float)
        self._tracking_seen = True
        if sub.size == 0 or not np.all(np.isfinite(sub)):
            self._tracking_bad = "tracking frame empty or not finite"
        elif float(sub.std()) < 2.0 and float(sub.mean()) < 20.0:
            self._tracking_bad = "tracking camera blacked out"
        elif float(sub.std()) < 1.0:
            self._tracking_bad = "tracking frames are flat (no texture)"
        else:
            self._tracking_bad = ""
            self._tracking_ok_s = self._now_s

    def _on_gs_liveliness(self, _key: str, alive: bool) -> None:
        with self._lock:
            if alive:
                self._gs_seen = True
            self._gs_alive = bool(alive)

    def _on_command(self, _key: str, msg: Any) -> Any:
        if not isinstance(msg, Command):
            return CommandAck("", CommandName.HOLD, False, f"expected a Command, got {type(msg).__name__}", self.state)
        try:
            ack = self.command(msg.command, request_id=msg.request_id, operator=msg.operator)
        finally:
            self._flush()
        return ack

    def _on_target(self, _key: str, msg: Any) -> Any:
        if not isinstance(msg, TargetRequest):
            return TargetReply("", False, f"expected a TargetRequest, got {type(msg).__name__}")
        try:
            return self.select_target(msg)
        finally:
            self._flush()

    # -- operator commands --------------------------------------------------------------------

    def command(self, command: CommandName | str, *, request_id: str = "", operator: str = "") -> CommandAck:
        """Apply an operator command if the current state allows it; the ack says why not otherwise."""
        try:
            cmd = CommandName(command)
        except ValueError:
            allowed = ", ".join(c.value for c in CommandName)
            return CommandAck(request_id, CommandName.HOLD, False, f"unknown command {command!r}; allowed: {allowed}", self.state)
        who = f" by {operator}" if operator else ""
        with self._lock:
            ok, reason = self._apply_command(cmd, who)
            ack = CommandAck(request_id, cmd, ok, reason, self.state)
        level = LogLevel.INFO if ok else LogLevel.WARNING
        self._log(level, "command", f"{cmd.value}{who}: {'accepted' if ok else 'rejected'}: {reason}")
        return ack

    def _apply_command(self, cmd: CommandName, who: str) -> tuple[bool, str]:
        st = self.state
        if cmd == CommandName.TAKEOFF:
            if st not in (S.IDLE, S.LANDED):
                return False, f"take-off only from IDLE or LANDED, the drone is in {st.value}"
            if self._job is not None and not self._job.done:
                return False, f"the autopilot is busy ({self._job.name})"
            vs = self._last_state
            if vs is not None and not vs.connected:
                return False, "no heartbeat from the autopilot"
            if vs is not None and vs.battery_pct < self.settings.min_takeoff_battery_pct:
                return False, (f"battery {vs.battery_pct:.0f} % is below the {self.settings.min_takeoff_battery_pct:.0f} % "
                               "needed to take off (the reserve to climb out and return, plus an inspection)")
            self._transition(S.ARMING, f"take-off commanded{who}")
            return True, "arming"
        if cmd == CommandName.HOLD:
            if st == S.HOLD:
                return False, "already holding"
            if st not in INTERRUPTIBLE:
                return False, f"hold only in the air, the drone is in {st.value}"
            self._enter_hold(f"hold commanded{who}")
            return True, "holding position"
        if cmd == CommandName.RESUME:
            if st == S.HOLD:
                back = self._held_state
                self._transition(back, f"resumed{who}", resume=True)
                return True, f"resuming {back.value}"
            if st == S.AT_BOTTOM:
                self._start_ascend(f"ascent commanded{who}")
                return True, "ascending"
            return False, f"nothing to resume in {st.value} (resume works in HOLD and AT_BOTTOM)"
        if cmd == CommandName.ABORT:
            if st == S.ABORT:
                return False, "already aborting"
            if st not in INTERRUPTIBLE:
                return False, f"abort only in the air, the drone is in {st.value}"
            self._start_abort(f"abort commanded{who}")
            return True, "climbing out along the flown path, then return and land"
        if cmd == CommandName.LAND:
            if st == S.LAND:
                return False, "already landing"
            if st not in INTERRUPTIBLE:
                return False, f"land only in the air, the drone is in {st.value}"
            if self._below_street():
                return False, "the drone is inside the shaft: abort first to climb out"
            self._transition(S.LAND, f"landing commanded{who}")
            return True, "landing here"
        if cmd == CommandName.START_DESCENT:
            if st == S.ALIGN:
                self._descend_requested = True
                return True, "descent starts once aligned over the manhole"
            if st == S.APPROACH:
                self._descend_requested = True
                return True, "descent will start once over the manhole and aligned"
            if st == S.HOLD and self._held_state in (S.ALIGN, S.APPROACH):
                self._descend_requested = True
                return True, f"descent will start after resume ({self._held_state.value})"
            if st == S.DESCEND:
                return False, "already descending"
            return False, f"start_descent needs a target first (APPROACH or ALIGN), the drone is in {st.value}"
        return False, f"unhandled command {cmd.value}"

    # -- targets ------------------------------------------------------------------------------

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
            return TargetReply(request.request_id, False, reply.reason or "the detector rejected the target", reply.track_id)
        out = self.fly_to_goal(reply.goal_m, track_id=reply.track_id, request_id=request.request_id, why=reply.reason)
        if out.accepted and reply.track_id and hasattr(self.detection, "set_selected"):
            try:
                self.detection.set_selected(reply.track_id)
            except Exception:
                log.exception("set_selected failed")
        return out

    def fly_to_goal(
        self, goal_m: Sequence[float], *, track_id: int = 0, request_id: str = "", why: str = ""
    ) -> TargetReply:
        """Validate a goal (the manhole centre in ``map``) against state, geofence and distance, then
        APPROACH it at take-off altitude. ``goal_m`` may be (x, y) or (x, y, z)."""
        g = np.asarray(goal_m, dtype=float).reshape(-1)
        if g.shape not in ((2,), (3,)) or not np.all(np.isfinite(g)):
            return TargetReply(request_id, False, f"goal must be finite (x, y[, z]) in map, got {goal_m!r}", track_id)
        if g.shape == (2,):
            g = np.array([g[0], g[1], 0.0])
        with self._lock:
            ok, reason = self._check_goal(g)
            if ok:
                self._goal = g
                self._track_id = int(track_id)
                self._descend_requested = self.settings.auto_descend
                text = f"target {('track %d' % track_id) if track_id else 'goal'} at ({g[0]:.2f}, {g[1]:.2f})"
                self._transition(S.APPROACH, text + (f": {why}" if why else ""))
                reason = f"approaching ({g[0]:.2f}, {g[1]:.2f}) at {self.settings.takeoff_altitude_m:.1f} m"
        self._log(LogLevel.INFO if ok else LogLevel.WARNING, "target", f"{'accepted' if ok else 'rejected'}: {reason}")
        return TargetReply(request_id, ok, reason, int(track_id), _vec3(g) if ok else None)

    def _check_goal(self, g: np.ndarray) -> tuple[bool, str]:
        st = self.state
        if st not in TARGET_STATES:
            return False, f"targets are taken in SEARCH, AWAIT_TARGET or HOLD, the drone is in {st.value}"
        if st == S.HOLD and self._held_state not in (S.SEARCH, S.AWAIT_TARGET, S.APPROACH, S.ALIGN):
            return False, f"holding during {self._held_state.value}: resume or abort first"
        if self._below_street():
            return False, "the drone is inside the shaft"
        s = self.settings
        from_home = float(np.hypot(*(g[:2] - self._home[:2])))
        if from_home > s.geofence_radius_m:
            return False, f"goal is {from_home:.1f} m from the take-off point, outside the {s.geofence_radius_m:.0f} m geofence"
        pos = self._position()
        dist = float(np.hypot(*(g[:2] - pos[:2])))
        if dist > s.max_target_distance_m:
            return False, f"goal is {dist:.1f} m away, farther than the {s.max_target_distance_m:.1f} m limit"
        return True, ""

    # -- transitions --------------------------------------------------------------------------

    def _transition(self, new: S, reason: str, *, resume: bool = False) -> None:
        """Enter ``new`` (under the lock); published at the next flush."""
        old = self.state
        if new in (S.HOLD, S.FAILSAFE) and old not in (S.HOLD, S.FAILSAFE):
            self._held_state = old
        self.previous, self.state, self.reason = old, new, reason
        self._entered_s = self._now_s
        self._aligned_since = None
        self._stale_since = None
        if new != S.HOLD:
            self._sensor_hold = ""
        if new not in (S.HOLD, S.FAILSAFE):
            self._hold_point = None
        if not resume:
            self._on_enter(new)
        else:
            self._on_resume(new)
        level = LogLevel.WARNING if new in (S.HOLD, S.ABORT, S.FAILSAFE) else LogLevel.INFO
        log.info("mission %s → %s: %s", old.value, new.value, reason)
        self._queue_state()
        self._queue(
            key(self.drone_id, Keys.LOG),
            LogEvent(Header(messages.now_ns()), level, NODE, "transition", f"{old.value} → {new.value}: {reason}"),
        )

    def _on_enter(self, new: S) -> None:
        s = self.settings
        pos = self._position()
        if new == S.ARMING:
            self._home = pos.copy()
            self._street_z = float(pos[2]) if s.street_z_m is None else float(s.street_z_m)
            self._in_shaft = False
            self._path = []
            self._path_axis = []
            self._descent_start_index = 0
            self._ladder.reset()
            self._fence_tripped = False
            self._battery_hist = []
            self._drift_hist = []
            self._fixed_goal_used = False
            self._land_in_offboard = False
            self._shaft_filtered = None
            vs = self._last_state
            self._yaw = yaw_from_quat_wxyz(vs.orientation_wxyz) if vs is not None else None
            self._start_job("arm", self._arm_sequence)
        elif new == S.TAKEOFF:
            self._set_route([np.array([self._home[0], self._home[1], self._street_z + s.takeoff_altitude_m])], s.climb_speed_m_s)
        elif new == S.APPROACH and self._goal is not None:
            self._set_route([self._above(self._goal)], s.cruise_speed_m_s)
        elif new == S.DESCEND:
            self._descent_start_index = len(self._path)
            self._in_shaft = True
            self._ladder.reset()
            self._shaft_filtered = None
            self._drift_hist = []
            if self.controller is not None and hasattr(self.controller, "reset"):
                self.controller.reset()  # a new descent: forget the last one's holds and path
            if not self._use_descent_node() and self._goal is not None:
                bottom = np.array([self._goal[0], self._goal[1], self._street_z - s.fallback_depth_m])
                self._set_route([bottom], s.descent_speed_m_s)
            self._plan_stamp = None
            self._plan_seen_s = None
        elif new == S.AT_BOTTOM:
            self._bottom_point = pos.copy()
        elif new == S.RETURN:
            self._in_shaft = False
            alt = self._street_z + s.takeoff_altitude_m
            self._set_route([np.array([pos[0], pos[1], alt]), np.array([self._home[0], self._home[1], alt])], s.cruise_speed_m_s)
        elif new == S.LAND:
            self._start_job("land", self.bridge.land)
        elif new in (S.HOLD, S.FAILSAFE):
            if self._hold_point is None:
                self._hold_point = pos.copy()

    def _on_resume(self, new: S) -> None:
        # re-aim the state's route from where the drone is now (the route itself is kept)
        self._hold_point = None
        if new == S.DESCEND:
            self._plan_seen_s = None  # the staleness clock restarts at the resume
        if new == S.LAND:
            self._start_job("land", self.bridge.land)

    def _enter_hold(self, reason: str) -> None:
        self._hold_point = self._position()
        self._transition(S.HOLD, reason)

    def _start_abort(self, reason: str) -> None:
        self._transition(S.ABORT, reason)
        self._set_route(self._retrace_route(0), self.settings.climb_speed_m_s)

    def _start_ascend(self, reason: str) -> None:
        self._transition(S.ASCEND, reason)
        self._set_route(self._retrace_route(self._descent_start_index), self.settings.climb_speed_m_s)

    def _retrace_route(self, start_index: int) -> list[np.ndarray]:
        """Back along the flown path until out of the shaft (at take-off altitude over the manhole)."""
        s = self.settings
        alt = self._street_z + s.takeoff_altitude_m
        street = self._street_z
        pos = self._position()
        route: list[np.ndarray] = []
        if pos[2] < alt - s.arrive_tolerance_m and not self._in_shaft:
            route.append(np.array([pos[0], pos[1], alt]))  # not in a shaft: straight up
        elif pos[2] < alt - s.arrive_tolerance_m:
            path = self._path[start_index:]
            if path:  # start from the flown point nearest to where the drone is now
                nearest = int(np.argmin([float(np.linalg.norm(p - pos)) for p in path]))
                path = path[: nearest + 1]
            shift = self._path_drift_shifts(start_index, len(path))
            for p, d in zip(reversed(path), reversed(shift)):
                route.append(p + d)
                if p[2] >= street + 0.5 * s.takeoff_altitude_m and p[2] >= pos[2]:
                    break  # out of the shaft: the rest is plain air
            top = route[-1] if route else pos
            route.append(np.array([top[0], top[1], alt]))
        return route

    def _path_drift_shifts(self, start: int, n: int) -> list[np.ndarray]:
        """For the path points ``start … start+n-1``: how far (x, y) the autopilot's estimate has drifted
        since each was recorded, by the shaft's axis then and now (the newest axis the ToF saw). Points
        recorded before the axis was seen take the nearest later one's shift; none at all: no shift."""
        now_axis = self._shaft_filtered
        axes = self._path_axis[start : start + n]
        axes = axes + [None] * (n - len(axes))
        out = [np.zeros(3) for _ in range(n)]
        if now_axis is None:
            return out
        nxt: np.ndarray | None = None
        for i in range(n - 1, -1, -1):  # propagate down the list from the deepest known point
            if axes[i] is not None:
                nxt = axes[i]
        last: np.ndarray | None = None
        for i in range(n):
            a = axes[i] if axes[i] is not None else (last if last is not None else nxt)
            if axes[i] is not None:
                last = axes[i]
            if a is not None:
                d = now_axis - a
                n_d = float(np.hypot(*d))
                out[i][:2] = d if n_d <= 0.5 else d * (0.5 / n_d)
        return out

    # -- the step -----------------------------------------------------------------------------

    def tick(self, now_s: float) -> None:
        """One step of the mission at time ``now_s`` (seconds; any monotonic clock)."""
        self._now_s = float(now_s)
        vs = self.bridge.state()
        with self._lock:
            self._last_state = vs
            self._tick_count += 1
            self._record_path(vs)
            self._failsafes(vs, now_s)
            self._finish_job()
            self._step(vs, now_s)
            if now_s - self._last_state_pub >= 1.0 / self.settings.state_rate_hz:
                self._queue_state()
        self._vs_count += 1
        self._queue(key(self.drone_id, Keys.VEHICLE_STATE), vs)
        self._pump_status_texts()
        self._rates(now_s)
        if now_s - self._last_health_pub >= 1.0 / self.settings.health_rate_hz:
            self._last_health_pub = now_s
            self._queue(key(self.drone_id, Keys.HEALTH + "/mission"), self._health(vs))
        self._flush()

    def _step(self, vs: VehicleState, now: float) -> None:
        s = self.settings
        st = self.state
        pos = _v(vs.position_m)
        if st in (S.IDLE, S.ARMING, S.LANDED):
            return
        if st in (S.HOLD, S.FAILSAFE):
            hp = self._hold_point if self._hold_point is not None else pos
            if self._inside_shaft(pos):
                self._hold_in_shaft(hp, pos, now)
            else:
                self._hold_at(hp)
            return
        if st == S.TAKEOFF:
            if self._follow_route(pos):
                self._transition(S.SEARCH, f"reached {s.takeoff_altitude_m:.1f} m")
            elif now - self._entered_s > s.takeoff_timeout_s:
                self._transition(S.LAND, f"take-off did not reach {s.takeoff_altitude_m:.1f} m within {s.takeoff_timeout_s:.0f} s")
            return
        if st in (S.SEARCH, S.AWAIT_TARGET):
            self._hold_at(self._hover_point(pos))
            if s.fixed_goal_xy is not None and not self._fixed_goal_used:
                self._fixed_goal_used = True
                self.fly_to_goal(s.fixed_goal_xy, why="fixed goal from the settings")
                return
            if st == S.SEARCH:
                found = self._confirmed_manholes()
                if found:
                    ids = ", ".join(str(m.track_id) for m in found)
                    self._transition(S.AWAIT_TARGET, f"manhole(s) found (track {ids}): waiting for the operator's choice")
            return
        if st == S.APPROACH:
            self._update_goal_from_track()
            if self._follow_route(pos) and self._speed(vs) < s.settle_speed_m_s:
                self._transition(S.ALIGN, "over the target")
            return
        if st == S.ALIGN:
            self._align(vs, now)
            return
        if st == S.DESCEND:
            self._descend(vs, now)
            return
        if st == S.AT_BOTTOM:
            # hover on the shaft's free centre as the ToF sees it, not on the drifting estimate
            self._hold_in_shaft(self._bottom_point if self._bottom_point is not None else pos, pos, now)
            if s.auto_ascend and now - self._entered_s >= s.bottom_dwell_s:
                self._start_ascend(f"{s.bottom_dwell_s:.0f} s at the bottom")
            return
        if st == S.ASCEND:
            if self._climb_step(pos, now):
                self._transition(S.RETURN, "out of the shaft")
            return
        if st == S.ABORT:
            if self._climb_step(pos, now):
                self._transition(S.RETURN, "out of the shaft after abort" if self._descent_start_index else "abort: returning")
            return
        if st == S.RETURN:
            if self._follow_route(pos) and self._speed(vs) < s.settle_speed_m_s:
                self._transition(S.LAND, "over the take-off point")
            return
        if st == S.LAND:
            if self._land_in_offboard:
                self._follow_route(pos)
            if self._job is None and (vs.landed and not vs.armed):
                self._transition(S.LANDED, "landed and disarmed")
            elif self._job is None and vs.landed and now - self._entered_s > 10.0:
                self._transition(S.LANDED, "on the ground")
            return

    # -- state helpers ------------------------------------------------------------------------

    def _align(self, vs: VehicleState, now: float) -> None:
        s = self.settings
        pos = _v(vs.position_m)
        goal = self._above(self._goal)
        self._correct_goal_from_shaft(pos)
        goal = self._above(self._goal)
        self.bridge.set_position_target(_vec3(goal), self._yaw, max_speed_m_s=s.cruise_speed_m_s)
        err = float(np.hypot(*(pos[:2] - goal[:2])))
        if err <= s.align_tolerance_m and self._speed(vs) < s.settle_speed_m_s:
            if self._aligned_since is None:
                self._aligned_since = now
        else:
            self._aligned_since = None
        aligned = self._aligned_since is not None and now - self._aligned_since >= s.align_dwell_s
        if aligned and (self._descend_requested or s.auto_descend):
            why = "start_descent" if self._descend_requested and not s.auto_descend else "auto descent"
            self._transition(S.DESCEND, f"aligned within {err * 1000:.0f} mm ({why})")

    def _descend(self, vs: VehicleState, now: float) -> None:
        s = self.settings
        pos = _v(vs.position_m)
        if not self._use_descent_node():
            if self._follow_route(pos):
                self._transition(S.AT_BOTTOM, f"{s.fallback_depth_m:.1f} m below the street (no descent node)")
            return
        plan = self.descent.latest_plan()
        shaft = self.descent.latest_shaft() if hasattr(self.descent, "latest_shaft") else None
        self._plan_fresh(now)
        if self._plan_seen_s is None:
            self._plan_seen_s = self._entered_s  # no plan yet: the clock starts at DESCEND
        age = now - self._plan_seen_s
        if age > s.tof_stale_s:
            if plan is not None and not plan.ok:
                why = f"no usable descent plan for {age:.1f} s: {plan.reason or 'no reason given'}"
            else:
                why = f"descent plan stale ({age:.1f} s without a new depth frame)"
            self._enter_hold(why)
            self._stale_since = now
            return
        self._shaft_axis_xy(pos, now)  # keeps the shaft filter (flown path's drift, drift check) current
        sp = self.controller.update(plan, shaft, vs, now)
        reason = getattr(sp, "reason", "")
        if getattr(sp, "climb_out", False):
            self._start_abort(f"descent controller: {reason or 'climb out'}")
            return
        if getattr(sp, "done", False):
            self._transition(S.AT_BOTTOM, f"descent done: {reason}" if reason else "descent done")
            return
        target = getattr(sp, "position_m", None)
        if target is None or not np.all(np.isfinite(np.asarray(target, dtype=float))):
            if self._hold_point is None:
                self._hold_point = pos.copy()
            self._hold_at(self._hold_point)
            return
        self._hold_point = None
        # Lateral corrections go straight to the autopilot (a rate-limited carrot would lag them in
        # the shaft's gusts); the descent speed is bounded by keeping the vertical setpoint within
        # one second of travel at the controller's speed (the autopilot's z gain is about 1/s).
        t = np.asarray(target, dtype=float).copy()
        speed = max(0.0, float(getattr(sp, "max_descent_speed_m_s", 0.0) or 0.0))
        t[2] = max(t[2], pos[2] - speed * s.descent_lead_s) if t[2] < pos[2] else t[2]
        yaw = getattr(sp, "yaw_rad", None)
        yaw = self._yaw if yaw is None or not math.isfinite(float(yaw)) else float(yaw)
        self.bridge.set_position_target(_vec3(t), yaw)

    def _plan_fresh(self, now: float) -> bool:
        """A new, good plan (a new depth frame's capture stamp, ``ok``) since the last call: the
        staleness clock restarts. All-invalid depth frames give failed plans: those are not fresh."""
        if not self._use_descent_node():
            return False
        plan = self.descent.latest_plan()
        if plan is None:
            return False
        stamp = plan.header.stamp_ns
        self._plan_stamp_any = stamp
        if stamp == self._plan_stamp or not getattr(plan, "ok", False):
            return False
        self._plan_stamp, self._plan_seen_s = stamp, now
        return True

    def _use_descent_node(self) -> bool:
        return self.descent is not None and self.controller is not None

    def _correct_goal_from_shaft(self, pos: np.ndarray) -> None:
        """Over the manhole the ToF camera sees the shaft: nudge the goal towards its axis (the visual
        odometry drifts; the shaft does not)."""
        s = self.settings
        if self.descent is None or not hasattr(self.descent, "latest_shaft") or s.shaft_correction_gain <= 0:
            return
        shaft = self.descent.latest_shaft()
        if shaft is None or not getattr(shaft, "ok", False):
            return
        axis = pos[:2] + np.asarray(shaft.offset_m, dtype=float)
        delta = axis - self._goal[:2]
        dist = float(np.hypot(*delta))
        if dist > s.max_shaft_correction_m or dist < 1e-4:
            return
        self._goal[:2] += s.shaft_correction_gain * delta

    def _update_goal_from_track(self) -> None:
        det = self._detections
        if det is None or not self._track_id:
            return
        for m in det.manholes:
            if m.track_id == self._track_id and m.confirmed:
                c = np.asarray(m.center_map_m, dtype=float)
                if np.all(np.isfinite(c)) and float(np.hypot(*(c[:2] - self._goal[:2]))) <= self.settings.track_update_max_m:
                    self._goal[:2] = c[:2]
                    self._route = [self._above(self._goal)]
                return

    def _confirmed_manholes(self) -> list[Any]:
        det = self._detections
        return [] if det is None else [m for m in det.manholes if m.confirmed]

    def _set_route(self, points: list[np.ndarray], speed_m_s: float) -> None:
        self._route = [np.asarray(p, dtype=float).copy() for p in points]
        self._route_speed = float(speed_m_s)
        self._climb_xy = None

    def _follow_route(self, pos: np.ndarray) -> bool:
        """Steer along the route (through the bridge's rate-limited carrot); True when its last point
        is reached."""
        tol = self.settings.arrive_tolerance_m
        if self._climb_xy is not None:  # just out of the shaft: no jump back to the drifted path at the rim
            for p in self._route:
                p[:2] = self._climb_xy
            self._climb_xy = None
        while len(self._route) > 1 and float(np.linalg.norm(pos - self._route[0])) <= max(tol, 0.2):
            self._route.pop(0)
        if not self._route:
            self._hold_at(pos if self._hold_point is None else self._hold_point)
            if self._hold_point is None:
                self._hold_point = pos.copy()
            return True
        target = self._route[0].copy()
        speed = self._route_speed
        if self._in_shaft and pos[2] < self._street_z:  # inside the shaft: gusts, walls within a hand's width
            speed = min(speed, self.settings.shaft_speed_m_s)
        self.bridge.set_position_target(_vec3(target), self._yaw, max_speed_m_s=speed)
        return len(self._route) == 1 and float(np.linalg.norm(pos - target)) <= tol

    def _inside_shaft(self, pos: np.ndarray) -> bool:
        """In the shaft or still near its rim (the body is clear half a metre above the street)."""
        return bool(self._in_shaft and pos[2] < self._street_z + 0.5)

    def _lead_xy(self, target_xy: np.ndarray, pos_xy: np.ndarray) -> np.ndarray:
        """A lateral setpoint leading the target by ``shaft_lead_gain`` × the error (clipped to
        ``shaft_max_lead_m``): the autopilot's position loop is soft against the shaft's gusts, as in
        the descent controller."""
        s = self.settings
        lead = s.shaft_lead_gain * (target_xy - pos_xy)
        n = float(np.hypot(*lead))
        if n > s.shaft_max_lead_m:
            lead *= s.shaft_max_lead_m / n
        return target_xy + lead

    def _climb_step(self, pos: np.ndarray, now: float) -> bool:
        """ASCEND / ABORT: True when the route's last point is reached.

        Inside the shaft the route (the flown path reversed, drift-corrected by the shaft's axis when it
        was built) sets the height; laterally the drone flies on the free area's centre the ToF camera
        sees now (no fresh estimate: the drift-corrected flown path). As in the descent, the lateral
        setpoint goes straight to the autopilot with a lead (a rate-limited carrot lags it in the
        gusts), and the climb slows with the lateral error and stops beyond ``shaft_lateral_stop_m``
        (a shaft may narrow upwards: never rise into a rim off-centre).
        """
        s = self.settings
        if not self._inside_shaft(pos) or not self._route:
            return self._follow_route(pos)
        axis = self._shaft_axis_xy(pos, now)
        while len(self._route) > 1 and abs(float(pos[2] - self._route[0][2])) <= max(s.arrive_tolerance_m, 0.2):
            self._route.pop(0)
        wp = self._route[0]
        lat = axis if axis is not None else wp[:2].copy()
        self._climb_xy = lat.copy()
        err = float(np.hypot(*(lat - pos[:2])))
        v = min(self._route_speed, s.shaft_speed_m_s)
        if axis is None:
            v *= 0.5  # blind: slower
        if err >= s.shaft_lateral_stop_m:
            v = 0.0
        elif err > s.shaft_lateral_tolerance_m:
            v *= (s.shaft_lateral_stop_m - err) / (s.shaft_lateral_stop_m - s.shaft_lateral_tolerance_m)
        z = float(wp[2])
        if z > pos[2]:
            z = min(z, float(pos[2]) + v * s.descent_lead_s)
        else:
            z = max(z, float(pos[2]) - v * s.descent_lead_s)
        sp_xy = self._lead_xy(lat, pos[:2])
        self.bridge.set_position_target((float(sp_xy[0]), float(sp_xy[1]), z), self._yaw)
        return False

    def _hold_in_shaft(self, point: np.ndarray, pos: np.ndarray, now: float) -> None:
        """Hover at ``point``'s height inside the shaft, laterally on the shaft's free centre when the ToF
        sees it (the held point is in the drifting estimate), with the lateral lead."""
        axis = self._shaft_axis_xy(pos, now)
        lat = axis if axis is not None else np.asarray(point[:2], dtype=float)
        sp_xy = self._lead_xy(lat, pos[:2])
        self.bridge.set_position_target((float(sp_xy[0]), float(sp_xy[1]), float(point[2])), self._yaw)

    def _shaft_axis_xy(self, pos: np.ndarray, now: float) -> np.ndarray | None:
        """The free area's centre in ``map`` x, y from fresh, good ShaftEstimates (None otherwise).

        The estimate's ``axis_xy_m`` was computed with the pose at its frame's time (no latency error);
        new frames are averaged (exponentially, ``shaft_smoothing``) because single fits jitter by
        centimetres while the autopilot's drift against the shaft changes slowly.
        """
        if self.descent is None or not hasattr(self.descent, "latest_shaft"):
            return None
        sh = self.descent.latest_shaft()
        if sh is None or not getattr(sh, "ok", False):
            return self._shaft_filtered if self._shaft_filtered is not None and now - self._shaft_seen_s <= self.settings.tof_stale_s else None
        stamp = sh.header.stamp_ns
        if stamp != self._shaft_stamp:
            self._shaft_stamp = stamp
            axis = np.asarray(sh.axis_xy_m, dtype=float)
            if axis.shape != (2,) or not np.all(np.isfinite(axis)):
                off = np.asarray(sh.offset_m, dtype=float)
                if off.shape != (2,) or not np.all(np.isfinite(off)):
                    return None
                axis = pos[:2] + off
            if float(np.hypot(*(axis - pos[:2]))) > self.settings.max_shaft_correction_m:
                return None  # implausibly far: a bad fit, not the shaft we are in
            self._drift_hist.append((now, axis.copy()))
            if len(self._drift_hist) > 200:
                del self._drift_hist[:100]
            # circular average of the sightings, counted once confirmed by repeated ones (a single
            # frame's false ladder must not shift the target for the rest of the shaft)
            b = self._ladder.update(getattr(sh, "ladder_bearing_rad", None))
            if b is not None:
                # the ladder narrows the shaft on its side: keep the free area's centre, not the axis (a
                # frame that does not see the ladder does not move it: it is still there)
                axis = axis - self.settings.ladder_offset_m * np.array([math.cos(b), math.sin(b)])
            if self._shaft_filtered is None or now - self._shaft_seen_s > self.settings.tof_stale_s:
                self._shaft_filtered = axis
            else:
                a = self.settings.shaft_smoothing
                self._shaft_filtered = (1.0 - a) * self._shaft_filtered + a * axis
            self._shaft_seen_s = now
        if now - self._shaft_seen_s > self.settings.tof_stale_s:
            return None
        return None if self._shaft_filtered is None else self._shaft_filtered.copy()

    def _hold_at(self, p: np.ndarray) -> None:
        self.bridge.set_position_target(_vec3(p), self._yaw, max_speed_m_s=self.settings.cruise_speed_m_s)

    def _hover_point(self, pos: np.ndarray) -> np.ndarray:
        if self._hold_point is None:
            self._hold_point = pos.copy()
        return self._hold_point

    def _above(self, p: np.ndarray) -> np.ndarray:
        return np.array([p[0], p[1], self._street_z + self.settings.takeoff_altitude_m])

    def _position(self) -> np.ndarray:
        vs = self._last_state
        return _v(vs.position_m) if vs is not None else np.zeros(3)

    def _below_street(self) -> bool:
        """In the shaft: below the street after a descent began (an external PX4's ground may lie below
        the virtual street: climbing from it is not being in a shaft)."""
        return bool(self._in_shaft and self._position()[2] < self._street_z - 0.05 and self.state in AIRBORNE)

    @staticmethod
    def _speed(vs: VehicleState) -> float:
        return float(np.linalg.norm(vs.velocity_m_s))

    def _record_path(self, vs: VehicleState) -> None:
        if self.state not in AIRBORNE or self.state in (S.ABORT, S.ASCEND, S.RETURN, S.LAND):
            return
        p = _v(vs.position_m)
        if not self._path or float(np.linalg.norm(p - self._path[-1])) >= self.settings.path_spacing_m:
            if len(self._path) < 100_000:
                self._path.append(p)
                fresh = self._shaft_filtered is not None and self._now_s - self._shaft_seen_s <= self.settings.tof_stale_s
                self._path_axis.append(self._shaft_filtered.copy() if fresh else None)

    @property
    def flown_path(self) -> list[tuple[float, float, float]]:
        """The recorded path (map, m) since the last take-off."""
        with self._lock:
            return [_vec3(p) for p in self._path]

    @property
    def goal_m(self) -> tuple[float, float, float] | None:
        g = self._goal
        return None if g is None else _vec3(g)

    # -- failsafes ----------------------------------------------------------------------------

    def battery_reserve_pct(self, vs: VehicleState | None = None) -> tuple[float, str]:
        """The battery (%) needed to climb out of the shaft, fly home and land from where the drone is
        now, with the margins, above the ``battery_reserve_pct`` floor; and how it was computed.

        Time: the climb to take-off altitude (at the shaft speed while below the street), the flight
        home at cruise speed, the landing; × ``battery_margin`` + ``battery_margin_s``. Drain: the
        faster of the nominal hover drain (100 % in ``battery_hover_life_s``) and the drain measured
        over the last minute.
        """
        s = self.settings
        vs = vs or self._last_state
        pos = _v(vs.position_m) if vs is not None else self._position()
        alt = self._street_z + s.takeoff_altitude_m
        depth = max(0.0, self._street_z - float(pos[2])) if self._in_shaft else 0.0
        climb = max(0.0, alt - float(pos[2]))
        t_climb = depth / s.shaft_speed_m_s + max(0.0, climb - depth) / s.climb_speed_m_s
        dist = float(np.hypot(*(pos[:2] - self._home[:2])))
        t_home = dist / s.cruise_speed_m_s
        t_land = max(0.0, alt - float(self._home[2])) / s.land_speed_m_s
        t = (t_climb + t_home + t_land) * s.battery_margin + s.battery_margin_s
        rate = 100.0 / s.battery_hover_life_s
        hist = self._battery_hist
        if len(hist) >= 2 and hist[-1][0] - hist[0][0] >= 20.0:
            measured = (hist[0][1] - hist[-1][1]) / (hist[-1][0] - hist[0][0])
            rate = max(rate, measured)
        need = s.battery_reserve_pct + rate * t
        why = (f"{depth:.1f} m deep, {dist:.1f} m from home: {t:.0f} s to climb out, return and land "
               f"at {rate:.3f} %/s + the {s.battery_reserve_pct:.0f} % floor")
        return need, why

    def _failsafes(self, vs: VehicleState, now: float) -> None:
        """Detect faults and react (each reaction is a transition with its reason; see docs/failsafes.md)."""
        s = self.settings
        st = self.state
        airborne = st in AIRBORNE and st != S.LAND
        pos = _v(vs.position_m)
        inside = self._below_street() or (self._in_shaft and st in (S.DESCEND, S.AT_BOTTOM))
        # autopilot heartbeat: hover setpoints keep streaming; the autopilot runs its own offboard-loss
        if not vs.connected:
            if airborne and st != S.FAILSAFE:
                self._hold_point = pos
                self._transition(S.FAILSAFE, f"autopilot heartbeat lost ({vs.heartbeat_age_s:.1f} s)")
            return
        if st == S.FAILSAFE:
            if self._in_shaft:  # a descent began: do not wait over (or in) the shaft for the operator
                self._start_abort("autopilot heartbeat back during the descent: climbing out")
            else:
                self._hold_point = pos
                self._transition(S.HOLD, "autopilot heartbeat back: holding for the operator")
            return
        if not airborne or st in (S.ABORT, S.RETURN, S.ASCEND):
            self._gs_lost_check(now, st, inside)
            return
        # ground station link
        if self._gs_lost_check(now, st, inside):
            return
        # geofence: distance from home, altitude above the street, depth below it
        dist = float(np.hypot(*(pos[:2] - self._home[:2])))
        height = float(pos[2]) - self._street_z
        fence = ""
        if dist > s.geofence_radius_m:
            fence = f"geofence: {dist:.1f} m from the take-off point (limit {s.geofence_radius_m:.0f} m)"
        elif height > s.max_altitude_m:
            fence = f"geofence: {height:.1f} m above the street (limit {s.max_altitude_m:.1f} m)"
        elif -height > s.max_depth_m:
            fence = f"geofence: {-height:.1f} m below the street (limit {s.max_depth_m:.1f} m)"
        if fence and not self._fence_tripped:
            self._fence_tripped = True
            self._start_abort(fence)
            return
        # battery below what the way out and home needs
        if 0.0 <= vs.battery_pct <= 100.0:
            self._battery_hist.append((now, float(vs.battery_pct)))
            while len(self._battery_hist) > 2 and now - self._battery_hist[0][0] > 60.0:
                self._battery_hist.pop(0)
            need, why = self.battery_reserve_pct(vs)
            if vs.battery_pct < need:
                self._start_abort(f"battery at {vs.battery_pct:.0f} %, below the {need:.0f} % needed ({why})")
                return
        # the autopilot's drift against the shaft localizer
        if inside and self._drift_check(now):
            return
        # depth frames: stale or failed plans (HOLD entered in _descend) → climb out; back in time → resume
        if st == S.HOLD and self._held_state == S.DESCEND and self._stale_since is not None:
            if self._plan_fresh(now):
                self._transition(S.DESCEND, "depth frames back: descending again", resume=True)
            elif now - self._stale_since >= s.tof_stale_abort_s:
                self._start_abort(f"no usable depth frames for {s.tof_stale_abort_s:.0f} s while descending")
            return
        if st == S.AT_BOTTOM and self._use_descent_node():
            self._plan_fresh(now)
            age = now - max(self._shaft_seen_s, self._plan_seen_s if self._plan_seen_s is not None else -math.inf, self._entered_s)
            if age >= s.tof_stale_abort_s:
                self._start_ascend(f"no usable depth frames for {age:.0f} s at the bottom: climbing out along the flown path")
                return
        # tracking camera / detection node (search and approach need them)
        self._tracking_check(now, st)

    def _gs_lost_check(self, now: float, st: S, inside: bool) -> bool:
        """Ground station's liveliness: lost → HOLD (outside the shaft) or climb out at once (inside),
        still lost after ``gs_loss_abort_s`` → ABORT (return and land). True when it transitioned."""
        s = self.settings
        if self._gs_seen and not self._gs_alive:
            if self._gs_lost_since is None:
                self._gs_lost_since = now
                if inside and st in INTERRUPTIBLE and st not in (S.ABORT, S.ASCEND, S.RETURN):
                    self._start_abort("ground station link lost inside the shaft: climbing out")
                    return True
                if st in INTERRUPTIBLE and st not in (S.HOLD, S.ABORT, S.RETURN, S.ASCEND):
                    self._enter_hold("ground station link lost")
                    return True
            elif st == S.HOLD and s.gs_loss_abort_s > 0 and now - self._gs_lost_since >= s.gs_loss_abort_s:
                self._gs_lost_since = math.inf  # once
                self._start_abort(f"ground station link lost for {s.gs_loss_abort_s:.0f} s")
                return True
        elif self._gs_alive and self._gs_lost_since is not None:
            self._gs_lost_since = None
            self._log(LogLevel.INFO, "failsafe", "ground station link back")
        return False

    def _drift_check(self, now: float) -> bool:
        """The shaft does not move: its axis, as the ToF sees it in the autopilot's ``map``, moves only by
        the autopilot's drift. Too far from the goal, or moving too fast → climb out on the shaft."""
        s = self.settings
        hist = self._drift_hist
        if not hist or now - hist[-1][0] > s.tof_stale_s or self._goal is None:
            return False
        axis = hist[-1][1]
        off = float(np.hypot(*(axis - self._goal[:2])))
        why = ""
        if off > s.drift_bound_m:
            why = f"drift: the shaft localizer puts the axis {off:.2f} m from the goal (bound {s.drift_bound_m:.2f} m)"
        else:
            # the mean of the fits of the last 0.5 s against those of 0.5 s, 1.5 s earlier (single fits
            # jitter by centimetres)
            new_ = [a for t, a in hist if now - t <= 0.5]
            old = [a for t, a in hist if 1.5 <= now - t <= 2.0]
            if len(new_) >= 2 and len(old) >= 2:
                rate = float(np.hypot(*(np.mean(new_, axis=0) - np.mean(old, axis=0)))) / 1.5
                if rate > s.drift_rate_bound_m_s:
                    why = f"drift: the autopilot's estimate moves {rate:.2f} m/s against the shaft localizer (bound {s.drift_rate_bound_m_s:.2f} m/s)"
        if not why:
            return False
        self._drift_hist = []
        if self.state == S.AT_BOTTOM:
            self._start_ascend(why + ": climbing out on the shaft's axis")
        else:
            self._start_abort(why)
        return True

    def _tracking_check(self, now: float, st: S) -> None:
        """SEARCH / AWAIT_TARGET / APPROACH / ALIGN need the tracking camera and the detector: no usable
        frame (or no Detections) for ``tracking_stale_s`` → HOLD; back → resume; not back within
        ``tracking_loss_abort_s`` → ABORT (return on the autopilot's estimate and land)."""
        s = self.settings
        needs = (S.SEARCH, S.AWAIT_TARGET, S.APPROACH, S.ALIGN)
        why = ""
        if self._tracking_seen and now - self._tracking_ok_s > s.tracking_stale_s:
            why = self._tracking_bad or f"no tracking frame for {now - self._tracking_ok_s:.1f} s"
        elif self.detection is not None and self._det_seen_s is not None and now - self._det_seen_s > s.detection_stale_s:
            why = f"no detections for {now - self._det_seen_s:.1f} s (detection node down?)"
        if st in needs and why:
            self._sensor_hold, self._sensor_hold_since = "tracking", now
            self._enter_hold(f"tracking camera: {why}")
            return
        if st == S.HOLD and self._sensor_hold == "tracking":
            if not why:
                self._sensor_hold = ""
                self._transition(self._held_state, "tracking camera back: resuming", resume=True)
            elif now - self._sensor_hold_since >= s.tracking_loss_abort_s:
                self._sensor_hold = ""
                self._start_abort(f"tracking camera: {why} for {s.tracking_loss_abort_s:.0f} s")

    # -- vehicle jobs (worker thread) ---------------------------------------------------------

    def _start_job(self, name: str, fn: Callable[[], None]) -> None:
        if self._job is not None and not self._job.done:
            log.warning("vehicle job %s still running; %s waits", self._job.name, name)

        def run() -> None:
            err = ""
            try:
                fn()
            except VehicleError as exc:
                err = str(exc)
            except Exception as exc:  # logged, and reported as the transition's reason
                log.exception("vehicle job %s failed", name)
                err = f"{type(exc).__name__}: {exc}"
            job.error = err
            job.done = True

        job = _Job(name, threading.Thread(target=run, name=f"mission-{name}", daemon=True))
        self._job = job
        job.thread.start()

    def _arm_sequence(self) -> None:
        """OFFBOARD, then arm. PX4 refuses both "temporarily" while its estimator settles or before the
        setpoint stream has run for about a second: retry those for ``arm_retry_s``."""
        vs = self.bridge.state()
        self.bridge.set_position_target(vs.position_m, self._yaw)  # hold on the ground while arming
        # the deadline is on the mission's own clock (the one tick() is given), so a lockstep or
        # accelerated run retries for arm_retry_s of its time, not of the wall clock
        deadline = self._now_s + self.settings.arm_retry_s
        while True:
            try:
                if self.bridge.state().mode != "OFFBOARD":
                    self.bridge.set_offboard()
                self.bridge.arm()
                return
            except CommandDenied as exc:
                if exc.result != "TEMPORARILY_REJECTED" or self._now_s >= deadline or self._closing.is_set():
                    raise
                log.info("%s; retrying", exc)
                self._closing.wait(0.5)

    def _finish_job(self) -> None:
        job = self._job
        if job is None or not job.done:
            return
        self._job = None
        if job.name == "arm":
            if self.state != S.ARMING:
                return
            if job.error:
                self._transition(S.IDLE, f"arming failed: {job.error}")
            else:
                self._transition(S.TAKEOFF, "armed in OFFBOARD")
        elif job.name == "land" and job.error:
            self._log(LogLevel.ERROR, "land", f"land command failed: {job.error}; descending in OFFBOARD")
            pos = self._position()
            self._land_in_offboard = True
            self._set_route([np.array([pos[0], pos[1], self._home[2] - 0.5])], self.settings.descent_speed_m_s)

    # -- publishing ---------------------------------------------------------------------------

    def _queue(self, k: str, msg: Any) -> None:
        self._outbox.append((k, msg))

    def _queue_state(self) -> None:
        self._last_state_pub = self._now_s
        g = self._goal
        self._queue(
            key(self.drone_id, Keys.MISSION_STATE),
            MissionState(
                Header(messages.now_ns(), "map"),
                self.state,
                self.previous,
                self.reason,
                None if g is None else _vec3(g),
                self._track_id,
            ),
        )

    def _publish_state_now(self) -> None:
        with self._lock:
            self._queue_state()

    def _log(self, level: LogLevel, event: str, message: str, node: str = NODE) -> None:
        with self._lock:
            self._queue(key(self.drone_id, Keys.LOG), LogEvent(Header(messages.now_ns()), level, node, event, message))

    def _pump_status_texts(self) -> None:
        pop = getattr(self.bridge, "pop_status_texts", None)
        if pop is None:
            return
        for t in pop():
            level = LogLevel.ERROR if t.severity <= 3 else LogLevel.WARNING if t.severity == 4 else LogLevel.INFO
            self._log(level, "statustext", t.text, node="autopilot")

    def _flush(self) -> None:
        with self._lock:
            out, self._outbox = self._outbox, []
        for k, msg in out:
            try:
                self.link.publish(k, msg)
            except Exception:  # the link's failure must not stop the state machine
                log.exception("publishing on %s failed", k)

    def _rates(self, now: float) -> None:
        if self._rate_window is None:
            self._rate_window = (now, self._vs_count)
            return
        t0, n0 = self._rate_window
        if now - t0 >= 2.0:
            self._vs_rate_hz = (self._vs_count - n0) / (now - t0)
            self._rate_window = (now, self._vs_count)

    def _health(self, vs: VehicleState) -> Health:
        ok = vs.connected and self.state != S.FAILSAFE
        detail = f"{self.state.value}: {self.reason}; autopilot {vs.mode or '?'}" + (
            "" if vs.connected else f", no heartbeat for {vs.heartbeat_age_s:.1f} s"
        )
        if self._gs_seen and not self._gs_alive:
            detail += "; ground station link lost"
        return Health(
            Header(messages.now_ns()),
            NODE,
            bool(ok),
            detail,
            (StreamStat("vehicle_state", round(self._vs_rate_hz, 2), 0.0),),
            int(getattr(self.link, "decode_errors", 0)),
        )
