"""The message contract: every message that crosses Zenoh, its codec, its schema version and its keys.

Nothing else in the project defines a wire format: onboard, ground station, simulator, recorder and
replay all import this module.

Conventions (docs/conventions.md): positions are in ``map`` (ENU, metres) unless the name says
otherwise; quaternions are ``wxyz``; pixels are ``(u, v)`` = (column, row); stamps are capture times in
integer nanoseconds since the Unix epoch (``stamp_ns``); transforms are 16 floats, row-major.

Wire format (one codec for every message)::

    b"SDRN" | schema version (u16 LE) | type-name length (u16 LE) | JSON length (u32 LE)
            | type name (UTF-8) | JSON body (UTF-8) | binary blobs

``bytes`` fields (image pixels, JPEG) are not in the JSON: the JSON holds ``{"$blob": [offset,
length]}`` into the blob section, so images travel as raw bytes, never as JSON lists. Decoding checks
the magic, the version, the type and every field's type, and raises :class:`DecodeError` naming what
is wrong.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import struct
import types
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar, Union

import numpy as np

from sewerdrone.errors import DecodeError

SCHEMA_VERSION = 1
MAGIC = b"SDRN"
MAX_PAYLOAD_BYTES = 32 * 1024 * 1024
_PREFIX = struct.Struct("<4sHHI")

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


# ---------------------------------------------------------------------------------------------
# Key expressions: sewerdrone/<drone_id>/...
# ---------------------------------------------------------------------------------------------


class Keys:
    """Key expressions, relative to ``sewerdrone/<drone_id>/``; build full keys with :func:`key`."""

    TRACKING_IMAGE = "camera/tracking/image"
    TRACKING_INFO = "camera/tracking/info"
    TOF_DEPTH = "camera/tof/depth"
    TOF_INFO = "camera/tof/info"
    TOF_TOP_DEPTH = "camera/tof_top/depth"  # the top ToF camera (looking up; guides the climb)
    TOF_TOP_INFO = "camera/tof_top/info"
    # liveliness tokens ``camera/<camera>/standby/<holder>``: the mission holds one while its state does not
    # need that camera's full rate (on the ground, over the street for the ToF, in the shaft for the
    # tracking camera); the camera then runs at its standby rate (see sim.runner); no token: full rate
    TRACKING_STANDBY = "camera/tracking/standby"
    TOF_STANDBY = "camera/tof/standby"
    # liveliness tokens ``camera/tof_top/wanted/<consumer>``: a node that needs the top ToF camera holds
    # one; the camera runs only while one is alive (a recorder's catch-all subscription does not start it)
    TOF_TOP_WANTED = "camera/tof_top/wanted"
    DETECTIONS = "detections"
    VEHICLE_STATE = "vehicle/state"
    DESCENT_PLAN = "descent/plan"
    SHAFT_ESTIMATE = "descent/shaft"
    ASCENT_PLAN = "ascent/plan"  # DescentPlan from the top ToF camera (the climb's free centre above)
    MISSION_STATE = "mission/state"
    HEALTH = "health"  # + "/<node>"
    LOG = "log"
    TARGET = "target"  # queryable: TargetRequest → TargetReply
    COMMAND = "command"  # queryable: Command → CommandAck
    SIM_TRUTH = "sim/truth"
    ODOMETRY = "vio/odometry"  # the tracking camera's visual odometry (VisualOdometry)
    # What the ground station asked and what the drone answered (request/reply never reaches a
    # subscriber, so the ground station's recorder writes them under these keys).
    OPERATOR_COMMAND = "operator/command"
    OPERATOR_COMMAND_ACK = "operator/command_ack"
    OPERATOR_TARGET = "operator/target"
    OPERATOR_TARGET_REPLY = "operator/target_reply"
    ALIVE = "alive"  # liveliness token, + "/<node>"


ROOT = "sewerdrone"


def key(drone_id: str, suffix: str) -> str:
    """Full key expression ``sewerdrone/<drone_id>/<suffix>``; ``drone_id`` must be a plain name."""
    if not drone_id or any(c in drone_id for c in "/*$?#@ "):
        raise ValueError(f"drone_id must be a non-empty name without '/', '*', '$', '?', '#', '@' or spaces, got {drone_id!r}")
    return f"{ROOT}/{drone_id}/{suffix}"


def drone_id_of(key_expr: str) -> str:
    """The drone id in a key ``sewerdrone/<drone_id>/...``; ValueError when it is not one."""
    parts = str(key_expr).split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise ValueError(f"not a sewerdrone key: {key_expr!r}")
    return parts[1]


# ---------------------------------------------------------------------------------------------
# Enumerations
# ---------------------------------------------------------------------------------------------


class ImageEncoding(str, enum.Enum):
    """Pixel encodings: raw mono8, raw depth in millimetres (uint16 LE, 0 = invalid), or JPEG."""

    MONO8 = "mono8"
    DEPTH_MM_U16 = "16UC1"
    JPEG = "jpeg"


class DistortionModel(str, enum.Enum):
    NONE = "none"
    EQUIDISTANT = "equidistant"  # OpenCV cv2.fisheye, D = (k1, k2, k3, k4)


class MissionStateName(str, enum.Enum):
    IDLE = "IDLE"
    ARMING = "ARMING"
    TAKEOFF = "TAKEOFF"
    SEARCH = "SEARCH"
    AWAIT_TARGET = "AWAIT_TARGET"
    APPROACH = "APPROACH"
    ALIGN = "ALIGN"
    DESCEND = "DESCEND"
    AT_BOTTOM = "AT_BOTTOM"
    ASCEND = "ASCEND"
    RETURN = "RETURN"
    LAND = "LAND"
    HOLD = "HOLD"
    ABORT = "ABORT"
    LANDED = "LANDED"
    FAILSAFE = "FAILSAFE"


class CommandName(str, enum.Enum):
    TAKEOFF = "takeoff"
    START_DESCENT = "start_descent"
    HOLD = "hold"
    RESUME = "resume"
    ABORT = "abort"
    LAND = "land"


class LogLevel(str, enum.Enum):
    DEBUG = "debug"
    INFO = "info"
    WARNING = "warning"
    ERROR = "error"


# ---------------------------------------------------------------------------------------------
# Messages
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Header:
    """Capture time (ns since the Unix epoch) and the frame the data refers to."""

    stamp_ns: int
    frame_id: str = ""
    seq: int = 0


@dataclass(frozen=True)
class CameraInfo:
    """Intrinsics and mounting of one camera; every image refers to its optical frame.

    ``K`` is the 3×3 camera matrix row-major, ``D`` the distortion coefficients of ``distortion_model``,
    ``T_base_optical`` the 4×4 pose of the optical frame in ``base_link`` (FLU), row-major.
    ``depth_min_m``/``depth_max_m`` give a depth camera's valid range (0 for other cameras).
    """

    TYPE: ClassVar[str] = "CameraInfo"
    header: Header
    camera: str
    width: int
    height: int
    K: tuple[float, ...]
    D: tuple[float, ...]
    distortion_model: DistortionModel
    T_base_optical: tuple[float, ...]
    rate_hz: float = 0.0
    depth_min_m: float = 0.0
    depth_max_m: float = 0.0

    def K_matrix(self) -> np.ndarray:
        """``K`` as a (3, 3) array."""
        return np.asarray(self.K, dtype=float).reshape(3, 3)

    def D_array(self) -> np.ndarray | None:
        """Fisheye coefficients (4,), or None for a pinhole camera."""
        if self.distortion_model == DistortionModel.NONE or not self.D:
            return None
        return np.asarray(self.D, dtype=float)

    def T_base_optical_matrix(self) -> np.ndarray:
        """``T_base_optical`` as a (4, 4) array."""
        return np.asarray(self.T_base_optical, dtype=float).reshape(4, 4)

    def __post_init__(self) -> None:
        _check_len("K", self.K, 9)
        _check_len("T_base_optical", self.T_base_optical, 16)
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"width and height must be positive, got {self.width}×{self.height}")


@dataclass(frozen=True)
class Image:
    """One camera frame as bytes: ``mono8`` (H·W bytes), ``16UC1`` depth in mm (H·W·2 bytes LE,
    0 = invalid) or ``jpeg``. Use :func:`image_from_array` / :func:`image_to_array`."""

    TYPE: ClassVar[str] = "Image"
    header: Header
    camera: str
    width: int
    height: int
    encoding: ImageEncoding
    data: bytes


@dataclass(frozen=True)
class Ellipse:
    """An ellipse in pixels: centre (x right, y down), semi-axes ``a_px ≥ b_px``, ``angle_rad`` of the
    major axis from +x towards +y, and the detector's score in [0, 1]."""

    cx_px: float
    cy_px: float
    a_px: float
    b_px: float
    angle_rad: float
    score: float = 0.0


