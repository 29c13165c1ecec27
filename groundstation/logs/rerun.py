"""Re-run today's algorithms on a logged mission and compare with what was logged.

``which = "detection"`` feeds every logged tracking frame through
:func:`onboard.detection.detect_manholes`; ``which = "descent"`` every logged ToF depth frame through
:func:`onboard.descent.planner.plan_descent`, each with the camera info and the vehicle pose at the
frame's stamp from the same log. New results go out under a parallel drone id ``<id>-rerun`` (with
the frames, camera infos and vehicle state mirrored there), so the ground station shows the logged
drone and its re-run side by side. :func:`rerun_log` does it headless and sums up the differences.

The algorithms are imported lazily (they belong to the onboard package); the re-run has no tracker:
its manholes carry ``track_id`` 0.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sewerdrone import messages as m
from sewerdrone.errors import DecodeError
from sewerdrone.messages import Keys

log = logging.getLogger(__name__)

WHICH = ("detection", "descent")
RERUN_SUFFIX = "-rerun"
_MIRRORED = (Keys.TRACKING_IMAGE, Keys.TRACKING_INFO, Keys.TOF_DEPTH, Keys.TOF_INFO, Keys.VEHICLE_STATE)


def rerun_drone_id(drone_id: str) -> str:
    """The parallel drone id the re-run's results are published under."""
    return drone_id + RERUN_SUFFIX


@dataclass(frozen=True)
class RerunSummary:
    """Counts and differences of a re-run; falsy (with ``reason``) when no frame could be run.

    For detection, ``old_found``/``new_found`` count frames with at least one manhole, and
    ``center_diff_px_*`` compare the best manhole's circle centre where both found one. For descent
    they count frames with an ``ok`` plan, and ``waypoint_diff_m_*`` compare the first waypoints.
    """

    which: str
    frames: int
    old_results: int
    new_results: int
    old_found: int
    new_found: int
    both_found: int
    only_old: int
    only_new: int
    center_diff_px_mean: float = math.nan
    center_diff_px_max: float = math.nan
    waypoint_diff_m_mean: float = math.nan
    waypoint_diff_m_max: float = math.nan
    skipped: int = 0
    errors: int = 0
    drone_ids: tuple[str, ...] = ()
    new_messages: tuple = field(default=(), repr=False, compare=False)
    reason: str = ""

    def __bool__(self) -> bool:
        return self.frames > 0


