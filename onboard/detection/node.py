"""The detection node: tracking frames in, ``Detections`` out, and the operator's target resolved.

Subscribes to the tracking camera (image + info) and the vehicle state (for the pose at each frame's
capture time), runs :func:`detect_manholes` and the tracker on its own worker thread (the newest frame
wins; link callbacks only hand frames over), publishes :class:`Detections` on ``Keys.DETECTIONS`` and
:class:`Health` on ``Keys.HEALTH + "/detection"`` at 1 Hz. The mission state machine owns the TARGET
queryable and calls :meth:`DetectionNode.resolve_target`.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from onboard.detection.manhole import ManholeParams, detect_manholes
from onboard.detection.target import resolve_target
from onboard.detection.tracking import ManholeTracker, Track, TrackerParams
from onboard.pose_buffer import PoseBuffer
from sewerdrone import messages
from sewerdrone.messages import (
    CameraInfo,
    Detections,
    Header,
    Health,
    Image,
    Keys,
    StreamStat,
    TargetReply,
    TargetRequest,
    VehicleState,
    key,
)

log = logging.getLogger(__name__)

NODE_NAME = "detection"


class DetectionNode:
    """Manhole detection on the drone.

    Parameters
    ----------
    link : Link
        Transport (ZenohLink in the product, InMemoryLink in tests).
    drone_id : str
        Drone whose keys to use.
    algorithm : {"aamed", "contour"}
        Ellipse detector.
    params : ManholeParams, optional
        Detection tunables.
    tracker_params : TrackerParams, optional
        Tracking tunables.
    max_distance_m, geofence_radius_m : float
        Limits for accepted targets (see :func:`resolve_target`).
    """

    def __init__(
        self,
        link: Any,
        drone_id: str,
        *,
        algorithm: str = "aamed",
        params: ManholeParams | None = None,
        tracker_params: TrackerParams | None = None,
        max_distance_m: float = 10.0,
        geofence_radius_m: float = 50.0,
        health_period_s: float = 1.0,
        clock: Any = None,
        clock_ns: Any = None,
        threaded: bool = True,
    ) -> None:
        if algorithm not in ("aamed", "contour"):
            raise ValueError(f"algorithm must be 'aamed' or 'contour', got {algorithm!r}")
        key(drone_id, "")  # validates drone_id
        # lockstep runs (evaluation/evaluate.py): ``clock`` (s) / ``clock_ns`` (epoch ns) replace the wall
        # clock; with ``threaded=False`` no worker or health thread: call :meth:`process_pending`
        self._clock = clock if clock is not None else time.monotonic
        self._clock_ns = clock_ns if clock_ns is not None else messages.now_ns
        self._threaded = bool(threaded)
        self.link = link
        self.drone_id = drone_id
        self.algorithm = algorithm
        self.params = params if params is not None else ManholeParams()
        tp = tracker_params if tracker_params is not None else TrackerParams()
        ids = itertools.count(1)
        self.tracker = ManholeTracker(tp, ids=ids)
        # Manhole-sized circles on the ground that do not look dark inside like an open shaft (a far or
        # sunlit opening, or a closed cover): tracked apart, never offered, but an operator's click on one
        # chooses it (resolve_target); the ToF camera checks for an opening before the descent anyway.
        self.light_tracker = ManholeTracker(tp, ids=ids)
        self._adopted: set[int] = set()  # light tracks the operator chose: in self.tracker since
        self.max_distance_m = float(max_distance_m)
        self.geofence_radius_m = float(geofence_radius_m)
        self.health_period_s = float(health_period_s)
        self.poses = PoseBuffer()
        self._lock = threading.Lock()
        self._cv = threading.Condition(self._lock)
        self._frame: Image | None = None
        self._info: CameraInfo | None = None
        self._undistorter = None
        self._vehicle_position: tuple[float, float, float] | None = None
        self._selected = 0
        self._handles: list[Any] = []
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._seq = 0
        self._frames_in: deque[float] = deque(maxlen=60)
        self._dropped = 0
        self._processed = 0
        self._last_latency_ms = 0.0
        self._last_processed_s = 0.0
        self._last_reason = "no frame yet"
        self._errors = 0

    # -- lifecycle ------------------------------------------------------------------------

    def start(self) -> "DetectionNode":
        """Subscribe and start the worker and health threads."""
        if self._threads:
            return self
        k = lambda suffix: key(self.drone_id, suffix)  # noqa: E731
        self._handles.append(self.link.subscribe(k(Keys.TRACKING_INFO), self._on_info))
        self._handles.append(self.link.subscribe(k(Keys.VEHICLE_STATE), self._on_vehicle))
        self._handles.append(self.link.subscribe(k(Keys.TRACKING_IMAGE), self._on_image))
        for target, name in ((self._work, "detection-worker"), (self._health_loop, "detection-health")):
            if not self._threaded:
                self._threads.append(None)  # type: ignore[arg-type]  # marks the node started
                break
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def close(self) -> None:
        """Unsubscribe and stop the threads."""
        for h in self._handles:
            try:
                h.close()
            except Exception:  # closing must go on for the others
                log.exception("closing a subscription failed")
        self._handles.clear()
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        for t in self._threads:
            if t is not None:
                t.join(timeout=5.0)
        self._threads.clear()

    def __enter__(self) -> "DetectionNode":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- link callbacks (never block) ---------------------------------------------------------

    def _on_info(self, _key: str, msg: Any) -> None:
        if isinstance(msg, CameraInfo):
            with self._lock:
                self._info = msg

    def _on_vehicle(self, _key: str, msg: Any) -> None:
        if isinstance(msg, VehicleState):
            self.poses.add(msg.header.stamp_ns, msg.position_m, msg.orientation_wxyz)
            with self._lock:
                self._vehicle_position = tuple(float(x) for x in msg.position_m)

    def _on_image(self, _key: str, msg: Any) -> None:
        if not isinstance(msg, Image):
            return
        with self._cv:
            if self._frame is not None:
                self._dropped += 1  # the worker was busy: the newest frame wins
            self._frame = msg
            self._frames_in.append(self._clock())
            self._cv.notify()

    # -- the worker ------------------------------------------------------------------------------

    def has_pending(self) -> bool:
        """Lockstep mode: whether a frame waits for :meth:`process_pending`."""
        return self._frame is not None

    def process_pending(self) -> bool:
        """Lockstep mode: detect on the newest waiting frame now (on the caller's thread); False when
        no frame was waiting."""
        with self._cv:
            frame, self._frame = self._frame, None
            info = self._info
        if frame is None:
            return False
        try:
            self._process(frame, info)
        except Exception:
            self._errors += 1
            log.exception("detection failed on frame %d", frame.header.stamp_ns)
        return True

    def _work(self) -> None:
        while not self._stop.is_set():
            with self._cv:
                while self._frame is None and not self._stop.is_set():
                    self._cv.wait(timeout=0.2)
            if self._stop.is_set():
                return
            self.process_pending()  # counts and logs a bad frame: it must not kill the node

    def _process(self, frame: Image, info: CameraInfo | None) -> None:
        from onboard.detection.undistort import Undistorter

        t0 = time.perf_counter()
        stamp = int(frame.header.stamp_ns)
        if info is None:
            self._publish_empty(stamp, "no camera info yet", t0)
            return
        if (frame.width, frame.height) != (info.width, info.height):
            self._publish_empty(stamp, f"frame is {frame.width}×{frame.height}, camera info says {info.width}×{info.height}", t0)
            return
        if self._undistorter is None or not self._undistorter.matches(info):
            self._undistorter = Undistorter(info, focal_scale=self.params.focal_scale)
        try:
            gray = messages.image_to_array(frame)
        except messages.DecodeError as exc:
            self._publish_empty(stamp, f"bad frame: {exc}", t0)
            return
        if gray.dtype != np.uint8:
            self._publish_empty(stamp, f"frame encoding {frame.encoding.value} is not mono8", t0)
            return
        pose = self.poses.at(stamp)
        if not pose:
            self._publish_empty(stamp, f"no vehicle pose for the frame: {pose.reason}", t0)
            return
        T_map_optical = pose.T_map_base @ info.T_base_optical_matrix()
        result = detect_manholes(gray, info, T_map_optical, algorithm=self.algorithm, undistorter=self._undistorter, params=self.params)
        light, chosen = self._light_manholes(result, T_map_optical)
        tracked = self.tracker.update(tuple(result.manholes) + chosen, stamp)
        self.light_tracker.update(light, stamp)
        with self._lock:  # what a click that hits no manhole is told about
            self._last_frame_fit = (tuple(result.candidates), T_map_optical, self._undistorter.K_undistorted)
        with self._lock:
            selected = self._selected
        ms = (time.perf_counter() - t0) * 1e3
        self._publish(Detections(
            header=self._header(stamp),
            algorithm=self.algorithm,
            candidates=tuple(result.candidates),
            manholes=tracked,
            K_undistorted=tuple(float(x) for x in self._undistorter.K_undistorted.ravel()),
            processing_ms=ms,
            selected_track_id=selected,
            reason=result.reason,
        ), stamp, result.reason)

    def _light_manholes(self, result: Any, T_map_optical: np.ndarray) -> tuple[tuple, tuple]:
        """The manhole-sized circles of ``result`` that only the darkness test rejected (``result.light``):
        (those for the light tracker, those near a light track the operator chose, which feed that
        track in the main tracker)."""
        light = list(result.light)
        if not light:
            return (), ()

        def near(m: Any, c: Any, r: float) -> bool:
            return bool(np.hypot(m.center_map_m[0] - c[0], m.center_map_m[1] - c[1]) < r)

        gate = self.tracker.params.gate_m
        with self._lock:
            ids = tuple(self._adopted)
        adopted = [t for t in (self.tracker.get(i) for i in ids) if t is not None]
        with self._lock:  # forget the chosen tracks the tracker has dropped
            self._adopted -= set(ids) - {t.track_id for t in adopted}
        chosen = tuple(m for m in light if any(near(m, t.center_map_m, gate) for t in adopted))
        return tuple(m for m in light if m not in chosen), chosen

    def _header(self, stamp: int) -> Header:
        self._seq += 1
        return Header(stamp_ns=stamp, frame_id="tracking_undistorted", seq=self._seq)

    def _publish_empty(self, stamp: int, reason: str, t0: float) -> None:
        K = tuple(float(x) for x in self._undistorter.K_undistorted.ravel()) if self._undistorter is not None else ()
        with self._lock:
            selected = self._selected
        det = Detections(self._header(stamp), self.algorithm, (), (), K, (time.perf_counter() - t0) * 1e3, selected, reason)
        self._publish(det, stamp, reason)

    def _publish(self, det: Detections, stamp: int, reason: str) -> None:
        self.link.publish(key(self.drone_id, Keys.DETECTIONS), det)
        self._processed += 1
        self._last_processed_s = self._clock()
        self._last_latency_ms = max(0.0, (self._clock_ns() - stamp) / 1e6)
        self._last_reason = reason

    # -- health ---------------------------------------------------------------------------------

    def _health_loop(self) -> None:
        while not self._stop.wait(self.health_period_s):
            try:
                self.link.publish(key(self.drone_id, Keys.HEALTH + "/" + NODE_NAME), self.health())
            except Exception:
                log.exception("publishing health failed")

    def health(self) -> Health:
        """The node's health now."""
        now = self._clock()
        with self._lock:
            stamps = [s for s in self._frames_in if now - s <= 2.0]
            info = self._info
        rate = (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) >= 2 and stamps[-1] > stamps[0] else 0.0
        fresh = self._processed > 0 and now - self._last_processed_s < 2.0
        if info is None:
            ok, detail = False, "no camera info yet"
        elif not fresh:
            ok, detail = False, "no frame processed in the last 2 s"
        elif self._last_reason.startswith(("no vehicle pose", "bad frame", "frame is", "frame encoding")):
            ok, detail = False, self._last_reason
        else:
            ok, detail = True, f"{self.algorithm}: {len(self.tracker.tracks(confirmed_only=True))} confirmed manhole(s)"
        return Health(
            header=Header(stamp_ns=self._clock_ns(), frame_id=""),
            node=NODE_NAME,
            ok=ok,
            detail=detail,
            streams=(StreamStat("tracking_image", rate, self._last_latency_ms, self._dropped),),
            decode_errors=int(getattr(self.link, "decode_errors", 0)),
        )

    # -- operator's target --------------------------------------------------------------------------

    def resolve_target(self, request: TargetRequest) -> TargetReply:
        """Accept or reject a target request against the current tracks (thread-safe)."""
        with self._lock:
            position = self._vehicle_position
            und = self._undistorter
        if und is None:
            return TargetReply(request.request_id, False, "no tracking frame processed yet")
        if position is None:
            return TargetReply(request.request_id, False, "no vehicle position yet")
        def resolve(tracks: Any) -> TargetReply:
            return resolve_target(request, tracks, vehicle_position_m=position, max_distance_m=self.max_distance_m,
                                  geofence_radius_m=self.geofence_radius_m, K_undistorted=und.K_undistorted)

        reply = resolve(self.tracker.tracks())
        if not reply.accepted and (reply.reason == "no manhole at this pixel" or reply.reason.endswith("unknown")):
            # the operator's word for a manhole-sized circle that does not look open
            light = resolve(self.light_tracker.tracks())
            track = self.light_tracker.take(light.track_id) if light.accepted else None
            if track is not None:  # from now on one of the manholes, fed by its light detections
                self.tracker.adopt(track)
                with self._lock:
                    self._adopted.add(track.track_id)
                reply = dataclasses.replace(light, reason=(
                    f"{light.reason}, on the operator's word: it does not look dark inside like an open shaft; "
                    "the ToF camera checks for an opening before the descent"))
        if reply.accepted:
            self.set_selected(reply.track_id)
        elif request.track_id <= 0 and request.pixel_uv is not None and reply.reason == "no manhole at this pixel":
            with self._lock:
                fit = getattr(self, "_last_frame_fit", None)
            why = explain_miss(tuple(float(x) for x in request.pixel_uv), self.tracker.tracks() + self.light_tracker.tracks(), fit, self.params)
            reply = TargetReply(request.request_id, False, why, reply.track_id)
        return reply

    def ground_point(self, uv: tuple[float, float]) -> tuple[float, float, float] | None:
        """Where the ray through ``uv`` (the undistorted image of the last frame analysed) meets the
        ground plane, in ``map``; None before a frame, for a pixel off the image or at or above the horizon."""
        with self._lock:
            fit = getattr(self, "_last_frame_fit", None)
        if fit is None:
            return None
        _, T, K = fit
        u, v = float(uv[0]), float(uv[1])
        if not (math.isfinite(u) and math.isfinite(v)) or not (0 <= u <= 2 * K[0, 2] + 1 and 0 <= v <= 2 * K[1, 2] + 1):
            return None
        ray = np.asarray(T, dtype=float)[:3, :3] @ np.linalg.solve(np.asarray(K, dtype=float), np.array([u, v, 1.0]))
        origin = np.asarray(T, dtype=float)[:3, 3]
        if ray[2] > -1e-3:  # level or upwards: the sky or the horizon
            return None
        t = (self.params.plane_z_m - origin[2]) / ray[2]
        if t <= 0:
            return None
        p = origin + t * ray
        return float(p[0]), float(p[1]), float(p[2])

    def set_selected(self, track_id: int) -> None:
        """The track the mission is flying to (0 for none), echoed in every Detections."""
        with self._lock:
            self._selected = int(track_id)

    def tracks(self, *, confirmed_only: bool = False) -> tuple[Track, ...]:
        """Snapshot of the tracker's tracks."""
        return self.tracker.tracks(confirmed_only=confirmed_only)

    @property
    def processed(self) -> int:
        """Frames processed so far."""
        return self._processed


def explain_miss(uv: tuple[float, float], tracks: Any, fit: Any, params: ManholeParams) -> str:
    """Why a click at ``uv`` (undistorted pixels) selects no manhole, in the operator's words.

    ``tracks`` are the tracker's tracks (an unconfirmed one is "not confirmed yet"); ``fit`` is
    ``(candidates, T_map_optical, K_undistorted)`` of the last frame (an ellipse there that failed
    the manhole test is named with its size on the ground), None before the first frame.
    """
    from onboard.detection.conics import plane_homography
    from onboard.detection.manhole import _ground_from_homography
    from onboard.detection.target import ellipse_radius

    for t in tracks:
        if not t.confirmed and ellipse_radius(t.ellipse, uv) <= 1.1:
            return f"manhole #{t.track_id} not confirmed yet (seen {t.hits} times): wait a moment and click again"
    if fit is None:
        return "no ellipse here (no frame analysed yet)"
    candidates, T_map_optical, K = fit
    hit = [e for e in candidates if ellipse_radius(e, uv) <= 1.1]
    if not hit:
        return "no ellipse here"
    e = min(hit, key=lambda c: c.a_px * c.b_px)  # the innermost ellipse under the click
    g = _ground_from_homography(e, plane_homography(K, T_map_optical, params.plane_z_m), params.plane_z_m)
    if not g:
        return f"ellipse here is not a shape on the ground: {g.reason}"
    lo = params.diameter_m[0] - params.diameter_tol_m
    hi = params.diameter_m[1] + params.diameter_tol_m + params.frame_allowance_m
    d_major, d_minor = 2 * g.axes_m[0], 2 * g.axes_m[1]
    if g.circularity < params.min_circularity:
        return f"ellipse {d_major:.2f} × {d_minor:.2f} m on the ground: not round like a manhole"
    if d_minor < lo:
        return f"ellipse {g.diameter_m:.2f} m across: too small for a manhole ({params.diameter_m[0]:.2f}–{params.diameter_m[1]:.2f} m)"
    if d_major > hi:
        return f"ellipse {g.diameter_m:.2f} m across: too large for a manhole ({params.diameter_m[0]:.2f}–{params.diameter_m[1]:.2f} m)"
    return f"ellipse {g.diameter_m:.2f} m across, but not dark inside like an open shaft"
