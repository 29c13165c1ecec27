"""What the ground station knows about each drone, fed by the link, read by the API and the websockets.

Link callbacks run on Zenoh's threads and must not block: they only store the newest message and
hand heavy work (undistorting and JPEG-encoding frames, colourising depth, updating the 3D scene) to
one processing thread, newest-wins per (drone, kind). Browsers get the results through
:class:`LiveFeed` objects: one slot per kind, so a slow browser only ever skips frames, it never
queues them, and never slows the link or the other browsers.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import json
import logging
import math
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from sewerdrone import messages as m
from sewerdrone.messages import Keys

log = logging.getLogger(__name__)

GROUNDSTATION_NODE = "groundstation"
FRAME_MAGIC = b"GSF1"
_JS_SAFE_INT = 2**53 - 1
_LOG_EVENTS_KEPT = 100
_ACKS_KEPT = 30
_DETECTIONS_KEPT = 64
_TRAIL_KEPT = 2000
_TRAIL_STEP_M = 0.05


# ---------------------------------------------------------------------------------------------
# JSON for the browser
# ---------------------------------------------------------------------------------------------


def jsonable(obj: Any) -> Any:
    """A message (or any value) as plain JSON data for the browser.

    Enums become their values, ``bytes`` their length (pixels travel as binary frames), integers
    beyond JavaScript's 2**53 (nanosecond stamps) become decimal strings so they survive
    ``JSON.parse``, and non-finite floats become None.
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return {"bytes": len(obj)}
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, (int, np.integer)):
        v = int(obj)
        return str(v) if abs(v) > _JS_SAFE_INT else v
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, collections.deque)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    return str(obj)


def frame_message(header: dict[str, Any], payload: bytes) -> bytes:
    """A binary websocket message: ``b"GSF1" | u32 LE header length | JSON header | image bytes``."""
    h = json.dumps(header, separators=(",", ":")).encode()
    return FRAME_MAGIC + struct.pack("<I", len(h)) + h + payload


def parse_frame_message(data: bytes) -> tuple[dict[str, Any], bytes]:
    """Inverse of :func:`frame_message` (tests and tools); ValueError when malformed."""
    if len(data) < 8 or data[:4] != FRAME_MAGIC:
        raise ValueError("data is not a ground-station frame message")
    (n,) = struct.unpack_from("<I", data, 4)
    if 8 + n > len(data):
        raise ValueError("frame message truncated")
    return json.loads(data[8 : 8 + n]), data[8 + n :]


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
    # the mission so far (for the summary at LANDED)
    mission_start_mono: float | None = None
    min_z_m: float | None = None
    reached_bottom: bool = False
    deviations: list = field(default_factory=list)

    @property
    def alive(self) -> bool:
        return bool(self.alive_tokens)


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


def _colorise_depth(depth_m: np.ndarray, lo_m: float = 0.5, hi_m: float = 4.0) -> np.ndarray:
    """(H, W) depth in metres (NaN invalid) → (H, W, 3) BGR uint8, near = warm, invalid = black."""
    import cv2

    d = np.nan_to_num(depth_m, nan=0.0)
    valid = d > 0
    scaled = np.clip((d - lo_m) / max(hi_m - lo_m, 1e-6), 0.0, 1.0)
    u8 = (255 - scaled * 255).astype(np.uint8)
    bgr = cv2.applyColorMap(u8, cv2.COLORMAP_TURBO)
    bgr[~valid] = 0
    return bgr