class Rerunner:
    """Stateful re-run over a message stream in time order.

    :meth:`observe` takes every message (keeps poses and camera infos) and returns the frame to run
    (or None) plus the messages to mirror under the re-run id; :meth:`process` runs the algorithm on
    a frame and returns the new messages.
    """

    def __init__(self, which: str, *, algorithm: str = "aamed") -> None:
        if which not in WHICH:
            raise ValueError(f"which must be one of {WHICH}, got {which!r}")
        self.which = which
        self.algorithm = algorithm
        self._poses: dict[str, Any] = {}
        self._infos: dict[tuple[str, str], m.CameraInfo] = {}
        self._undistorters: dict[str, Any] = {}
        self._lock = threading.Lock()
        self.skipped = 0
        self.errors = 0
        self.frames = 0
        if which == "detection":
            from onboard.detection import detect_manholes  # noqa: F401  (fail early with a clear error)
        else:
            from onboard.descent.planner import plan_descent  # noqa: F401

    def observe(self, key: str, msg: Any) -> tuple[tuple[str, m.Image] | None, list[tuple[str, Any]]]:
        try:
            drone = m.drone_id_of(key)
        except ValueError:
            return None, []
        if drone.endswith(RERUN_SUFFIX):
            return None, []
        suffix = key[len(m.ROOT) + len(drone) + 2 :]
        mirror = [(m.key(rerun_drone_id(drone), suffix), msg)] if suffix in _MIRRORED else []
        with self._lock:
            if isinstance(msg, m.VehicleState):
                from onboard.pose_buffer import PoseBuffer

                self._poses.setdefault(drone, PoseBuffer(maxlen=2000)).add(
                    msg.header.stamp_ns, msg.position_m, msg.orientation_wxyz
                )
            elif isinstance(msg, m.CameraInfo):
                self._infos[(drone, suffix)] = msg
        job = None
        if isinstance(msg, m.Image):
            if (self.which == "detection" and suffix == Keys.TRACKING_IMAGE) or (
                self.which == "descent" and suffix == Keys.TOF_DEPTH
            ):
                job = (key, msg)
        return job, mirror

    def process(self, job: tuple[str, m.Image]) -> list[tuple[str, Any]]:
        key, img = job
        drone = m.drone_id_of(key)
        info_key = Keys.TRACKING_INFO if self.which == "detection" else Keys.TOF_INFO
        with self._lock:
            info = self._infos.get((drone, info_key))
            poses = self._poses.get(drone)
        if info is None or poses is None:
            self.skipped += 1
            return []
        pose = poses.at(img.header.stamp_ns, max_gap_ns=500_000_000)
        if not pose:
            self.skipped += 1
            return []
        T_map_optical = pose.T_map_base @ info.T_base_optical_matrix()
        try:
            arr = m.image_to_array(img)
        except DecodeError as exc:
            self.skipped += 1
            log.debug("re-run skipped a frame on %s: %s", key, exc)
            return []
        self.frames += 1
        out_drone = rerun_drone_id(drone)
        try:
            if self.which == "detection":
                return [(m.key(out_drone, Keys.DETECTIONS), self._detect(arr, img, info, T_map_optical))]
            return [(m.key(out_drone, Keys.DESCENT_PLAN), self._plan(arr, img, info, T_map_optical, pose))]
        except ValueError as exc:
            self.errors += 1
            log.warning("re-run of %s on %s refused the frame: %s", self.which, key, exc)
            return []

    def _detect(self, frame: np.ndarray, img: m.Image, info: m.CameraInfo, T: np.ndarray) -> m.Detections:
        from onboard.detection import Undistorter, detect_manholes

        und = self._undistorters.get(img.camera)
        if und is None or not und.matches(info):
            und = Undistorter(info)
            self._undistorters[img.camera] = und
        if frame.shape != (info.height, info.width):
            raise ValueError(f"frame {frame.shape} does not match its camera info {(info.height, info.width)}")
        res = detect_manholes(frame, info, T, algorithm=self.algorithm, undistorter=und)
        return m.Detections(
            header=m.Header(img.header.stamp_ns, img.header.frame_id, img.header.seq),
            algorithm=f"{self.algorithm} (re-run)",
            candidates=tuple(res.candidates),
            manholes=tuple(res.manholes),
            K_undistorted=tuple(float(x) for x in np.asarray(res.K_undistorted, dtype=float).ravel()),
            processing_ms=float(sum(res.timings_ms.values())) if res.timings_ms else 0.0,
            reason=res.reason,
        )

    def _plan(self, depth: np.ndarray, img: m.Image, info: m.CameraInfo, T: np.ndarray, pose: Any) -> m.DescentPlan:
        from onboard.descent.planner import plan_descent

        res = plan_descent(depth, info, T, stamp_ns=img.header.stamp_ns)
        return res.to_message(m.Header(img.header.stamp_ns, "map", img.header.seq), pose.T_map_base[:3, 3])


def _best_center(d: m.Detections) -> tuple[float, float] | None:
    if not d.manholes:
        return None
    best = max(d.manholes, key=lambda mh: mh.confidence)
    return float(best.center_px[0]), float(best.center_px[1])