@dataclass(frozen=True)
class Manhole:
    """A manhole: the ellipse it was seen as, its circle's centre in ``map`` and in the image.

    ``track_id`` is stable across frames (0 = not yet tracked); ``confirmed`` once seen consistently.
    ``center_px`` is the image of the true circle centre (not the ellipse centre).
    """

    track_id: int
    ellipse: Ellipse
    center_map_m: Vec3
    center_px: tuple[float, float]
    diameter_m: float
    confidence: float
    confirmed: bool = False
    hits: int = 0


@dataclass(frozen=True)
class Detections:
    """What the detector found in one tracking frame (``header.stamp_ns`` = that frame's stamp).

    Ellipses are in the undistorted image of ``K_undistorted`` (3×3 row-major), which the UI shows.
    """

    TYPE: ClassVar[str] = "Detections"
    header: Header
    algorithm: str
    candidates: tuple[Ellipse, ...]
    manholes: tuple[Manhole, ...]
    K_undistorted: tuple[float, ...] = ()
    processing_ms: float = 0.0
    selected_track_id: int = 0
    reason: str = ""


@dataclass(frozen=True)
class VehicleState:
    """The autopilot's view of the vehicle, converted to ``map`` (ENU) by the MAVLink bridge."""

    TYPE: ClassVar[str] = "VehicleState"
    header: Header
    position_m: Vec3
    velocity_m_s: Vec3
    orientation_wxyz: Quat
    armed: bool
    mode: str
    landed: bool
    connected: bool
    heartbeat_age_s: float
    battery_pct: float
    battery_v: float = 0.0
    status_text: str = ""