def _lateral(d: Any) -> dict | None:
    """The live lateral deviation by the one definition of :mod:`sewerdrone.metrics`: the vehicle from the
    ToF-fitted axis (the page has no truth of the shaft), with the reference it is measured from."""
    from sewerdrone.metrics import lateral_deviation

    sh, vs = d.shaft, d.vehicle
    if sh is None or vs is None or not getattr(sh, "ok", False):
        return None
    dev, ref = lateral_deviation(np.asarray(vs.position_m[:2], dtype=float), fitted_axis_xy_m=tuple(sh.axis_xy_m))
    return {"deviation_m": round(float(dev[0]), 4), "reference": ref}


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
        self._maps: dict[Any, tuple[np.ndarray, np.ndarray]] = {}
        self._processor = _Processor()
        # the 3D scene has a thread of its own: its updates (clouds, paths) never delay a camera frame
        self._scene_processor = _Processor("groundstation-scene") if scene is not None else None
        self._handles: list[Any] = []
        self._closed = False
        for d in drone_ids:
            self._ensure_token(d)
        self._handles.append(link.subscribe(f"{m.ROOT}/*/**", self._on_message))
        self._handles.append(link.watch_liveliness(f"{m.ROOT}/*/{Keys.ALIVE}/**", self._on_liveliness))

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
                feed.put("detections", self._detections_json(feed.drone_id, d.latest_detections),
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
        self._push(drone_id, "detections", self._detections_json(drone_id, msg), key=str(msg.header.stamp_ns))
        self._scene_job(drone_id, "manholes", msg)

    def _detections_json(self, drone_id: str, msg: m.Detections) -> dict[str, Any]:
        return {"type": "detections", "drone": drone_id, "stamp": str(msg.header.stamp_ns), "data": jsonable(msg)}

    def _on_vehicle(self, drone_id: str, suffix: str, msg: m.VehicleState, now: float) -> None:
        with self._lock:
            d = self._drones[drone_id]
            d.vehicle, d.vehicle_mono = msg, now
            p = np.asarray(msg.position_m, dtype=float)
            if np.all(np.isfinite(p)) and (not d.trail_m or np.linalg.norm(p - d.trail_m[-1]) >= _TRAIL_STEP_M):
                d.trail_m.append(p)
            if np.all(np.isfinite(p)) and (d.mission_start_mono is not None or d.min_z_m is not None):
                d.min_z_m = float(p[2]) if d.min_z_m is None else min(d.min_z_m, float(p[2]))
        self._push_state(drone_id)
        self._scene_job(drone_id, "pose", msg)

    def _on_mission(self, drone_id: str, suffix: str, msg: m.MissionState, now: float) -> None:
        S = m.MissionStateName
        with self._lock:
            d = self._drones[drone_id]
            old = d.mission.state if d.mission is not None else None
            d.mission = msg
            st = msg.state
            if st != old:
                if st in (S.ARMING, S.TAKEOFF) and old in (None, S.IDLE, S.LANDED):
                    d.mission_start_mono, d.min_z_m, d.reached_bottom, d.deviations = now, None, False, []
                    if d.vehicle is not None:
                        d.min_z_m = float(d.vehicle.position_m[2])
                if st == S.AT_BOTTOM:
                    d.reached_bottom = True
                if st in (S.HOLD, S.ABORT, S.FAILSAFE):
                    d.deviations.append({"state": st.value, "reason": msg.reason, "from": msg.previous.value})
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

    def _rectify_maps(self, info: m.CameraInfo, K_new: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from sewerdrone.geometry import fisheye_rectify_maps

        k = (info.K, info.D, info.width, info.height, tuple(np.round(K_new.ravel(), 6)))
        maps = self._maps.get(k)
        if maps is None:
            if len(self._maps) > 8:
                self._maps.clear()
            maps = fisheye_rectify_maps(info.K_matrix(), info.D_array(), (info.width, info.height), K_new)
            self._maps[k] = maps
        return maps

    def _process_tracking(self, drone_id: str, msg: m.Image) -> None:
        import cv2

        try:
            img = m.image_to_array(msg)
        except m.DecodeError as exc:
            log.warning("tracking frame of %s dropped: %s", drone_id, exc)
            return
        with self._lock:
            d = self._drones[drone_id]
            info = d.tracking_info
            det = d.latest_detections
        undistorted = False
        if info is not None and info.D_array() is not None and (info.width, info.height) == (msg.width, msg.height):
            K_new = np.asarray(det.K_undistorted, dtype=float).reshape(3, 3) if det is not None and len(det.K_undistorted) == 9 else info.K_matrix()
            map1, map2 = self._rectify_maps(info, K_new)
            img = cv2.remap(img, map1, map2, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            undistorted = True
        elif info is not None and info.D_array() is None:
            undistorted = True  # a pinhole camera: the image is already undistorted
        ok, buf = cv2.imencode(".jpg", img, [int(cv2.IMWRITE_JPEG_QUALITY), self.jpeg_quality])
        if not ok:
            log.warning("JPEG encoding of a tracking frame of %s failed", drone_id)
            return
        jpeg = buf.tobytes()
        stamp = int(msg.header.stamp_ns)
        header = {"type": "frame", "camera": "tracking", "drone": drone_id, "stamp": str(stamp),
                  "stamp_ms": stamp / 1e6, "seq": msg.header.seq, "w": int(img.shape[1]), "h": int(img.shape[0]),
                  "undistorted": undistorted}
        fm = frame_message(header, jpeg)
        with self._lock:
            d.frame_jpeg, d.frame_stamp_ns, d.frame_size = jpeg, stamp, (int(img.shape[1]), int(img.shape[0]))
            d.frame_undistorted, d.frame_message = undistorted, fm
        self._push(drone_id, "tracking", fm)

    def _process_tof(self, drone_id: str, msg: m.Image) -> None:
        import cv2

        try:
            depth = m.image_to_array(msg)
        except m.DecodeError as exc:
            log.warning("ToF frame of %s dropped: %s", drone_id, exc)
            return
        if depth.dtype != np.float32:
            return
        with self._lock:
            info = self._drones[drone_id].tof_info
        lo, hi = (info.depth_min_m or 0.5, info.depth_max_m or 4.0) if info is not None else (0.5, 4.0)
        bgr = _colorise_depth(depth, lo, hi)
        ok, buf = cv2.imencode(".jpg", bgr, [int(cv2.IMWRITE_JPEG_QUALITY), self.jpeg_quality])
        if not ok:
            return
        stamp = int(msg.header.stamp_ns)
        header = {"type": "frame", "camera": "tof", "drone": drone_id, "stamp": str(stamp), "stamp_ms": stamp / 1e6,
                  "w": msg.width, "h": msg.height, "depth_min_m": lo, "depth_max_m": hi}
        fm = frame_message(header, buf.tobytes())
        with self._lock:
            d = self._drones[drone_id]
            d.tof_jpeg, d.tof_stamp_ns, d.tof_message = buf.tobytes(), stamp, fm
        self._push(drone_id, "tof", fm)
        self._scene_job(drone_id, "tof", (msg, depth))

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
            vehicle = jsonable(d.vehicle) if d.vehicle else None
            if vehicle is not None and d.vehicle_mono is not None:
                vehicle["message_age_s"] = round(now - d.vehicle_mono, 3)
                vehicle["heartbeat_age_total_s"] = round(d.vehicle.heartbeat_age_s + (now - d.vehicle_mono), 3)
            health = {}
            for node, h in d.health.items():
                hj = jsonable(h)
                hj["age_s"] = round(now - d.health_mono.get(node, now), 3)
                health[node] = hj
            det = d.latest_detections
            return {
                "type": "state",
                "drone": drone_id,
                "replay": self.replay,
                "link": {
                    "alive": d.alive,
                    "nodes": sorted(d.alive_tokens),
                    "lost_for_s": None if d.lost_at_mono is None else round(now - d.lost_at_mono, 3),
                    "last_message_age_s": None if d.last_message_mono is None else round(now - d.last_message_mono, 3),
                },
                "vehicle": vehicle,
                "mission": jsonable(d.mission) if d.mission else None,
                "health": health,
                "streams": {k: v.summary(now) for k, v in sorted(d.streams.items())},
                "frame": {"stamp": str(d.frame_stamp_ns), "w": d.frame_size[0], "h": d.frame_size[1],
                          "undistorted": d.frame_undistorted} if d.frame_jpeg else None,
                "detections": {"stamp": str(det.header.stamp_ns), "algorithm": det.algorithm,
                               "candidates": len(det.candidates), "manholes": len(det.manholes),
                               "selected_track_id": det.selected_track_id, "processing_ms": det.processing_ms,
                               "reason": det.reason} if det else None,
                "plan": jsonable(d.plan) if d.plan else None,
                "shaft": jsonable(d.shaft) if d.shaft else None,
                "lateral": _lateral(d),
                "target": d.target,
                "truth": jsonable(d.truth) if d.truth else None,
                "log": [jsonable(e) for e in list(d.log_events)[-40:]],
                "acks": list(d.acks)[-20:],
                "summary": self._summary(d, now),
            }

    def _summary(self, d: DroneData, now: float) -> dict[str, Any]:
        """The mission so far: outcome, depth reached below the street, deviations, report link."""
        S = m.MissionStateName
        aborted = [x for x in d.deviations if x["state"] in (S.ABORT.value, S.FAILSAFE.value)]
        if aborted:
            outcome, ok = f"{aborted[-1]['state'].lower()}: {aborted[-1]['reason']}", False
        elif d.reached_bottom:
            outcome, ok = "inspection done: reached the bottom of the shaft and climbed out", True
        elif d.mission is not None and d.mission.state == S.LANDED:
            outcome, ok = f"landed without reaching the bottom: {d.mission.reason}", False
        else:
            outcome, ok = "in progress", None
        depth = None if d.min_z_m is None else round(max(0.0, -d.min_z_m), 3)
        return {"outcome": outcome, "ok": ok, "depth_reached_m": depth, "reached_bottom": d.reached_bottom,
                "deviations": list(d.deviations[-20:]),
                "duration_s": None if d.mission_start_mono is None else round(now - d.mission_start_mono, 1),
                "report_url": self.report_url, "report_reason": "" if self.report_url else self.report_reason}

    # -- replay --------------------------------------------------------------------------------

    def rewind(self, paths: dict[str, np.ndarray] | None = None) -> None:
        """A replay jumped: forget what was learnt from messages after the new position (targets,
        plans, detections, events, the flown path) and rebuild the flown path and the 3D scene as of
        then. ``paths`` gives each drone's flown path up to the new position ((N, 3) map)."""
        paths = paths or {}
        with self._lock:
            ids = list(self._drones)
            for drone_id in ids:
                d = self._drones[drone_id]
                d.trail_m.clear()
                for p in np.asarray(paths.get(drone_id, np.zeros((0, 3))), float).reshape(-1, 3):
                    if not d.trail_m or np.linalg.norm(p - d.trail_m[-1]) >= _TRAIL_STEP_M:
                        d.trail_m.append(p)
                d.target, d.plan, d.shaft, d.latest_detections = None, None, None, None
                d.detections.clear()
                d.log_events.clear()
                d.acks.clear()
                d.mission = None
                d.mission_start_mono, d.min_z_m, d.reached_bottom, d.deviations = None, None, False, []
                if d.trail_m:
                    d.min_z_m = float(min(p[2] for p in d.trail_m))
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
