"""The descent node: plans on every ToF depth frame and publishes the plan and the shaft estimate.

Subscribes to ``TOF_DEPTH`` (``16UC1`` images), ``TOF_INFO`` and ``VEHICLE_STATE`` (kept in a
:class:`PoseBuffer`, looked up at each frame's capture time); a worker thread plans on the newest
frame (latest frame wins: frames that arrive while it is busy replace each other and are counted as
dropped). For every processed frame it publishes a :class:`messages.DescentPlan` on
``Keys.DESCENT_PLAN`` and a :class:`messages.ShaftEstimate` on ``Keys.SHAFT_ESTIMATE`` — failed
ones too, with their reason — and its :class:`messages.Health` on ``Keys.HEALTH + "/descent"``.

The mission state machine reads :meth:`DescentNode.latest_plan` / :meth:`DescentNode.latest_shaft`
and calls :class:`onboard.descent.controller.DescentController` with them in DESCEND.

During the climb (mission ASCEND or ABORT, and AT_BOTTOM before it) the node also subscribes to the top ToF camera
(``TOF_TOP_DEPTH``, ``TOF_TOP_INFO``; unsubscribed otherwise, so the camera need not render) and plans on
its newest frame with :func:`~onboard.descent.planner.plan_ascent` (the same planner, looking up),
publishing the plan on ``Keys.ASCENT_PLAN``; the mission reads :meth:`DescentNode.latest_ascent_plan`.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from onboard.descent.planner import DescentParams, DescentResult, depth_from_mm, plan_ascent, plan_descent
from onboard.descent.opening import OpeningParams, estimate_opening
from onboard.descent.shaft import ShaftFit, ShaftParams, estimate_shaft
from onboard.pose_buffer import PoseBuffer
from sewerdrone import messages
from sewerdrone.errors import DecodeError
from sewerdrone.messages import Keys, key

log = logging.getLogger(__name__)

#: Mission states in which the descent plan matters (elsewhere a failed plan is "standby", not a fault).
IN_SHAFT_STATES = ("ALIGN", "DESCEND", "AT_BOTTOM", "ASCEND")

#: Mission states in which the node subscribes to the top ToF camera: the climb (ASCEND, ABORT) and the
#: bottom before it (so its frames are there when the climb starts).
CLIMB_STATES = ("AT_BOTTOM", "ASCEND", "ABORT")

NODE_NAME = "descent"

__all__ = ["DescentNode", "DescentNodeParams", "NODE_NAME"]


@dataclass(frozen=True)
class DescentNodeParams:
    """The node's settings: the algorithms' parameters, the pose lookup and the health period."""

    planner: DescentParams = field(default_factory=DescentParams)
    shaft: ShaftParams = field(default_factory=ShaftParams)
    # the axis from the wall seen through the opening when the shaft fit finds none (None: off)
    opening: OpeningParams | None = field(default_factory=OpeningParams)
    max_pose_gap_s: float = 0.2
    health_period_s: float = 1.0
    check_age: bool = True  # reject frames older than planner.max_age_s on arrival (wall clock)
    # plan on the top ToF camera in the climb (the mission's climb_by_top_tof); off: the camera is never
    # subscribed to nor asked to run
    plan_climb: bool = True

    def __post_init__(self) -> None:
        if self.max_pose_gap_s <= 0 or self.health_period_s <= 0:
            raise ValueError("max_pose_gap_s and health_period_s must be positive")


class DescentNode:
    """Runs :func:`plan_descent` and :func:`estimate_shaft` on every ToF frame (see module docstring)."""

    def __init__(self, link, drone_id: str, *, params: DescentNodeParams | None = None, clock=None, clock_ns=None,
                 threaded: bool = True) -> None:
        # lockstep runs (evaluation/evaluate.py): ``clock`` (s) / ``clock_ns`` (epoch ns) replace the wall
        # clock; with ``threaded=False`` no worker or health thread: call :meth:`process_pending`
        self._clock = clock if clock is not None else time.monotonic
        self._clock_ns = clock_ns if clock_ns is not None else messages.now_ns
        self._threaded = bool(threaded)
        self.link = link
        self.drone_id = drone_id
        key(drone_id, "")  # validates the id
        self.params = params or DescentNodeParams()
        self.poses = PoseBuffer()
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._pending: messages.Image | None = None
        self._info: messages.CameraInfo | None = None
        self._vehicle_position = np.zeros(3)
        self._plan: messages.DescentPlan | None = None
        self._shaft: messages.ShaftEstimate | None = None
        self._result: DescentResult | None = None
        self._fit: ShaftFit | None = None
        self._frames_in: list[float] = []
        self._dropped = 0
        self._processed = 0
        self._last_processed_s = -1e9
        self._last_latency_ms = 0.0
        self._last_reason = "no depth frame yet"
        self._mission_state: str | None = None  # None: no mission heard (a bench or a lockstep run)
        self._seq = 0
        self._handles: list = []
        self._threads: list[threading.Thread] = []
        # the top ToF camera, during the climb
        self._top_wanted = False
        self._top_handles: list = []
        self._top_pending: messages.Image | None = None
        self._top_info: messages.CameraInfo | None = None
        self._ascent_plan: messages.DescentPlan | None = None
        self._T_bo: dict[int, tuple] = {}  # id(camera info) -> (info, T_base_optical as a matrix)

    # -- lifecycle -------------------------------------------------------------------------------

    def start(self) -> "DescentNode":
        d = self.drone_id
        self._handles = [
            self.link.subscribe(key(d, Keys.TOF_INFO), self._on_info),
            self.link.subscribe(key(d, Keys.VEHICLE_STATE), self._on_state),
            self.link.subscribe(key(d, Keys.TOF_DEPTH), self._on_depth),
            self.link.subscribe(key(d, Keys.MISSION_STATE), self._on_mission),
        ]
        for target, name in ((self._work_loop, "descent-planner"), (self._health_loop, "descent-health")):
            if not self._threaded:
                break
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def close(self) -> None:
        self._stop.set()
        with self._wake:
            self._wake.notify_all()
        for h in self._handles + self._top_handles:
            try:
                h.close()
            except Exception:
                log.exception("closing a subscription failed")
        self._handles, self._top_handles = [], []
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []

    def __enter__(self) -> "DescentNode":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- what others read ----------------------------------------------------------------------------

    def latest_plan(self) -> messages.DescentPlan | None:
        with self._lock:
            return self._plan

    def latest_shaft(self) -> messages.ShaftEstimate | None:
        with self._lock:
            return self._shaft

    def latest_ascent_plan(self) -> messages.DescentPlan | None:
        """The newest plan from the top ToF camera (the climb's free centres above); None before any."""
        with self._lock:
            return self._ascent_plan

    @property
    def top_subscribed(self) -> bool:
        """Whether the node listens to the top ToF camera now (during the climb)."""
        return bool(self._top_handles)

    def latest_result(self) -> tuple[DescentResult | None, ShaftFit | None]:
        """The newest plan and shaft fit as the algorithms returned them (masks, slabs, ...)."""
        with self._lock:
            return self._result, self._fit

    # -- callbacks (link threads: never block) -------------------------------------------------------

    def _on_info(self, _key: str, msg) -> None:
        if isinstance(msg, messages.CameraInfo):
            with self._lock:
                self._info = msg

    def _on_state(self, _key: str, msg) -> None:
        if isinstance(msg, messages.VehicleState):
            self.poses.add(msg.header.stamp_ns, msg.position_m, msg.orientation_wxyz)
            with self._lock:
                self._vehicle_position = np.asarray(msg.position_m, dtype=float)

    def _on_depth(self, _key: str, msg) -> None:
        if not isinstance(msg, messages.Image):
            return
        with self._wake:
            if self._pending is not None:
                self._dropped += 1
            self._pending = msg
            now = self._clock()
            self._frames_in.append(now)
            self._frames_in = [s for s in self._frames_in if now - s <= 2.0]
            self._wake.notify()

    # -- the worker ------------------------------------------------------------------------------------

    def _sync_top_subscription(self) -> None:
        """Subscribe to the top ToF camera while the mission climbs, unsubscribe otherwise (on the worker's
        or the lockstep caller's thread: never declared from a link callback)."""
        with self._lock:
            wanted, have = self._top_wanted, bool(self._top_handles)
        if wanted == have or self._stop.is_set():
            return
        if wanted:
            d = self.drone_id
            handles = [self.link.subscribe(key(d, Keys.TOF_TOP_INFO), self._on_top_info),
                       self.link.subscribe(key(d, Keys.TOF_TOP_DEPTH), self._on_top_depth),
                       self.link.declare_token(key(d, Keys.TOF_TOP_WANTED) + "/descent")]  # starts the camera
            with self._lock:
                self._top_handles = handles
            return
        with self._lock:
            handles, self._top_handles = self._top_handles, []
            self._top_pending = None
        for h in handles:
            try:
                h.close()
            except Exception:
                log.exception("closing the top ToF subscription failed")

    def _on_top_info(self, _key: str, msg) -> None:
        if isinstance(msg, messages.CameraInfo):
            with self._lock:
                self._top_info = msg

    def _on_top_depth(self, _key: str, msg) -> None:
        if not isinstance(msg, messages.Image):
            return
        with self._wake:
            self._top_pending = msg
            self._wake.notify()

    def has_pending(self) -> bool:
        """Lockstep mode: whether a depth frame (bottom or top camera) waits for :meth:`process_pending`."""
        return self._pending is not None or self._top_pending is not None

    def process_pending(self) -> messages.DescentPlan | None:
        """Lockstep mode: plan on the newest waiting frame now (on the caller's thread); None when no
        frame is waiting. The top ToF camera's newest frame (during the climb) is planned on too."""
        self._sync_top_subscription()
        with self._wake:
            top, self._top_pending = self._top_pending, None
            top_info = self._top_info
        if top is not None:
            try:
                self.process_top(top, top_info)
            except Exception:
                log.exception("planning a top ToF frame failed")
        with self._wake:
            img, self._pending = self._pending, None
            info = self._info
            position = self._vehicle_position.copy()
        if img is None:
            return None
        try:
            return self.process(img, info, position)
        except Exception:
            log.exception("planning a depth frame failed")
            return None

    def _work_loop(self) -> None:
        while not self._stop.is_set():
            with self._wake:
                while self._pending is None and self._top_pending is None and not self._stop.is_set():
                    if self._top_wanted != bool(self._top_handles):
                        break
                    self._wake.wait(timeout=0.5)
            if self._stop.is_set():
                return
            self.process_pending()  # logs and survives a failed frame: never lose the worker


    def _frame_and_pose(self, img: Any, info: Any, stamp: int, info_name: str, frame_name: str) -> tuple[str, Any, Any]:
        """The depth array of a ToF frame and the vehicle's pose at its stamp, or why there is none:
        ``(why, depth, look)`` with ``why`` empty when both are good."""
        if info is None:
            return f"no {info_name} yet", None, None
        depth = None
        if img.encoding == messages.ImageEncoding.DEPTH_MM_U16:  # image_to_array's depths, in one pass
            depth = depth_from_mm(img.data, img.height, img.width)
        if depth is None:
            try:
                depth = messages.image_to_array(img)
            except DecodeError as exc:
                return f"bad {frame_name}: {exc}", None, None
        if img.encoding != messages.ImageEncoding.DEPTH_MM_U16:
            return f"{frame_name} encoding is {img.encoding.value}, expected 16UC1 depth", depth, None
        if depth.shape != (info.height, info.width):
            return f"bad {frame_name}: {img.width}×{img.height}, camera info says {info.width}×{info.height}", depth, None
        look = self.poses.at(stamp, max_gap_ns=int(self.params.max_pose_gap_s * 1e9))
        if not look:
            return f"no vehicle pose at the {frame_name}'s time: {look.reason}", depth, look
        return "", depth, look

    def _fit_shaft(self, depth: np.ndarray, info: messages.CameraInfo, T_map_optical: np.ndarray, stamp: int) -> ShaftFit:
        """The shaft's axis in one frame: over the opening (the mission approaching or aligning) from its
        edge in the street first, the wall's slabs when that fails; elsewhere the slabs first, the
        opening when they find no circle (the drone above the street, e.g. at the top of the descent).
        One estimator in ALIGN keeps its sightings from different heights comparable (the mission reads
        the camera's tilt from them)."""
        def opening() -> ShaftFit | None:
            if self.params.opening is None:
                return None
            return estimate_opening(depth, info, T_map_optical, params=self.params.opening,
                                    shaft_params=self.params.shaft, stamp_ns=stamp)

        over_the_opening = self._mission_state in ("APPROACH", "ALIGN")
        seen = opening() if over_the_opening else None
        if seen is not None and seen.ok:
            return seen
        fit = estimate_shaft(depth, info, T_map_optical, params=self.params.shaft, stamp_ns=stamp)
        if fit.ok or over_the_opening:
            return fit  # (when both fail, the slabs' reason)
        seen = opening()
        return seen if seen is not None and seen.ok else fit

    def process(self, img: messages.Image, info: messages.CameraInfo | None, position=None) -> messages.DescentPlan:
        """Plan on one frame and publish; also usable synchronously (tests, replay)."""
        t0 = time.perf_counter()
        stamp = img.header.stamp_ns
        header = messages.Header(stamp_ns=stamp, frame_id="map", seq=self._next_seq())
        pos = np.zeros(3) if position is None else np.asarray(position, dtype=float)
        result = fit = None
        why, depth, look = self._frame_and_pose(img, info, stamp, "ToF camera info", "frame")
        if why:
            plan_msg = messages.DescentPlan(header, False, why, (), (), tuple(float(c) for c in pos), 1.0,
                                            processing_ms=(time.perf_counter() - t0) * 1e3)
            shaft_msg = messages.ShaftEstimate(header, False, why, (float("nan"),) * 2, (float("nan"),) * 2, 0.0, 0.0)
        else:
            T_map_optical = look.T_map_base @ self._T_base_optical(info)
            now = self._clock_ns() if self.params.check_age else None
            try:
                result = plan_descent(depth, info, T_map_optical, params=self.params.planner, stamp_ns=stamp, now_ns=now)
                fit = self._fit_shaft(depth, info, T_map_optical, stamp)
            except ValueError as exc:  # e.g. a camera info the planner cannot use
                why = f"bad input: {exc}"
            if why:
                plan_msg = messages.DescentPlan(header, False, why, (), (), tuple(float(c) for c in pos), 1.0)
                shaft_msg = messages.ShaftEstimate(header, False, why, (float("nan"),) * 2, (float("nan"),) * 2, 0.0, 0.0)
            else:
                plan_msg = result.to_message(header)
                shaft_msg = fit.to_message(header)
        elapsed_ms = (time.perf_counter() - t0) * 1e3
        with self._lock:
            self._plan, self._shaft = plan_msg, shaft_msg
            if result is not None:
                self._result, self._fit = result, fit
            self._processed += 1
            self._last_processed_s = self._clock()
            self._last_latency_ms = max(0.0, (self._clock_ns() - stamp) / 1e6) if stamp > 1e15 else elapsed_ms
            self._last_reason = plan_msg.reason
        d = self.drone_id
        self.link.publish(key(d, Keys.DESCENT_PLAN), plan_msg)
        self.link.publish(key(d, Keys.SHAFT_ESTIMATE), shaft_msg)
        return plan_msg

    def process_top(self, img: messages.Image, info: messages.CameraInfo | None) -> messages.DescentPlan:
        """Plan the climb on one top ToF frame (:func:`plan_ascent`) and publish it on ``ASCENT_PLAN``; a
        frame that cannot be planned on gives a failed plan with its reason."""
        t0 = time.perf_counter()
        stamp = img.header.stamp_ns
        header = messages.Header(stamp_ns=stamp, frame_id="map", seq=self._next_seq())
        with self._lock:
            pos = self._vehicle_position.copy()
        why, depth, look = self._frame_and_pose(img, info, stamp, "top ToF camera info", "top ToF frame")
        plan_msg = None
        if not why:
            now = self._clock_ns() if self.params.check_age else None
            try:
                result = plan_ascent(depth, info, look.T_map_base @ self._T_base_optical(info), params=self.params.planner,
                                     stamp_ns=stamp, now_ns=now)
                plan_msg = result.to_message(header)
            except ValueError as exc:
                why = f"bad input: {exc}"
        if plan_msg is None:
            plan_msg = messages.DescentPlan(header, False, why, (), (), tuple(float(c) for c in pos), 1.0,
                                            processing_ms=(time.perf_counter() - t0) * 1e3)
        with self._lock:
            self._ascent_plan = plan_msg
        self.link.publish(key(self.drone_id, Keys.ASCENT_PLAN), plan_msg)
        return plan_msg

    def _T_base_optical(self, info: messages.CameraInfo) -> np.ndarray:
        """``info.T_base_optical_matrix()``, made once per camera info (read-only)."""
        cached = self._T_bo.get(id(info))
        if cached is None or cached[0] is not info:
            m = info.T_base_optical_matrix()
            m.setflags(write=False)
            if len(self._T_bo) > 8:
                self._T_bo.clear()
            cached = self._T_bo[id(info)] = (info, m)
        return cached[1]

    def _next_seq(self) -> int:
        with self._lock:
            self._seq += 1
            return self._seq

    # -- health ----------------------------------------------------------------------------------------

    def _health_loop(self) -> None:
        while not self._stop.wait(self.params.health_period_s):
            try:
                self.link.publish(key(self.drone_id, Keys.HEALTH + "/" + NODE_NAME), self.health())
            except Exception:
                log.exception("publishing health failed")

    def _on_mission(self, _key: str, msg: object) -> None:
        state, previous = getattr(msg, "state", None), getattr(msg, "previous", None)
        if state is None:
            return
        name = getattr(state, "value", str(state))
        if name == "HOLD":  # a hold in the shaft is still in the shaft
            name = "HOLD_IN_SHAFT" if getattr(previous, "value", str(previous)) in IN_SHAFT_STATES else "HOLD"
        with self._lock:
            self._mission_state = name
            self._top_wanted = self.params.plan_climb and name in CLIMB_STATES
            self._wake.notify()

    def health(self) -> messages.Health:
        """The node's health now: ok while frames arrive and plans succeed; "standby" (ok) while the
        mission is not in the shaft, where a failed plan (no shaft below) is expected, not a fault."""
        now = self._clock()
        with self._lock:
            stamps = [s for s in self._frames_in if now - s <= 2.0]
            info, plan, reason = self._info, self._plan, self._last_reason
            mission = self._mission_state
            processed, last, dropped, lat = self._processed, self._last_processed_s, self._dropped, self._last_latency_ms
        rate = (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) >= 2 and stamps[-1] > stamps[0] else 0.0
        if info is None:
            ok, detail = False, "no ToF camera info yet"
        elif processed == 0 or now - last > 2.0:
            ok, detail = False, "no depth frame processed in the last 2 s"
        elif plan is not None and not plan.ok and mission is not None and mission not in IN_SHAFT_STATES + ("HOLD_IN_SHAFT",):
            ok, detail = True, f"standby (mission {mission}): {reason}"
        elif plan is not None and not plan.ok:
            ok, detail = False, f"plan failed: {reason}"
        else:
            ok, detail = True, reason
        return messages.Health(
            header=messages.Header(stamp_ns=self._clock_ns()),
            node=NODE_NAME,
            ok=ok,
            detail=detail,
            streams=(messages.StreamStat("tof_depth", rate, lat, dropped),),
            decode_errors=int(getattr(self.link, "decode_errors", 0)),
        )