def rerun_log(path: str | os.PathLike, which: str, *, algorithm: str = "aamed", keep_messages: bool = False) -> RerunSummary:
    """Re-run ``which`` (``"detection"`` or ``"descent"``) on every frame of a log, headless.

    Parameters
    ----------
    path : str or os.PathLike
        The MCAP mission log.
    which : {"detection", "descent"}
    algorithm : str
        Ellipse detector for detection (``"aamed"`` or ``"contour"``).
    keep_messages : bool
        Keep the new messages (``(key, message)``) in ``RerunSummary.new_messages``.

    Returns
    -------
    RerunSummary
    """
    from groundstation.logs.index import LogIndex

    rr = Rerunner(which, algorithm=algorithm)
    result_type = m.Detections if which == "detection" else m.DescentPlan
    old: dict[tuple[str, int], Any] = {}
    new: dict[tuple[str, int], Any] = {}
    kept = []
    drones = set()
    with LogIndex(path) as idx:
        # Camera infos rarely change: give the first of each to the re-run up front, so frames logged
        # just before their camera's first info (same stamp, other order) are not lost.
        for cid, ch in idx.channels.items():
            pos = idx.channel_positions(cid)
            if ch.type_name == "CameraInfo" and len(pos):
                _ch, _t, data = idx.read(int(pos[0]))
                try:
                    rr.observe(ch.topic, m.decode(data))
                except DecodeError:
                    pass
        for i in range(len(idx)):
            ch, _t, data = idx.read(i)
            try:
                msg = m.decode(data)
            except DecodeError:
                continue
            if isinstance(msg, result_type):
                try:
                    old[(m.drone_id_of(ch.topic), msg.header.stamp_ns)] = msg
                except ValueError:
                    pass
                continue
            job, _mirror = rr.observe(ch.topic, msg)
            if job is None:
                continue
            drone = m.drone_id_of(job[0])
            drones.add(drone)
            for k, out in rr.process(job):
                new[(drone, out.header.stamp_ns)] = out
                if keep_messages:
                    kept.append((k, out))
    found = (lambda d: bool(d.manholes)) if which == "detection" else (lambda p: bool(p.ok))
    both = only_old = only_new = 0
    diffs = []
    for k, n_msg in new.items():
        o_msg = old.get(k)
        fo, fn = (o_msg is not None and found(o_msg)), found(n_msg)
        both += fo and fn
        only_old += fo and not fn
        only_new += fn and not fo
        if fo and fn:
            if which == "detection":
                a, b = _best_center(o_msg), _best_center(n_msg)
                diffs.append(math.hypot(a[0] - b[0], a[1] - b[1]))
            elif o_msg.waypoints_m and n_msg.waypoints_m:
                a, b = o_msg.waypoints_m[0], n_msg.waypoints_m[0]
                diffs.append(math.hypot(a[0] - b[0], a[1] - b[1]))
    mean = float(np.mean(diffs)) if diffs else math.nan
    mx = float(np.max(diffs)) if diffs else math.nan
    extra = {"center_diff_px_mean": mean, "center_diff_px_max": mx} if which == "detection" else {
        "waypoint_diff_m_mean": mean, "waypoint_diff_m_max": mx}
    reason = "" if rr.frames else (
        "no frame could be re-run: the log lacks frames, camera info or vehicle poses" if not rr.skipped
        else f"{rr.skipped} frames skipped: no camera info or no vehicle pose near their stamps")
    return RerunSummary(
        which=which, frames=rr.frames, old_results=len(old), new_results=len(new),
        old_found=sum(found(v) for v in old.values()), new_found=sum(found(v) for v in new.values()),
        both_found=both, only_old=only_old, only_new=only_new, skipped=rr.skipped, errors=rr.errors,
        drone_ids=tuple(sorted(drones)), new_messages=tuple(kept), reason=reason, **extra,
    )


class RerunFeeder:
    """Live re-run during a replay: watches what the replay delivers, mirrors the frames under
    ``<id>-rerun`` at once and runs the algorithm on a worker thread (newest frame wins), injecting
    the new results into the same :class:`~groundstation.logs.replay.ReplayLink`."""

    def __init__(self, link: Any, which: str, *, algorithm: str = "aamed") -> None:
        self.link = link
        self.rerunner = Rerunner(which, algorithm=algorithm)
        self._jobs: queue.Queue = queue.Queue(maxsize=1)
        self._stop = threading.Event()
        self._alive: set[str] = set()
        self.published = 0
        self._handle = link.subscribe(f"{m.ROOT}/**", self._on_message)
        self._thread = threading.Thread(target=self._work, name=f"rerun-{which}", daemon=True)
        self._thread.start()

    def _on_message(self, key: str, msg: Any) -> None:
        job, mirror = self.rerunner.observe(key, msg)
        for k, out in mirror:
            d = m.drone_id_of(k)
            if d not in self._alive:
                self._alive.add(d)
                self.link.set_alive(d, True)
            self.link.inject(k, out)
        if job is not None:
            try:
                self._jobs.get_nowait()  # drop the older frame: the newest wins
            except queue.Empty:
                pass
            try:
                self._jobs.put_nowait(job)
            except queue.Full:
                pass

    def _work(self) -> None:
        while not self._stop.is_set():
            try:
                job = self._jobs.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                for k, out in self.rerunner.process(job):
                    self.link.inject(k, out)
                    self.published += 1
            except Exception:
                log.exception("re-run of a frame failed")

    def close(self) -> None:
        self._stop.set()
        self._handle.close()
        self._thread.join(timeout=2.0)
