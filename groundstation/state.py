"""What the ground station knows about each drone, fed by the link, read by the API and the websockets.

Link callbacks run on Zenoh's threads and must not block: they only store the newest message and
hand heavy work (undistorting and JPEG-encoding frames, colourising depth, updating the 3D scene) to
one processing thread, newest-wins per (drone, kind). Browsers get the results through
:class:`LiveFeed` objects: one slot per kind, so a slow browser only ever skips frames, it never
queues them, and never slows the link or the other browsers.

Its parts: :mod:`groundstation.wire` (JSON data and frame messages for the browser, re-exported here),
:mod:`groundstation.frames` (undistorting and encoding the camera frames), :mod:`groundstation.snapshot`
(a drone's state as the page shows it) and :class:`DroneData`, which keeps its own flown path and
mission summary up to date.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from sewerdrone import messages as m
from sewerdrone.messages import Keys
from groundstation.frames import FrameEncoder
from groundstation.snapshot import detections_json, drone_snapshot
from groundstation.snapshot import lateral_json as _lateral  # noqa: F401 (the name of before)
from groundstation.wire import FRAME_MAGIC, frame_message, jsonable, parse_frame_message

__all__ = ["DroneData", "FRAME_MAGIC", "GROUNDSTATION_NODE", "GroundStationState", "LiveFeed", "frame_message",
           "jsonable", "parse_frame_message"]

log = logging.getLogger(__name__)

GROUNDSTATION_NODE = "groundstation"
_LOG_EVENTS_KEPT = 100
_ACKS_KEPT = 30
_DETECTIONS_KEPT = 64
_TRAIL_KEPT = 2000
_TRAIL_STEP_M = 0.05


# ---------------------------------------------------------------------------------------------
# Per-client live feed
# ---------------------------------------------------------------------------------------------


class LiveFeed:
    """What one browser has yet to receive: the newest item per kind (latest wins).

    :meth:`put` may be called from any thread; it never blocks on the client. The websocket task
    awaits :meth:`wait` and takes everything with :meth:`take`. Kinds given a ``key`` (detections,
    keyed by stamp) keep up to ``keyed_max`` distinct items so the overlay of a shown frame is not
    replaced by the next frame's before it was sent.
    """

    def __init__(self, loop: Any, drone_id: str | None, *, keyed_max: int = 8) -> None:
        import asyncio

        self.loop = loop
        self.drone_id = drone_id
        self._event = asyncio.Event()
        self._lock = threading.Lock()
        self._slots: dict[str, Any] = {}
        self._keyed: dict[str, collections.OrderedDict] = {}
        self._keyed_max = keyed_max
        self._scheduled = False
        self.dropped = 0
        self.closed = False

    def put(self, kind: str, item: Any, *, key: str | None = None) -> None:
        if self.closed:
            return
        with self._lock:
            if key is None:
                if kind in self._slots:
                    self.dropped += 1
                self._slots[kind] = item
            else:
                od = self._keyed.setdefault(kind, collections.OrderedDict())
                od[key] = item
                while len(od) > self._keyed_max:
                    od.popitem(last=False)
                    self.dropped += 1
            if self._scheduled:
                return
            self._scheduled = True
        try:
            self.loop.call_soon_threadsafe(self._event.set)
        except RuntimeError:  # the loop is closed: the client is gone
            self.closed = True

    async def wait(self) -> None:
        await self._event.wait()

    def take(self) -> list[tuple[str, Any]]:
        """Everything pending, in kind order (state first, frames last), and clear the slots."""
        with self._lock:
            self._event.clear()
            self._scheduled = False
            out: list[tuple[str, Any]] = []
            for kind, od in self._keyed.items():
                out.extend((kind, v) for v in od.values())
            self._keyed = {}
            out.extend(self._slots.items())
            self._slots = {}
        order = {"drones": 0, "state": 1, "replay": 2, "detections": 3, "plan": 4, "tof": 6, "tracking": 7}
        out.sort(key=lambda kv: order.get(kv[0], 5))
        return out


# ---------------------------------------------------------------------------------------------
# Stream statistics
# ---------------------------------------------------------------------------------------------


class _StreamStat:
    __slots__ = ("arrivals", "latencies_ms", "count")

    def __init__(self) -> None:
        self.arrivals: collections.deque[float] = collections.deque(maxlen=256)
        self.latencies_ms: collections.deque[float] = collections.deque(maxlen=64)
        self.count = 0

    def add(self, t_mono: float, latency_ms: float | None) -> None:
        self.arrivals.append(t_mono)
        self.count += 1
        if latency_ms is not None:
            self.latencies_ms.append(latency_ms)

    def summary(self, now_mono: float, window_s: float = 5.0) -> dict[str, Any]:
        """Rate over the last ``window_s`` (0 once the stream stopped), median latency, age."""
        recent = [t for t in self.arrivals if now_mono - t <= window_s]
        rate = 0.0
        if len(recent) >= 2:
            rate = (len(recent) - 1) / max(recent[-1] - recent[0], 1e-3)
        lat = float(np.median(self.latencies_ms)) if self.latencies_ms else None
        age = now_mono - self.arrivals[-1] if self.arrivals else None
        return {"rate_hz": round(rate, 2), "latency_ms": None if lat is None else round(lat, 1),
                "age_s": None if age is None else round(age, 3), "count": self.count}


# ---------------------------------------------------------------------------------------------
# Per-drone data
# ---------------------------------------------------------------------------------------------


@dataclass
class DroneData:
    """The newest of everything one drone sent (guarded by the state's lock)."""

    drone_id: str
    alive_tokens: set[str] = field(default_factory=set)
    alive_since_mono: float | None = None
    lost_at_mono: float | None = None
    last_message_mono: float | None = None
    tracking_info: m.CameraInfo | None = None
    tof_info: m.CameraInfo | None = None
    frame_jpeg: bytes | None = None
    frame_stamp_ns: int = 0
    frame_size: tuple[int, int] = (0, 0)
    frame_undistorted: bool = False
    frame_message: bytes | None = None
    tof_jpeg: bytes | None = None
    tof_stamp_ns: int = 0
    tof_message: bytes | None = None
    detections: collections.OrderedDict = field(default_factory=collections.OrderedDict)
    latest_detections: m.Detections | None = None
    vehicle: m.VehicleState | None = None
    vehicle_mono: float | None = None
    mission: m.MissionState | None = None
    plan: m.DescentPlan | None = None
    shaft: m.ShaftEstimate | None = None
    truth: m.SimTruth | None = None
    health: dict[str, m.Health] = field(default_factory=dict)
    health_mono: dict[str, float] = field(default_factory=dict)
    log_events: collections.deque = field(default_factory=lambda: collections.deque(maxlen=_LOG_EVENTS_KEPT))
    acks: collections.deque = field(default_factory=lambda: collections.deque(maxlen=_ACKS_KEPT))
    target: dict[str, Any] | None = None
    trail_m: collections.deque = field(default_factory=lambda: collections.deque(maxlen=_TRAIL_KEPT))
    streams: dict[str, _StreamStat] = field(default_factory=dict)
    standby: set = field(default_factory=set)  # "camera/<cam>" of the cameras the mission rests (standby tokens)
    # the mission so far (for the summary at LANDED)
    mission_start_mono: float | None = None
    min_z_m: float | None = None
    reached_bottom: bool = False
    deviations: list = field(default_factory=list)

    @property
    def alive(self) -> bool:
        return bool(self.alive_tokens)

    def add_to_trail(self, p_m: np.ndarray) -> None:
        """Extend the flown path by ``p_m`` ((3,) map, m) once it is ``_TRAIL_STEP_M`` from its last point."""
        if not self.trail_m or np.linalg.norm(p_m - self.trail_m[-1]) >= _TRAIL_STEP_M:
            self.trail_m.append(p_m)

    def note_vehicle(self, msg: m.VehicleState, now: float) -> None:
        """A vehicle state arrived at ``now``: the flown path and the depth reached."""
        self.vehicle, self.vehicle_mono = msg, now
        p = np.asarray(msg.position_m, dtype=float)
        if np.all(np.isfinite(p)):
            self.add_to_trail(p)
            if self.mission_start_mono is not None or self.min_z_m is not None:
                self.min_z_m = float(p[2]) if self.min_z_m is None else min(self.min_z_m, float(p[2]))

    def note_mission(self, msg: m.MissionState, now: float) -> None:
        """A mission state arrived at ``now``: a take-off starts the summary, the bottom and every
        HOLD, ABORT or FAILSAFE are kept for it."""
        S = m.MissionStateName
        old = self.mission.state if self.mission is not None else None
        self.mission = msg
        st = msg.state
        if st == old:
            return
        if st in (S.ARMING, S.TAKEOFF) and old in (None, S.IDLE, S.LANDED):
            self.mission_start_mono, self.min_z_m, self.reached_bottom, self.deviations = now, None, False, []
            if self.vehicle is not None:
                self.min_z_m = float(self.vehicle.position_m[2])
        if st == S.AT_BOTTOM:
            self.reached_bottom = True
        if st in (S.HOLD, S.ABORT, S.FAILSAFE):
            self.deviations.append({"state": st.value, "reason": msg.reason, "from": msg.previous.value})

    def rewind(self, path_m: np.ndarray) -> None:
        """A replay jumped: forget what came from later messages; ``path_m`` ((N, 3) map, m) is the
        path flown up to the new position."""
        self.trail_m.clear()
        for p in np.asarray(path_m, float).reshape(-1, 3):
            self.add_to_trail(p)
        self.target, self.plan, self.shaft, self.latest_detections = None, None, None, None
        self.detections.clear()
        self.log_events.clear()
        self.acks.clear()
        self.mission = None
        self.mission_start_mono, self.min_z_m, self.reached_bottom, self.deviations = None, None, False, []
        if self.trail_m:
            self.min_z_m = float(min(p[2] for p in self.trail_m))


# ---------------------------------------------------------------------------------------------
# The processing thread (newest wins per job key)
# ---------------------------------------------------------------------------------------------


class _Processor:
    def __init__(self, name: str = "groundstation-processor") -> None:
        self._cond = threading.Condition()
        self._jobs: collections.OrderedDict[Any, Callable[[], None]] = collections.OrderedDict()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, key: Any, fn: Callable[[], None]) -> None:
        with self._cond:
            if self._stop:
                return
            self._jobs.pop(key, None)
            self._jobs[key] = fn
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._jobs and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                _, fn = self._jobs.popitem(last=False)
            try:
                fn()
            except Exception:
                log.exception("ground-station processing job failed")

    def stop(self) -> None:
        with self._cond:
            self._stop = True
            self._jobs.clear()
            self._cond.notify_all()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)