@dataclass(frozen=True)
class IntervalCenter:
    """One depth interval of a descent plan (thesis §4.3): its depth range below the ToF camera, the
    free-area centre in pixels and in ``map`` (when accepted), its clearance, and why not when rejected."""

    depth_lo_m: float
    depth_hi_m: float
    center_px: tuple[float, float]
    clearance_px: float
    clearance_m: float
    accepted: bool
    reason: str
    point_m: Vec3 | None = None
    free_fraction: float = 0.0  # fraction of the image free in the accumulated, dilated mask


@dataclass(frozen=True)
class DescentPlan:
    """A descent path planned from one depth frame; ``ok`` False means hold, with ``reason``."""

    TYPE: ClassVar[str] = "DescentPlan"
    header: Header
    ok: bool
    reason: str
    waypoints_m: tuple[Vec3, ...]
    intervals: tuple[IntervalCenter, ...]
    drone_position_m: Vec3
    invalid_fraction: float
    floor_distance_m: float | None = None
    processing_ms: float = 0.0
    at_bottom: bool = False  # within the set height above the floor: hover (AT_BOTTOM)


@dataclass(frozen=True)
class ShaftEstimate:
    """The shaft's axis relative to the drone, fitted to the wall seen by the ToF camera.

    ``offset_m`` is the axis position minus the drone's position in ``map`` x, y (what to fly to be on
    the axis); ``ladder_bearing_rad`` is the ladder's direction from the axis in ``map`` (None if unseen) and
    ``ladder_inset_m`` how far it reaches in from the wall (None if unseen or unmeasured; logs written before
    it existed decode with None): the free area's centre is the axis moved half the inset away from it.
    """

    TYPE: ClassVar[str] = "ShaftEstimate"
    header: Header
    ok: bool
    reason: str
    axis_xy_m: tuple[float, float]
    offset_m: tuple[float, float]
    radius_m: float
    inlier_fraction: float
    ladder_bearing_rad: float | None = None
    ladder_inset_m: float | None = None


@dataclass(frozen=True)
class MissionState:
    """The onboard mission state machine's state, published at every transition and at 2 Hz."""

    TYPE: ClassVar[str] = "MissionState"
    header: Header
    state: MissionStateName
    previous: MissionStateName
    reason: str
    target_m: Vec3 | None = None
    target_track_id: int = 0


@dataclass(frozen=True)
class StreamStat:
    """Rate and latency of one stream as a node sees it."""

    name: str
    rate_hz: float
    latency_ms: float
    dropped: int = 0


@dataclass(frozen=True)
class Health:
    """A node's health: ok, a detail line, and its streams."""

    TYPE: ClassVar[str] = "Health"
    header: Header
    node: str
    ok: bool
    detail: str
    streams: tuple[StreamStat, ...] = ()
    decode_errors: int = 0


