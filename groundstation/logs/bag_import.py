"""Convert a ROS 1 bag (field recordings of real flights) into this project's MCAP mission log.

Read with ``rosbags`` (``AnyReader``, no ROS needed). Topics are found by type, each overridable:

* tracking camera: ``sensor_msgs/Image`` ``mono8``/``8UC1`` (``rgb8``/``bgr8`` become grey) or
  ``sensor_msgs/CompressedImage`` (JPEG kept as it is, PNG decoded to mono8);
* depth camera: ``sensor_msgs/Image`` ``16UC1`` (mm) or ``32FC1`` (m) → ``16UC1`` mm;
* camera info: ``sensor_msgs/CameraInfo`` beside each image topic (same namespace). ROS 1 names
  ``K, D, R, P`` (ROS 2's lower case also read); distortion ``equidistant``/``fisheye`` → the
  contract's equidistant model, ``plumb_bob`` → pinhole (the contract has no radial-tangential model:
  non-zero coefficients are dropped with a warning). The bag has no camera mounting: the tracking
  camera is taken as front-mounted 45° down and the depth camera as looking straight down;
* vehicle pose: ``nav_msgs/Odometry``, else ``geometry_msgs/PoseStamped`` (ENU / FLU by ROS REP 103,
  as this project's ``map``/``base_link``) → :class:`~sewerdrone.messages.VehicleState`.

Stamps are the messages' header stamps (the bag's receive time when a header stamp is zero).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from sewerdrone import messages as m
from sewerdrone.messages import Keys

from groundstation.logs.writer import LogWriter

log = logging.getLogger(__name__)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
INFO = "sensor_msgs/msg/CameraInfo"
ODOM = "nav_msgs/msg/Odometry"
POSE = "geometry_msgs/msg/PoseStamped"
MONO_ENCODINGS = ("mono8", "8UC1")
COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
INFO_PERIOD_NS = 1_000_000_000  # camera info is written at most once a second (it rarely changes)


class BagImportError(ValueError):
    """The bag cannot be converted (unreadable, or a named topic is missing or of the wrong type)."""


@dataclass(frozen=True)
class TopicChoice:
    """Which bag topic feeds which stream ("" = none)."""

    tracking: str = ""
    tracking_info: str = ""
    depth: str = ""
    depth_info: str = ""
    pose: str = ""


@dataclass(frozen=True)
class ImportResult:
    """What :func:`import_bag` wrote; falsy (``ok`` False) with ``reason`` when nothing."""

    ok: bool
    reason: str
    output: str
    topics: TopicChoice
    counts: dict = field(default_factory=dict)
    skipped: int = 0
    start_ns: int = 0
    end_ns: int = 0
    warnings: tuple[str, ...] = ()

    def __bool__(self) -> bool:
        return self.ok


def _stamp(header: Any, fallback_ns: int) -> int:
    st = getattr(header, "stamp", None)
    if st is None:
        return int(fallback_ns)
    t = int(st.sec) * 1_000_000_000 + int(getattr(st, "nanosec", getattr(st, "nsec", 0)))
    return t if t > 0 else int(fallback_ns)


def _field(msg: Any, upper: str) -> Any:
    """ROS 1 ``K``/``D``/``R``/``P`` or ROS 2 ``k``/``d``/``r``/``p``."""
    v = getattr(msg, upper, None)
    return getattr(msg, upper.lower(), None) if v is None else v


def _namespace(topic: str) -> str:
    return topic.rsplit("/", 1)[0]


def _pick_info(image_topic: str, infos: list[str]) -> str:
    if not image_topic:
        return ""
    ns = _namespace(image_topic)
    same = [t for t in infos if _namespace(t) == ns]
    if same:
        return same[0]
    # e.g. /cam/image_raw/compressed ↔ /cam/camera_info
    parent = [t for t in infos if ns.startswith(_namespace(t) + "/")]
    return parent[0] if parent else ""


def detect_topics(path: str | os.PathLike, overrides: TopicChoice | None = None) -> TopicChoice:
    """Choose the topics of a bag by type (first match in name order), with ``overrides`` winning.

    Raises
    ------
    BagImportError
        When the bag cannot be read or an override names a topic the bag lacks.
    """
    from rosbags.highlevel import AnyReader

    ov = overrides or TopicChoice()
    try:
        reader = AnyReader([Path(path)])
        reader.open()
    except Exception as exc:
        raise BagImportError(f"cannot read the bag {path}: {exc}") from exc
    try:
        by_topic = {c.topic: c for c in reader.connections}
        for name, topic in vars(ov).items():
            if topic and topic not in by_topic:
                raise BagImportError(f"{name} topic {topic!r} is not in the bag (topics: {sorted(by_topic)})")
        tracking, depth = [], []
        for topic in sorted(by_topic):
            c = by_topic[topic]
            if c.msgtype == COMPRESSED:
                tracking.append(topic)
            elif c.msgtype == IMAGE:
                enc = ""
                for conn, _t, raw in reader.messages(connections=[c]):
                    enc = reader.deserialize(raw, conn.msgtype).encoding
                    break
                if enc in MONO_ENCODINGS or enc in COLOR_ENCODINGS:
                    tracking.insert(0, topic)  # raw frames before compressed copies
                elif enc in DEPTH_ENCODINGS:
                    depth.append(topic)
        infos = sorted(t for t, c in by_topic.items() if c.msgtype == INFO)
        poses = sorted(t for t, c in by_topic.items() if c.msgtype == ODOM) + sorted(
            t for t, c in by_topic.items() if c.msgtype == POSE
        )
        tr = ov.tracking or (tracking[0] if tracking else "")
        de = ov.depth or (depth[0] if depth else "")
        return TopicChoice(
            tracking=tr,
            tracking_info=ov.tracking_info or _pick_info(tr, infos),
            depth=de,
            depth_info=ov.depth_info or _pick_info(de, infos),
            pose=ov.pose or (poses[0] if poses else ""),
        )
    finally:
        reader.close()


def _image_array(msg: Any) -> np.ndarray:
    """(H, W) array of a sensor_msgs/Image: uint8 for mono/colour (colour made grey), uint16 mm or
    float32 m for depth."""
    h, w, step, enc = int(msg.height), int(msg.width), int(msg.step), str(msg.encoding)
    data = np.asarray(msg.data, dtype=np.uint8)
    if h <= 0 or w <= 0 or step <= 0 or data.size < h * step:
        raise ValueError(f"image {w}×{h} (step {step}) has {data.size} bytes")
    rows = data[: h * step].reshape(h, step)
    if enc in MONO_ENCODINGS:
        return np.ascontiguousarray(rows[:, :w])
    if enc in COLOR_ENCODINGS:
        import cv2

        ch = 4 if enc.endswith("a8") else 3
        px = np.ascontiguousarray(rows[:, : w * ch]).reshape(h, w, ch)
        code = {"rgb8": cv2.COLOR_RGB2GRAY, "bgr8": cv2.COLOR_BGR2GRAY, "rgba8": cv2.COLOR_RGBA2GRAY, "bgra8": cv2.COLOR_BGRA2GRAY}[enc]
        return cv2.cvtColor(px, code)
    big = bool(getattr(msg, "is_bigendian", 0))
    if enc in ("16UC1", "mono16"):
        return np.ascontiguousarray(rows[:, : w * 2]).view(">u2" if big else "<u2").reshape(h, w).astype(np.uint16)
    if enc == "32FC1":
        return np.ascontiguousarray(rows[:, : w * 4]).view(">f4" if big else "<f4").reshape(h, w).astype(np.float32)
    raise ValueError(f"unsupported image encoding {enc!r}")


def _camera_info(msg: Any, camera: str, stamp: int, rate_hz: float, warnings: list[str]) -> m.CameraInfo:
    from sewerdrone.geometry import camera_mount_transform

    K = tuple(float(x) for x in _field(msg, "K"))
    D = [float(x) for x in _field(msg, "D")]
    model = str(msg.distortion_model).lower()
    if model in ("equidistant", "fisheye", "kannala_brandt"):
        dist, coeffs = m.DistortionModel.EQUIDISTANT, tuple((D + [0.0] * 4)[:4])
    else:
        if any(abs(x) > 1e-12 for x in D):
            w = f"{camera}: {model or 'unknown'} distortion {D} is not in the contract; treated as pinhole"
            if w not in warnings:
                warnings.append(w)
                log.warning(w)
        dist, coeffs = m.DistortionModel.NONE, ()
    if camera == "tracking":
        T = camera_mount_transform((0.1, 0.0, 0.0), math.radians(45.0))
        depth_range = (0.0, 0.0)
    else:  # looking straight down: optical x = −y_base (right), y = −x_base (back), z = −z_base (down)
        T = np.array([[0, -1, 0, 0], [-1, 0, 0, 0], [0, 0, -1, -0.05], [0, 0, 0, 1]], dtype=float)
        depth_range = (0.5, 4.0)
    return m.CameraInfo(
        m.Header(stamp, str(msg.header.frame_id)), camera, int(msg.width), int(msg.height), K, coeffs, dist,
        tuple(float(x) for x in np.asarray(T).ravel()), rate_hz=rate_hz,
        depth_min_m=depth_range[0], depth_max_m=depth_range[1],
    )


def _quat_rotate(wxyz: tuple, v: np.ndarray) -> np.ndarray:
    from sewerdrone.geometry import quat_wxyz_to_matrix

    return quat_wxyz_to_matrix(np.asarray(wxyz, dtype=float)) @ v


def import_bag(
    path: str | os.PathLike,
    output: str | os.PathLike,
    *,
    topics: TopicChoice | None = None,
    drone_id: str = "bag",
    progress: Callable[[float], None] | None = None,
    foxglove: bool = True,
) -> ImportResult:
    """Convert a ROS 1 bag into an MCAP mission log.

    Parameters
    ----------
    path : str or os.PathLike
        The ``.bag`` file.
    output : str or os.PathLike
        The MCAP file to write.
    topics : TopicChoice, optional
        Overrides of the auto-detected topics (see :func:`detect_topics`).
    drone_id : str
        The drone id of the keys written (``sewerdrone/<drone_id>/...``).
    progress : callable, optional
        ``progress(fraction)`` every few hundred messages.
    foxglove : bool
        Also write the Foxglove views.

    Returns
    -------
    ImportResult
        Falsy with a reason when the bag has none of the streams.

    Raises
    ------
    BagImportError
        When the bag cannot be read or an override names a missing topic.
    ValueError
        When ``drone_id`` is not a plain name.
    """
    from rosbags.highlevel import AnyReader

    m.key(drone_id, "x")  # ValueError naming drone_id when it is not a plain name
    choice = detect_topics(path, topics)
    out = os.fspath(output)
    wanted = {t for t in vars(choice).values() if t}
    if not (choice.tracking or choice.depth or choice.pose):
        return ImportResult(False, "no camera image, depth image or pose topic in the bag", out, choice)
    counts: dict[str, int] = {}
    warnings: list[str] = []
    skipped = 0
    last_info: dict[str, int] = {}
    t_lo = t_hi = 0
    with AnyReader([Path(path)]) as reader:
        conns = [c for c in reader.connections if c.topic in wanted]
        b0, b1 = reader.start_time, reader.end_time
        rates = {}
        for c in conns:
            dur = max(b1 - b0, 1) / 1e9
            rates[c.topic] = round(c.msgcount / dur, 2) if c.msgcount > 1 else 0.0
        with LogWriter(out, foxglove=foxglove, metadata={"source": os.path.basename(os.fspath(path)), "drone_id": drone_id}) as w:
            for i, (conn, t_bag, raw) in enumerate(reader.messages(connections=conns)):
                if progress is not None and i % 200 == 0:
                    progress(min(max((t_bag - b0) / max(b1 - b0, 1), 0.0), 1.0))
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                    produced = _convert(conn.topic, conn.msgtype, msg, t_bag, choice, drone_id, rates, last_info, warnings)
                except (ValueError, TypeError, AttributeError, IndexError) as exc:
                    skipped += 1
                    log.debug("skipped a message on %s: %s", conn.topic, exc)
                    continue
                for key, out_msg in produced:
                    t = w.write(key, m.encode(out_msg), receive_ns=t_bag, msg=out_msg)
                    suffix = key.split("/", 2)[2]
                    counts[suffix] = counts.get(suffix, 0) + 1
                    t_lo = t if t_lo == 0 else min(t_lo, t)
                    t_hi = max(t_hi, t)
    if progress is not None:
        progress(1.0)
    if not counts:
        return ImportResult(False, f"no message could be converted ({skipped} skipped)", out, choice, counts, skipped)
    return ImportResult(True, "", out, choice, counts, skipped, t_lo, t_hi, tuple(warnings))


def _convert(topic, msgtype, msg, t_bag, choice: TopicChoice, drone: str, rates, last_info, warnings) -> list[tuple[str, Any]]:
    out = []
    if topic in (choice.tracking_info, choice.depth_info) and msgtype == INFO:
        stamp = _stamp(msg.header, t_bag)
        if stamp - last_info.get(topic, -INFO_PERIOD_NS) >= INFO_PERIOD_NS:
            last_info[topic] = stamp
            tracking = topic == choice.tracking_info
            img_topic = choice.tracking if tracking else choice.depth
            info = _camera_info(msg, "tracking" if tracking else "tof", stamp, rates.get(img_topic, 0.0), warnings)
            out.append((m.key(drone, Keys.TRACKING_INFO if tracking else Keys.TOF_INFO), info))
    if topic == choice.tracking:
        stamp = _stamp(msg.header, t_bag)
        frame_id = str(msg.header.frame_id)
        if msgtype == COMPRESSED:
            import cv2

            data = bytes(np.asarray(msg.data, dtype=np.uint8))
            fmt = str(msg.format).lower()
            arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
            if arr is None:
                raise ValueError(f"compressed frame ({fmt}) does not decode")
            if "jpeg" in fmt or "jpg" in fmt:
                img = m.Image(m.Header(stamp, frame_id), "tracking", arr.shape[1], arr.shape[0], m.ImageEncoding.JPEG, data)
            else:
                img = m.image_from_array(arr, stamp_ns=stamp, camera="tracking", frame_id=frame_id)
        else:
            arr = _image_array(msg)
            if arr.dtype != np.uint8:
                raise ValueError(f"tracking image must be 8-bit, got {msg.encoding}")
            img = m.image_from_array(arr, stamp_ns=stamp, camera="tracking", frame_id=frame_id)
        out.append((m.key(drone, Keys.TRACKING_IMAGE), img))
    elif topic == choice.depth and msgtype == IMAGE:
        stamp = _stamp(msg.header, t_bag)
        arr = _image_array(msg)
        if arr.dtype == np.uint8:
            raise ValueError(f"depth image must be 16UC1 or 32FC1, got {msg.encoding}")
        out.append((m.key(drone, Keys.TOF_DEPTH), m.image_from_array(arr, stamp_ns=stamp, camera="tof", frame_id=str(msg.header.frame_id))))
    elif topic == choice.pose and msgtype in (ODOM, POSE):
        stamp = _stamp(msg.header, t_bag)
        pose = msg.pose.pose if msgtype == ODOM else msg.pose
        p, q = pose.position, pose.orientation
        wxyz = (float(q.w), float(q.x), float(q.y), float(q.z))
        n = math.sqrt(sum(c * c for c in wxyz))
        if not n > 0:
            raise ValueError("pose has a zero quaternion")
        wxyz = tuple(c / n for c in wxyz)
        vel = (0.0, 0.0, 0.0)
        if msgtype == ODOM:  # twist is in the child (body) frame: rotate into map
            lin = msg.twist.twist.linear
            vel = tuple(float(v) for v in _quat_rotate(wxyz, np.array([lin.x, lin.y, lin.z], dtype=float)))
        out.append((m.key(drone, Keys.VEHICLE_STATE), m.VehicleState(
            m.Header(stamp, "map"), (float(p.x), float(p.y), float(p.z)), vel, wxyz,
            True, "BAG", False, True, 0.0, 0.0, status_text=f"imported from {topic}",
        )))
    return out