# ---------------------------------------------------------------------------------------------
# The state
# ---------------------------------------------------------------------------------------------


class GroundStationState:
    """Everything the ground station knows, per drone, fed by ``link``.

    Parameters
    ----------
    link : Link-like
        Needs ``subscribe`` and ``watch_liveliness``; ``declare_token`` is used when present (not in
        replay) to hold ``sewerdrone/<drone_id>/alive/groundstation`` for every drone served.
    drone_ids : tuple of str
        Serve only these (empty: every drone found by liveliness or data).
    replay : bool
        True in replay: no liveliness token is declared.
    scene : object or None
        The 3D scene (:class:`groundstation.scene3d.Scene3D`); updated from the processing thread.
    jpeg_quality : int
        Quality of the frames sent to browsers.
    clock : callable or None
        Seconds for arrival times and ages (default ``time.monotonic``). In replay the log's time
        (the replay position), so ages stand still while paused and count in log time.
    """

    def __init__(self, link: Any, *, drone_ids: tuple[str, ...] = (), replay: bool = False, scene: Any = None,
                 jpeg_quality: int = 80, clock: Callable[[], float] | None = None) -> None:
        self.link = link
        self.replay = replay
        self.scene = scene
        self._now = clock or time.monotonic
        #: Where the page finds the report of this mission (None: why not in ``report_reason``).
        self.report_url: str | None = None
        self.report_reason = "the ground station is not recording this mission (start it with --record)"
        self.jpeg_quality = int(jpeg_quality)
        self._configured = tuple(drone_ids)
        self._lock = threading.RLock()
        self._drones: dict[str, DroneData] = {d: DroneData(d) for d in drone_ids}
        self._feeds: list[LiveFeed] = []
        self._tokens: dict[str, Any] = {}
        self._frames = FrameEncoder()
        self._processor = _Processor()
        # the 3D scene has a thread of its own: its updates (clouds, paths) never delay a camera frame
        self._scene_processor = _Processor("groundstation-scene") if scene is not None else None
        self._handles: list[Any] = []
        self._closed = False
        for d in drone_ids:
            self._ensure_token(d)
        self._handles.append(link.subscribe(f"{m.ROOT}/*/**", self._on_message))
        self._handles.append(link.watch_liveliness(f"{m.ROOT}/*/{Keys.ALIVE}/**", self._on_liveliness))
        # cameras the mission runs at their standby rate (Keys.*_STANDBY): the page says so beside their rate
        self._handles.append(link.watch_liveliness(f"{m.ROOT}/*/camera/*/standby/**", self._on_standby))

    # -- lifecycle --------------------------------------------------------------------------

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for h in self._handles:
            try:
                h.close()
            except Exception:
                log.exception("closing a subscription failed")
        self._processor.stop()
        if self._scene_processor is not None:
            self._scene_processor.stop()
        with self._lock:
            tokens, self._tokens = list(self._tokens.values()), {}
        for t in tokens:
            try:
                t.close()
            except Exception:
                log.exception("closing a liveliness token failed")

    # -- feeds ------------------------------------------------------------------------------

    def add_feed(self, feed: LiveFeed) -> None:
        with self._lock:
            self._feeds.append(feed)
            d = self._drones.get(feed.drone_id) if feed.drone_id else None
            frame, tof = (d.frame_message, d.tof_message) if d else (None, None)
        feed.put("drones", self.drones())
        if feed.drone_id:
            feed.put("state", self.snapshot(feed.drone_id))
            if d is not None and d.latest_detections is not None:
                feed.put("detections", detections_json(feed.drone_id, d.latest_detections),
                         key=str(d.latest_detections.header.stamp_ns))
            if d is not None and d.plan is not None:
                feed.put("plan", {"type": "plan", "drone": feed.drone_id, "data": jsonable(d.plan)})
            if frame is not None:
                feed.put("tracking", frame)
            if tof is not None:
                feed.put("tof", tof)

    def remove_feed(self, feed: LiveFeed) -> None:
        feed.closed = True
        with self._lock:
            if feed in self._feeds:
                self._feeds.remove(feed)

    def _push(self, drone_id: str | None, kind: str, item: Any, *, key: str | None = None) -> None:
        with self._lock:
            feeds = [f for f in self._feeds if drone_id is None or f.drone_id == drone_id]
        for f in feeds:
            f.put(kind, item, key=key)

    def _push_state(self, drone_id: str) -> None:
        with self._lock:
            has = any(f.drone_id == drone_id for f in self._feeds)
        if has:
            self._push(drone_id, "state", _LazySnapshot(self, drone_id))

    # -- drones -----------------------------------------------------------------------------

    def _serves(self, drone_id: str) -> bool:
        return not self._configured or drone_id in self._configured

    def _drone(self, drone_id: str) -> DroneData | None:
        """The drone's data, created on first sight (None when not served). Call under the lock."""
        d = self._drones.get(drone_id)
        if d is None and self._serves(drone_id):
            d = self._drones[drone_id] = DroneData(drone_id)
            self._processor.submit(("token", drone_id), lambda: self._ensure_token(drone_id))
            self._processor.submit(("drones",), lambda: self._push(None, "drones", self.drones()))
        return d

    def _ensure_token(self, drone_id: str) -> None:
        if self.replay or self._closed or not hasattr(self.link, "declare_token"):
            return
        with self._lock:
            if drone_id in self._tokens:
                return
        try:
            token = self.link.declare_token(m.key(drone_id, f"{Keys.ALIVE}/{GROUNDSTATION_NODE}"))
        except Exception:
            log.exception("could not declare the ground station's liveliness token for %s", drone_id)
            return
        with self._lock:
            self._tokens[drone_id] = token

    def known(self, drone_id: str) -> bool:
        with self._lock:
            return drone_id in self._drones

    def drone_ids(self) -> list[str]:
        with self._lock:
            return sorted(self._drones)

    def drones(self) -> dict[str, Any]:
        """``{"type": "drones", "drones": [{drone_id, alive, nodes, mission_state, last_message_age_s}]}``."""
        now = self._now()
        out = []
        with self._lock:
            for d in sorted(self._drones.values(), key=lambda x: x.drone_id):
                out.append({
                    "drone_id": d.drone_id,
                    "alive": d.alive,
                    "nodes": sorted(d.alive_tokens),
                    "mission_state": d.mission.state.value if d.mission else None,
                    "last_message_age_s": None if d.last_message_mono is None else round(now - d.last_message_mono, 3),
                })
        return {"type": "drones", "drones": out}

    def _on_standby(self, key_expr: str, alive: bool) -> None:
        parts = key_expr.split("/")  # sewerdrone/<drone>/camera/<cam>/standby/<holder>
        if len(parts) < 6 or parts[0] != m.ROOT or parts[2] != "camera" or parts[4] != "standby":
            return
        with self._lock:
            d = self._drones.get(parts[1])
            if d is None:
                return
            (d.standby.add if alive else d.standby.discard)("camera/" + parts[3])
        self._push_state(parts[1])

    def _on_liveliness(self, key_expr: str, alive: bool) -> None:
        parts = key_expr.split("/")
        if len(parts) < 4 or parts[0] != m.ROOT or parts[2] != Keys.ALIVE:
            return
        drone_id, node = parts[1], "/".join(parts[3:])
        if node == GROUNDSTATION_NODE:
            return  # our own token (or another ground station's): not the drone
        with self._lock:
            d = self._drone(drone_id) if alive else self._drones.get(drone_id)
            if d is None:
                return
            was = d.alive
            (d.alive_tokens.add if alive else d.alive_tokens.discard)(node)
            now = self._now()
            if d.alive and not was:
                d.alive_since_mono, d.lost_at_mono = now, None
            elif was and not d.alive:
                d.lost_at_mono = now
        log.info("drone %s node %s %s", drone_id, node, "alive" if alive else "lost")
        self._push(None, "drones", self.drones())
        self._push_state(drone_id)

    # -- messages ---------------------------------------------------------------------------

    def _on_message(self, key_expr: str, msg: Any) -> None:
        try:
            drone_id = m.drone_id_of(key_expr)
        except ValueError:
            return
        suffix = key_expr.split("/", 2)[2] if key_expr.count("/") >= 2 else ""
        if suffix.startswith(Keys.ALIVE):
            return
        now = self._now()
        header = getattr(msg, "header", None)
        latency_ms = None
        if header is not None and not self.replay and int(header.stamp_ns) > 0 and not isinstance(msg, m.CameraInfo):
            latency_ms = (time.time_ns() - int(header.stamp_ns)) / 1e6
        with self._lock:
            d = self._drone(drone_id)
            if d is None:
                return
            d.last_message_mono = now
            st = d.streams.get(suffix)
            if st is None:
                st = d.streams[suffix] = _StreamStat()
            st.add(now, latency_ms)
        handler = _HANDLERS.get(type(msg))
        if handler is not None:
            handler(self, drone_id, suffix, msg, now)

    def _on_image(self, drone_id: str, suffix: str, msg: m.Image, now: float) -> None:
        if suffix == Keys.TRACKING_IMAGE:
            self._processor.submit((drone_id, "tracking"), lambda: self._process_tracking(drone_id, msg))
        elif suffix == Keys.TOF_DEPTH:
            self._processor.submit((drone_id, "tof"), lambda: self._process_tof(drone_id, msg))

    def _on_camera_info(self, drone_id: str, suffix: str, msg: m.CameraInfo, now: float) -> None:
        with self._lock:
            d = self._drones[drone_id]
            if suffix == Keys.TRACKING_INFO:
                d.tracking_info = msg
            elif suffix == Keys.TOF_INFO:
                d.tof_info = msg

    def _on_detections(self, drone_id: str, suffix: str, msg: m.Detections, now: float) -> None:
        with self._lock:
            d = self._drones[drone_id]
            d.detections[msg.header.stamp_ns] = msg
            while len(d.detections) > _DETECTIONS_KEPT:
                d.detections.popitem(last=False)
            d.latest_detections = msg
        self._push(drone_id, "detections", detections_json(drone_id, msg), key=str(msg.header.stamp_ns))
        self._scene_job(drone_id, "manholes", msg)

    def _on_vehicle(self, drone_id: str, suffix: str, msg: m.VehicleState, now: float) -> None:
        with self._lock:
            self._drones[drone_id].note_vehicle(msg, now)
        self._push_state(drone_id)
        self._scene_job(drone_id, "pose", msg)

    def _on_mission(self, drone_id: str, suffix: str, msg: m.MissionState, now: float) -> None:
        with self._lock:
            self._drones[drone_id].note_mission(msg, now)
        self._push(None, "drones", self.drones())
        self._push_state(drone_id)
        self._scene_job(drone_id, "mission", msg)

    def _on_plan(self, drone_id: str, suffix: str, msg: m.DescentPlan, now: float) -> None:
        with self._lock:
            self._drones[drone_id].plan = msg
        self._push(drone_id, "plan", {"type": "plan", "drone": drone_id, "data": jsonable(msg)})
        self._scene_job(drone_id, "plan", msg)

    def _on_shaft(self, drone_id: str, suffix: str, msg: m.ShaftEstimate, now: float) -> None:
        with self._lock:
            self._drones[drone_id].shaft = msg
        self._scene_job(drone_id, "shaft", msg)

    def _on_health(self, drone_id: str, suffix: str, msg: m.Health, now: float) -> None:
        with self._lock:
            d = self._drones[drone_id]
            d.health[msg.node] = msg
            d.health_mono[msg.node] = now
        self._push_state(drone_id)

    def _on_log(self, drone_id: str, suffix: str, msg: m.LogEvent, now: float) -> None:
        with self._lock:
            self._drones[drone_id].log_events.append(msg)
        self._push_state(drone_id)

    def _on_truth(self, drone_id: str, suffix: str, msg: m.SimTruth, now: float) -> None:
        with self._lock:
            self._drones[drone_id].truth = msg

    def _on_ack(self, drone_id: str, suffix: str, msg: Any, now: float) -> None:
        # Replies recorded in a mission log (replay) or published by a recorder.
        self.record_reply(drone_id, msg)

    def record_reply(self, drone_id: str, reply: Any, *, request: dict[str, Any] | None = None) -> None:
        """Keep a CommandAck or TargetReply (shown on the page); an accepted target becomes the goal."""
        item = {"kind": type(reply).__name__, "t_ms": time.time() * 1000.0, "data": jsonable(reply),
                "request": request or {}}
        with self._lock:
            d = self._drone(drone_id)
            if d is None:
                return
            d.acks.append(item)
            if isinstance(reply, m.TargetReply) and reply.accepted:
                d.target = jsonable(reply)
        self._push_state(drone_id)
        if isinstance(reply, m.TargetReply) and reply.accepted and reply.goal_m is not None:
            self._scene_job(drone_id, "target", reply)

    # -- processing thread jobs ------------------------------------------------------------

    def _scene_job(self, drone_id: str, kind: str, msg: Any) -> None:
        if self.scene is None or self._scene_processor is None:
            return
        self._scene_processor.submit((drone_id, "scene", kind), lambda: self.scene.update(drone_id, kind, msg, self))

    def _process_tracking(self, drone_id: str, msg: m.Image) -> None:
        with self._lock:
            d = self._drones[drone_id]
            info, det = d.tracking_info, d.latest_detections
        f = self._frames.tracking(drone_id, msg, info, det, self.jpeg_quality)
        if f is None:
            return
        with self._lock:
            d.frame_jpeg, d.frame_stamp_ns, d.frame_size = f.jpeg, f.stamp_ns, f.size
            d.frame_undistorted, d.frame_message = f.undistorted, f.message
        self._push(drone_id, "tracking", f.message)

    def _process_tof(self, drone_id: str, msg: m.Image) -> None:
        with self._lock:
            info = self._drones[drone_id].tof_info
        f = self._frames.tof(drone_id, msg, info, self.jpeg_quality)
        if f is None:
            return
        with self._lock:
            d = self._drones[drone_id]
            d.tof_jpeg, d.tof_stamp_ns, d.tof_message = f.jpeg, f.stamp_ns, f.message
        self._push(drone_id, "tof", f.message)
        self._scene_job(drone_id, "tof", (msg, f.depth_m))

    # -- reading ----------------------------------------------------------------------------

    def latest_frame(self, drone_id: str) -> tuple[bytes, int] | None:
        with self._lock:
            d = self._drones.get(drone_id)
            return (d.frame_jpeg, d.frame_stamp_ns) if d is not None and d.frame_jpeg else None

    def latest_tof(self, drone_id: str) -> tuple[bytes, int] | None:
        with self._lock:
            d = self._drones.get(drone_id)
            return (d.tof_jpeg, d.tof_stamp_ns) if d is not None and d.tof_jpeg else None

    def detections_for(self, drone_id: str, stamp_ns: int) -> m.Detections | None:
        with self._lock:
            d = self._drones.get(drone_id)
            return None if d is None else d.detections.get(int(stamp_ns))

    def vehicle_pose(self, drone_id: str) -> tuple[np.ndarray, np.ndarray] | None:
        with self._lock:
            d = self._drones.get(drone_id)
            if d is None or d.vehicle is None:
                return None
            return np.asarray(d.vehicle.position_m, float), np.asarray(d.vehicle.orientation_wxyz, float)

    def data(self, drone_id: str) -> DroneData | None:
        """The live DroneData (read under :meth:`locked`)."""
        return self._drones.get(drone_id)

    def locked(self) -> threading.RLock:
        return self._lock

    def snapshot(self, drone_id: str) -> dict[str, Any]:
        """The drone's state as JSON data for the page and ``GET /api/drones/{id}/state``."""
        now = self._now()
        with self._lock:
            d = self._drones.get(drone_id)
            if d is None:
                raise KeyError(drone_id)
            return drone_snapshot(d, now, replay=self.replay, report_url=self.report_url,
                                  report_reason=self.report_reason)

    # -- replay --------------------------------------------------------------------------------

    def rewind(self, paths: dict[str, np.ndarray] | None = None) -> None:
        """A replay jumped: forget what was learnt from messages after the new position (targets,
        plans, detections, events, the flown path) and rebuild the flown path and the 3D scene as of
        then. ``paths`` gives each drone's flown path up to the new position ((N, 3) map)."""
        paths = paths or {}
        with self._lock:
            ids = list(self._drones)
            for drone_id in ids:
                self._drones[drone_id].rewind(paths.get(drone_id, np.zeros((0, 3))))
        if self.scene is not None:
            for drone_id in ids:
                self.scene.reset(drone_id)
                with self._lock:
                    trail = np.asarray(list(self._drones[drone_id].trail_m), float).reshape(-1, 3)
                if len(trail) >= 2:
                    self.scene.rebuild_trail(drone_id, trail)


class _LazySnapshot:
    """A state push that is built only when the websocket sends it (coalesces bursts)."""

    __slots__ = ("state", "drone_id")

    def __init__(self, state: GroundStationState, drone_id: str) -> None:
        self.state, self.drone_id = state, drone_id

    def build(self) -> dict[str, Any]:
        return self.state.snapshot(self.drone_id)


_HANDLERS: dict[type, Callable[..., None]] = {
    m.Image: GroundStationState._on_image,
    m.CameraInfo: GroundStationState._on_camera_info,
    m.Detections: GroundStationState._on_detections,
    m.VehicleState: GroundStationState._on_vehicle,
    m.MissionState: GroundStationState._on_mission,
    m.DescentPlan: GroundStationState._on_plan,
    m.ShaftEstimate: GroundStationState._on_shaft,
    m.Health: GroundStationState._on_health,
    m.LogEvent: GroundStationState._on_log,
    m.SimTruth: GroundStationState._on_truth,
    m.CommandAck: GroundStationState._on_ack,
    m.TargetReply: GroundStationState._on_ack,
}