@dataclass(frozen=True)
class TargetRequest:
    """The operator asks to inspect a manhole: by ``track_id`` (> 0) or by a clicked pixel in the
    undistorted tracking image of frame ``image_stamp_ns``."""

    TYPE: ClassVar[str] = "TargetRequest"
    request_id: str
    operator: str
    track_id: int = 0
    pixel_uv: tuple[float, float] | None = None
    image_stamp_ns: int = 0


@dataclass(frozen=True)
class TargetReply:
    """Accepted (with the goal in ``map``) or rejected with a reason."""

    TYPE: ClassVar[str] = "TargetReply"
    request_id: str
    accepted: bool
    reason: str
    track_id: int = 0
    goal_m: Vec3 | None = None


@dataclass(frozen=True)
class Command:
    """An operator command for one drone."""

    TYPE: ClassVar[str] = "Command"
    request_id: str
    operator: str
    command: CommandName


@dataclass(frozen=True)
class CommandAck:
    """The drone's answer to a :class:`Command`: accepted, or rejected with a reason."""

    TYPE: ClassVar[str] = "CommandAck"
    request_id: str
    command: CommandName
    accepted: bool
    reason: str
    state: MissionStateName


@dataclass(frozen=True)
class LogEvent:
    """A notable event (transition, fault, operator action) for the operator and the mission log."""

    TYPE: ClassVar[str] = "LogEvent"
    header: Header
    level: LogLevel
    node: str
    event: str
    message: str


@dataclass(frozen=True)
class SimTruth:
    """The simulator's ground truth (never used onboard): true pose and contacts so far."""

    TYPE: ClassVar[str] = "SimTruth"
    header: Header
    position_m: Vec3
    orientation_wxyz: Quat
    velocity_m_s: Vec3
    collisions: int
    last_collision: str = ""
    sim_time_s: float = 0.0


@dataclass(frozen=True)
class VisualOdometry:
    """The tracking camera's visual-inertial odometry, as a VIO publishes it (ModalAI's qVIO, a ROS
    ``nav_msgs/Odometry``): the pose of ``base_link`` in the VIO's own ``odom`` frame (ENU, z up; origin
    where the VIO started: the take-off point, so it coincides with ``map`` until it drifts), FLU body.

    ``velocity_m_s`` is in ``odom``; ``angular_velocity_rad_s`` in the body (FLU). Variances are the
    diagonal of the pose / velocity covariance (m², m²/s², rad²). ``reset_counter`` grows whenever the
    pose jumps (a VIO re-initialisation, or a correction applied on purpose): consumers re-anchor
    instead of treating the jump as motion. ``quality_pct`` 0–100 (0: lost).
    """

    TYPE: ClassVar[str] = "VisualOdometry"
    header: Header
    position_m: Vec3
    orientation_wxyz: Quat
    velocity_m_s: Vec3
    angular_velocity_rad_s: Vec3
    position_variance_m2: Vec3
    velocity_variance_m2_s2: Vec3
    yaw_variance_rad2: float
    reset_counter: int = 0
    quality_pct: int = 100


#: Every top-level message type by its wire name.
MESSAGE_TYPES: dict[str, type] = {
    cls.TYPE: cls
    for cls in (
        CameraInfo,
        Image,
        Detections,
        VehicleState,
        DescentPlan,
        ShaftEstimate,
        MissionState,
        Health,
        TargetRequest,
        TargetReply,
        Command,
        CommandAck,
        LogEvent,
        SimTruth,
        VisualOdometry,
    )
}

Message = Union[
    CameraInfo,
    Image,
    Detections,
    VehicleState,
    DescentPlan,
    ShaftEstimate,
    MissionState,
    Health,
    TargetRequest,
    TargetReply,
    Command,
    CommandAck,
    LogEvent,
    SimTruth,
]


def _check_len(name: str, value: tuple, n: int) -> None:
    if len(value) != n:
        raise ValueError(f"{name} must have {n} elements, got {len(value)}")


# ---------------------------------------------------------------------------------------------
# Codec
# ---------------------------------------------------------------------------------------------


#: types ``to_json`` passes through as they are (exact types: an enum member or a numpy scalar is not one)
_PLAIN = frozenset((str, int, float, bool, type(None)))
#: a dataclass's field names in order, per class (``dataclasses.fields`` once, not per value)
_FIELD_NAMES: dict[type, tuple[str, ...]] = {}
#: what ``json.dumps(obj, separators=(",", ":"))`` builds on every call
_JSON_ENCODER = json.JSONEncoder(separators=(",", ":"))


def encode(msg: Any) -> bytes:
    """Encode a message (an instance of a type in :data:`MESSAGE_TYPES`) to bytes."""
    return _encode(msg)


def check_message_type(msg: Any) -> str:
    """The contract's type name of ``msg``; TypeError when it is not an instance of a type in
    :data:`MESSAGE_TYPES` (the check :func:`encode` makes first)."""
    name = getattr(type(msg), "TYPE", None)
    if name not in MESSAGE_TYPES or MESSAGE_TYPES[name] is not type(msg):
        raise TypeError(f"not a message type of the contract: {type(msg).__name__}")
    return name


def _encode(msg: Any, *, head_only: bool = False, head_size: int = 0) -> bytes:
    name = check_message_type(msg)
    blobs: list[bytes] = []
    offset = [0]

    def to_json(value: Any) -> Any:
        # the common cases first, exactly as the checks below would treat them: a plain JSON scalar
        # as it is, a list of them copied, a message's fields by the names kept per class
        t = type(value)
        if t in _PLAIN:
            return value
        names = _FIELD_NAMES.get(t)
        if names is not None:
            return {n: (v if type(v) in _PLAIN else to_json(v)) for n in names for v in (getattr(value, n),)}
        if t is tuple or t is list:
            return [v if type(v) in _PLAIN else to_json(v) for v in value]
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            _FIELD_NAMES[t] = tuple(f.name for f in dataclasses.fields(value))
            return to_json(value)
        if dataclasses.is_dataclass(value):
            return {f.name: to_json(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, enum.Enum):
            return value.value
        if isinstance(value, BlobSpace):
            ref = {"$blob": [offset[0], value.nbytes]}
            blobs.append(value)
            offset[0] += value.nbytes
            return ref
        if isinstance(value, (bytes, bytearray, memoryview)):
            b = bytes(value)
            ref = {"$blob": [offset[0], len(b)]}
            blobs.append(b)
            offset[0] += len(b)
            return ref
        if isinstance(value, (tuple, list)):
            return [to_json(v) for v in value]
        if isinstance(value, dict):
            return {str(k): to_json(v) for k, v in value.items()}
        if isinstance(value, (np.floating, np.integer, np.bool_)):
            return value.item()
        return value

    body = _JSON_ENCODER.encode(to_json(msg)).encode()  # = json.dumps(..., separators=(",", ":"))
    tname = name.encode()
    if any(isinstance(b, BlobSpace) for b in blobs):
        if not head_only:
            raise TypeError("a message with BlobSpace fields is encoded with encode_head")
        if head_size:
            pad = head_size - (_PREFIX.size + len(tname) + len(body))
            if pad < 0:
                raise ValueError(f"head_size {head_size} is too small: the head needs {head_size - pad} bytes")
            body += b" " * pad  # JSON whitespace: decode reads the same message
        return _PREFIX.pack(MAGIC, SCHEMA_VERSION, len(tname), len(body)) + tname + body
    if head_only:
        raise TypeError("encode_head needs a message whose bytes field is a BlobSpace")
    # one join: an image's pixels are copied once into the payload, not once per concatenation
    return b"".join((_PREFIX.pack(MAGIC, SCHEMA_VERSION, len(tname), len(body)), tname, body, *blobs))


class BlobSpace:
    """Room for ``nbytes`` bytes in place of a message's ``bytes`` field, for :func:`encode_head`."""

    __slots__ = ("nbytes",)

    def __init__(self, nbytes: int) -> None:
        if isinstance(nbytes, bool) or not isinstance(nbytes, int) or nbytes < 0:
            raise ValueError(f"nbytes must be a non-negative int, got {nbytes!r}")
        self.nbytes = nbytes


def encode_head(msg: Any, *, head_size: int = 0) -> bytes:
    """The head of a payload whose one blob the caller writes itself (no copy of a frame's pixels).

    ``msg`` has a :class:`BlobSpace` in its ``bytes`` field (e.g. ``Image.data``). ``head +
    blob`` (the blob's ``nbytes`` bytes right after the head) decodes as ``msg`` with the blob,
    exactly as ``encode`` of that message would. With ``head_size`` the JSON body is padded with
    spaces so that the head is exactly ``head_size`` bytes (ValueError if it needs more), so that
    payload buffers of one size can be reused frame after frame.
    """
    return _encode(msg, head_only=True, head_size=int(head_size))


def peek_type(payload: bytes) -> str:
    """The type name of an encoded message without decoding it (DecodeError when malformed)."""
    name, _, _ = _split(payload)
    return name


def _split(payload: bytes | bytearray | memoryview) -> tuple[str, bytes, memoryview]:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise DecodeError(f"payload must be bytes, got {type(payload).__name__}")
    mv = memoryview(payload)
    if len(mv) > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"payload of {len(mv)} bytes exceeds the limit of {MAX_PAYLOAD_BYTES}")
    if len(mv) < _PREFIX.size:
        raise DecodeError(f"payload truncated: {len(mv)} bytes, shorter than the {_PREFIX.size}-byte prefix")
    magic, version, tlen, jlen = _PREFIX.unpack_from(mv, 0)
    if magic != MAGIC:
        raise DecodeError(f"bad magic {bytes(magic)!r}: not a sewerdrone message")
    if version != SCHEMA_VERSION:
        raise DecodeError(f"schema version {version} is not supported (this build speaks {SCHEMA_VERSION})")
    start = _PREFIX.size
    if len(mv) < start + tlen + jlen:
        raise DecodeError(f"payload truncated: header says {start + tlen + jlen} bytes, got {len(mv)}")
    try:
        name = bytes(mv[start : start + tlen]).decode()
    except UnicodeDecodeError as exc:
        raise DecodeError("type name is not UTF-8") from exc
    body = bytes(mv[start + tlen : start + tlen + jlen])
    return name, body, mv[start + tlen + jlen :]


def decode(payload: bytes | bytearray | memoryview, expected: type | None = None) -> Any:
    """Decode bytes into a message; ``expected`` checks its type. Raises :class:`DecodeError`."""
    name, body, blobs = _split(payload)
    cls = MESSAGE_TYPES.get(name)
    if cls is None:
        raise DecodeError(f"unknown message type {name!r}")
    if expected is not None and cls is not expected:
        raise DecodeError(f"expected a {expected.__name__} message, got {name}")
    try:
        obj = json.loads(body)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DecodeError(f"{name}: body is not valid JSON ({exc})") from exc
    conv = _DECODERS.get(cls)
    if conv is None:
        conv = _DECODERS[cls] = _decoder(cls)
    try:
        return conv(obj, blobs)
    except Exception:  # the checks of _from_json, which says what is wrong
        return _from_json(cls, obj, name, blobs)


class _Invalid(Exception):
    """A compiled decoder's check failed: :func:`_from_json` decodes the message again to say why."""


#: a compiled decoder per message class: ``conv(json_value, blobs)``
_DECODERS: dict[type, Any] = {}


def _float_tuple(value: list, blobs: memoryview) -> tuple:
    """A JSON list as a tuple of floats: as it is when every item is one already, else each checked."""
    for v in value:
        if type(v) is not float:
            return tuple(_float(v, blobs) for v in value)
    return tuple(value)


def _decoder(tp: Any) -> Any:
    """``conv(value, blobs)`` for the type hint ``tp``: what :func:`_from_json` returns for a value it
    accepts, with the same checks (a JSON value has exact types: dict, list, str, int, float, bool,
    None), built once per type instead of reading the hints per value; any value it refuses raises
    (:class:`_Invalid` or the constructor's error) and :func:`decode` asks ``_from_json`` for the reason."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (Union, types.UnionType):
        non_none = [a for a in args if a is not type(None)]
        if len(non_none) != 1:
            def bad_union(value: Any, blobs: memoryview) -> Any:
                if value is None and type(None) in args:
                    return None
                raise _Invalid(tp)
            return bad_union
        inner = _decoder(non_none[0])
        if type(None) not in args:
            return inner
        return lambda value, blobs: None if value is None else inner(value, blobs)
    if dataclasses.is_dataclass(tp):
        hints = _hints(tp)
        fields = [(f.name, _decoder(hints[f.name]), f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
                  for f in dataclasses.fields(tp)]

        def dataclass_(value: Any, blobs: memoryview) -> Any:
            if type(value) is not dict:
                raise _Invalid(tp)
            kwargs = {}
            for name, conv, required in fields:
                if name in value:
                    kwargs[name] = conv(value[name], blobs)
                elif required:
                    raise _Invalid(name)
            if len(kwargs) != len(value):  # a key that is not a field
                raise _Invalid(tp)
            return tp(**kwargs)
        return dataclass_
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            if args[0] is float:
                def floats(value: Any, blobs: memoryview) -> Any:
                    if type(value) is not list:
                        raise _Invalid(tp)
                    return _float_tuple(value, blobs)
                return floats
            each = _decoder(args[0])

            def var_tuple(value: Any, blobs: memoryview) -> Any:
                if type(value) is not list:
                    raise _Invalid(tp)
                return tuple([each(v, blobs) for v in value])
            return var_tuple
        convs = [_decoder(a) for a in args]
        n = len(convs)
        if all(a is float for a in args):
            def float_tuple(value: Any, blobs: memoryview) -> Any:
                if type(value) is not list or len(value) != n:
                    raise _Invalid(tp)
                return _float_tuple(value, blobs)
            return float_tuple

        def fixed_tuple(value: Any, blobs: memoryview) -> Any:
            if type(value) is not list or len(value) != n:
                raise _Invalid(tp)
            return tuple([c(v, blobs) for c, v in zip(convs, value)])
        return fixed_tuple
    if origin is dict:
        each = _decoder(args[1])

        def dict_(value: Any, blobs: memoryview) -> Any:
            if type(value) is not dict:
                raise _Invalid(tp)
            return {k: each(v, blobs) for k, v in value.items()}
        return dict_
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        members = tp._value2member_map_

        def enum_(value: Any, blobs: memoryview) -> Any:
            return members[value] if type(value) is str and value in members else tp(value)
        return enum_
    if tp is bool:
        return _bool
    if tp is int:
        return _int
    if tp is float:
        return _float
    if tp is str:
        return _str
    if tp is bytes:
        return lambda value, blobs: _from_json(bytes, value, "", blobs)

    def unsupported(value: Any, blobs: memoryview) -> Any:
        raise _Invalid(tp)
    return unsupported


def _bool(value: Any, blobs: memoryview) -> bool:
    if type(value) is not bool:
        raise _Invalid(bool)
    return value


def _int(value: Any, blobs: memoryview) -> int:
    if type(value) is not int:
        raise _Invalid(int)
    return value


def _float(value: Any, blobs: memoryview) -> float:
    t = type(value)
    if t is float:
        return value
    if t is not int:
        raise _Invalid(float)
    return float(value)


def _str(value: Any, blobs: memoryview) -> str:
    if type(value) is not str:
        raise _Invalid(str)
    return value


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    h = _HINTS.get(cls)
    if h is None:
        h = typing.get_type_hints(cls)
        _HINTS[cls] = h
    return h


def _from_json(tp: Any, value: Any, path: str, blobs: memoryview) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        if len(non_none) == 1:
            return _from_json(non_none[0], value, path, blobs)
        raise DecodeError(f"{path}: unsupported union {tp}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise DecodeError(f"{path}: expected an object, got {type(value).__name__}")
        hints = _hints(tp)
        kwargs = {}
        for f in dataclasses.fields(tp):
            if f.name in value:
                kwargs[f.name] = _from_json(hints[f.name], value[f.name], f"{path}.{f.name}", blobs)
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise DecodeError(f"{path}.{f.name}: missing required field")
        unknown = set(value) - {f.name for f in dataclasses.fields(tp)}
        if unknown:
            raise DecodeError(f"{path}: unknown field(s) {sorted(unknown)}")
        try:
            return tp(**kwargs)
        except (TypeError, ValueError) as exc:
            raise DecodeError(f"{path}: {exc}") from exc
    if origin is tuple:
        if not isinstance(value, list):
            raise DecodeError(f"{path}: expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_from_json(args[0], v, f"{path}[{i}]", blobs) for i, v in enumerate(value))
        if len(value) != len(args):
            raise DecodeError(f"{path}: expected {len(args)} elements, got {len(value)}")
        return tuple(_from_json(a, v, f"{path}[{i}]", blobs) for i, (a, v) in enumerate(zip(args, value)))
    if origin is dict:
        if not isinstance(value, dict):
            raise DecodeError(f"{path}: expected an object, got {type(value).__name__}")
        return {k: _from_json(args[1], v, f"{path}[{k!r}]", blobs) for k, v in value.items()}
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError as exc:
            allowed = ", ".join(repr(m.value) for m in tp)
            raise DecodeError(f"{path}: {value!r} is not one of {allowed}") from exc
    if tp is bool:
        if not isinstance(value, bool):
            raise DecodeError(f"{path}: expected a boolean, got {type(value).__name__}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise DecodeError(f"{path}: expected an integer, got {type(value).__name__}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise DecodeError(f"{path}: expected a number, got {type(value).__name__}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise DecodeError(f"{path}: expected a string, got {type(value).__name__}")
        return value
    if tp is bytes:
        ref = value.get("$blob") if isinstance(value, dict) else None
        if (
            not isinstance(ref, list)
            or len(ref) != 2
            or not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in ref)
        ):
            raise DecodeError(f"{path}: expected a blob reference")
        off, n = ref
        if off + n > len(blobs):
            raise DecodeError(f"{path}: blob [{off}, {off + n}) lies beyond the payload's {len(blobs)} blob bytes")
        return bytes(blobs[off : off + n])
    raise DecodeError(f"{path}: unsupported field type {tp}")


# ---------------------------------------------------------------------------------------------
# Helpers for images and stamps
# ---------------------------------------------------------------------------------------------


def image_from_array(
    array: np.ndarray, *, stamp_ns: int, camera: str, frame_id: str = "", seq: int = 0, jpeg_quality: int | None = None
) -> Image:
    """Build an :class:`Image` from a mono8 (H, W) uint8 array or a depth (H, W) float array in metres.

    Depth becomes ``16UC1`` millimetres; NaN, non-positive and out-of-range values become 0 (invalid).
    With ``jpeg_quality`` a mono8 image is JPEG-compressed.
    """
    a = np.asarray(array)
    if a.ndim != 2:
        raise ValueError(f"array must be 2-D (H, W), got shape {a.shape}")
    h, w = a.shape
    header = Header(stamp_ns=int(stamp_ns), frame_id=frame_id, seq=seq)
    if a.dtype == np.uint8:
        if jpeg_quality is not None:
            import cv2

            ok, buf = cv2.imencode(".jpg", a, [int(cv2.IMWRITE_JPEG_QUALITY), int(jpeg_quality)])
            if not ok:
                raise ValueError("JPEG encoding failed")
            return Image(header, camera, w, h, ImageEncoding.JPEG, buf.tobytes())
        return Image(header, camera, w, h, ImageEncoding.MONO8, np.ascontiguousarray(a).tobytes())
    if np.issubdtype(a.dtype, np.floating):
        mm = np.where(np.isfinite(a) & (a > 0), np.round(a * 1000.0), 0.0)
        mm = np.where(mm > 65535, 0, mm).astype("<u2")
        return Image(header, camera, w, h, ImageEncoding.DEPTH_MM_U16, mm.tobytes())
    if a.dtype == np.uint16:
        return Image(header, camera, w, h, ImageEncoding.DEPTH_MM_U16, a.astype("<u2").tobytes())
    raise ValueError(f"array dtype must be uint8 (mono8), uint16 (depth mm) or float (depth m), got {a.dtype}")


def image_to_array(img: Image) -> np.ndarray:
    """Pixels of an :class:`Image`: (H, W) uint8 for mono8/JPEG, (H, W) float32 metres for depth
    (invalid = NaN). Raises :class:`DecodeError` when the bytes do not match the size."""
    h, w = img.height, img.width
    if h <= 0 or w <= 0:
        raise DecodeError(f"image size must be positive, got {w}×{h}")
    if img.encoding == ImageEncoding.MONO8:
        if len(img.data) != h * w:
            raise DecodeError(f"mono8 image {w}×{h} needs {h * w} bytes, got {len(img.data)}")
        return np.frombuffer(img.data, dtype=np.uint8).reshape(h, w)
    if img.encoding == ImageEncoding.DEPTH_MM_U16:
        if len(img.data) != h * w * 2:
            raise DecodeError(f"16UC1 image {w}×{h} needs {h * w * 2} bytes, got {len(img.data)}")
        mm = np.frombuffer(img.data, dtype="<u2").reshape(h, w)
        out = mm.astype(np.float32) / 1000.0
        out[mm == 0] = np.nan
        return out
    if img.encoding == ImageEncoding.JPEG:
        import cv2

        arr = cv2.imdecode(np.frombuffer(img.data, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
        if arr is None:
            raise DecodeError("JPEG data could not be decoded")
        if arr.shape != (h, w):
            raise DecodeError(f"JPEG is {arr.shape[1]}×{arr.shape[0]}, header says {w}×{h}")
        return arr
    raise DecodeError(f"unknown encoding {img.encoding!r}")


def now_ns() -> int:
    """Wall-clock time in ns since the Unix epoch (for stamps)."""
    import time

    return time.time_ns()
