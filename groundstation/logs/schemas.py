"""MCAP channel and schema mapping, derived from the message contract (never kept by hand).

Three kinds of channels in a mission log (log format :data:`LOG_FORMAT`):

* **camera frames** (:class:`~sewerdrone.messages.Image`), each stored ONCE, binary, as a Foxglove
  protobuf message on the Zenoh key's topic: tracking frames as ``foxglove.CompressedImage`` (the JPEG
  bytes as they came, a raw mono8 frame as JPEG at the recorder's quality or lossless PNG), depth as
  ``foxglove.RawImage`` ``16UC1`` (millimetres, exact; the chunk's zstd compresses it). What the
  Foxglove message lacks is kept beside it: the camera name, width and height in the channel
  metadata (``type=Image``, ``camera``, ``width``, ``height``, ``log_format``), ``header.seq`` in
  the MCAP message's ``sequence``. :func:`image_from_record` rebuilds the very same
  :class:`~sewerdrone.messages.Image` for replay, re-run, report and import.
* **sewerdrone channels** (every other message): topic = the Zenoh key, message encoding
  :data:`SEWERDRONE_ENCODING` (the codec bytes exactly as they came on Zenoh, so replay republishes
  them bit-exact), schema ``sewerdrone.<Type>`` with encoding ``jsonschema``: a JSON schema of the
  codec's JSON body, generated from the dataclass type hints of :mod:`sewerdrone.messages` by
  :func:`json_schema_for`.
* **Foxglove views** of the non-image messages: topic ``foxglove/<zenoh key>[/<part>]``, message
  encoding ``json``, schema named exactly as Foxglove's well-known schema (``foxglove.PoseInFrame``
  ...), times as ``{sec, nsec}`` (epoch). Produced from decoded messages by
  :func:`foxglove_messages`.

Log format 1 (before): frames as codec bytes *and* again as base64 JSON ``foxglove.CompressedImage``
on ``foxglove/...`` topics. Such logs still open: their frames are codec channels like any other.

Log time of every message is its own capture stamp (``header.stamp_ns``) where it has one, else the
time it was received (:func:`log_time_ns`).
"""

from __future__ import annotations

import base64
import dataclasses
import enum
import json
import math
import types
import typing
from dataclasses import dataclass
from typing import Any, Union

import numpy as np

from sewerdrone import messages as m

#: Message encoding of the project's own channels: the codec bytes of :func:`sewerdrone.messages.encode`.
SEWERDRONE_ENCODING = "sewerdrone"
#: Prefix of every schema name of the project's own channels.
SCHEMA_PREFIX = "sewerdrone."
#: Prefix of the topics carrying Foxglove well-known messages.
FOXGLOVE_PREFIX = "foxglove/"
#: MCAP profile written in the header.
PROFILE = "sewerdrone"
#: The log format this module writes (channel metadata ``log_format`` of the image channels).
LOG_FORMAT = 2
#: Message encoding of the image channels.
PROTOBUF_ENCODING = "protobuf"
#: Foxglove schema of tracking frames (JPEG / PNG) and of depth frames (16UC1, exact).
COMPRESSED_IMAGE = "foxglove.CompressedImage"
RAW_IMAGE = "foxglove.RawImage"
IMAGE_SCHEMAS = (COMPRESSED_IMAGE, RAW_IMAGE)

_JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"


# ---------------------------------------------------------------------------------------------
# The project's schemas, generated from the type hints
# ---------------------------------------------------------------------------------------------


def schema_name(type_name: str) -> str:
    """``sewerdrone.<Type>`` for a wire type name of :data:`sewerdrone.messages.MESSAGE_TYPES`."""
    if type_name not in m.MESSAGE_TYPES:
        raise ValueError(f"type_name must be a message type of the contract, got {type_name!r}")
    return SCHEMA_PREFIX + type_name


def _type_schema(tp: Any) -> dict:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (Union, types.UnionType):
        return {"anyOf": [_type_schema(a) if a is not type(None) else {"type": "null"} for a in args]}
    if dataclasses.is_dataclass(tp):
        return _dataclass_schema(tp)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return {"type": "array", "items": _type_schema(args[0])}
        return {
            "type": "array",
            "prefixItems": [_type_schema(a) for a in args],
            "items": False,
            "minItems": len(args),
            "maxItems": len(args),
        }
    if origin is dict:
        return {"type": "object", "additionalProperties": _type_schema(args[1])}
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return {"type": "string", "enum": [e.value for e in tp], "title": tp.__name__}
    if tp is bool:
        return {"type": "boolean"}
    if tp is int:
        return {"type": "integer"}
    if tp is float:
        return {"type": "number"}
    if tp is str:
        return {"type": "string"}
    if tp is bytes:
        return {
            "type": "object",
            "description": "reference [offset, length] into the binary section after the JSON body",
            "properties": {
                "$blob": {
                    "type": "array",
                    "prefixItems": [{"type": "integer", "minimum": 0}, {"type": "integer", "minimum": 0}],
                    "items": False,
                    "minItems": 2,
                    "maxItems": 2,
                }
            },
            "required": ["$blob"],
            "additionalProperties": False,
        }
    raise TypeError(f"no JSON schema for field type {tp!r}")


def _dataclass_schema(cls: type) -> dict:
    hints = typing.get_type_hints(cls)
    props = {}
    required = []
    for f in dataclasses.fields(cls):
        props[f.name] = _type_schema(hints[f.name])
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            required.append(f.name)
    out = {"title": cls.__name__, "type": "object", "properties": props, "additionalProperties": False}
    if cls.__doc__:
        out["description"] = " ".join(cls.__doc__.split())
    if required:
        out["required"] = required
    return out


def json_schema_for(cls: type) -> dict:
    """JSON schema (draft 2020-12) of the JSON body of one message type, from its type hints.

    Parameters
    ----------
    cls : type
        A message type of :data:`sewerdrone.messages.MESSAGE_TYPES`.

    Returns
    -------
    dict
        The schema, titled ``sewerdrone.<Type>``, with the codec's framing in ``description`` and the
        schema version in ``x-sewerdrone-schema-version``.
    """
    name = getattr(cls, "TYPE", None)
    if name not in m.MESSAGE_TYPES or m.MESSAGE_TYPES[name] is not cls:
        raise ValueError(f"cls must be a message type of the contract, got {cls!r}")
    out = _dataclass_schema(cls)
    out["$schema"] = _JSON_SCHEMA_DIALECT
    out["title"] = schema_name(name)
    out["x-sewerdrone-schema-version"] = m.SCHEMA_VERSION
    out["description"] = (
        "sewerdrone codec: b'SDRN' | version u16 | type-name length u16 | JSON length u32 | type name | "
        "JSON body (this schema) | binary blobs. " + out.get("description", "")
    ).strip()
    return out


def sewerdrone_schemas() -> dict[str, bytes]:
    """Schema name → schema bytes (JSON) for every message type of the contract."""
    return {schema_name(n): json.dumps(json_schema_for(c), sort_keys=True).encode() for n, c in m.MESSAGE_TYPES.items()}


def log_time_ns(msg: Any, receive_ns: int) -> int:
    """The log time of a message: its capture stamp (``header.stamp_ns``) when it has one, else
    ``receive_ns``."""
    header = getattr(msg, "header", None)
    stamp = getattr(header, "stamp_ns", 0) if header is not None else 0
    return int(stamp) if isinstance(stamp, int) and stamp > 0 else int(receive_ns)


# ---------------------------------------------------------------------------------------------
# Foxglove well-known schemas (JSON), built from their published field lists
# ---------------------------------------------------------------------------------------------


def _time(title: str = "time") -> dict:
    nsec = {"type": "integer", "minimum": 0, "maximum": 999_999_999}
    sec = {"type": "integer", "minimum": 0} if title == "time" else {"type": "integer"}
    return {"type": "object", "title": title, "properties": {"sec": sec, "nsec": nsec}, "required": ["sec", "nsec"]}


def _obj(title: str, props: dict, required: tuple[str, ...] = ()) -> dict:
    out = {"title": title, "type": "object", "properties": props}
    if required:
        out["required"] = list(required)
    return out


def _num(*names: str) -> dict:
    return {n: {"type": "number"} for n in names}


def _arr(items: dict) -> dict:
    return {"type": "array", "items": items}


def _enum(title: str, values: list[str], start: int = 0) -> dict:
    return {"title": title, "oneOf": [{"title": v, "const": i + start} for i, v in enumerate(values)]}


_VEC3 = _obj("foxglove.Vector3", _num("x", "y", "z"), ("x", "y", "z"))
_POINT3 = _obj("foxglove.Point3", _num("x", "y", "z"), ("x", "y", "z"))
_POINT2 = _obj("foxglove.Point2", _num("x", "y"), ("x", "y"))
_QUAT = _obj("foxglove.Quaternion", _num("x", "y", "z", "w"), ("x", "y", "z", "w"))
_COLOR = _obj("foxglove.Color", _num("r", "g", "b", "a"), ("r", "g", "b", "a"))
_POSE = _obj("foxglove.Pose", {"position": _VEC3, "orientation": _QUAT}, ("position", "orientation"))
_B64 = {"type": "string", "contentEncoding": "base64"}

_CIRCLE = _obj(
    "foxglove.CircleAnnotation",
    {
        "timestamp": _time(),
        "position": _POINT2,
        "diameter": {"type": "number"},
        "thickness": {"type": "number"},
        "fill_color": _COLOR,
        "outline_color": _COLOR,
    },
    ("timestamp", "position", "diameter"),
)
_POINTS_ANN = _obj(
    "foxglove.PointsAnnotation",
    {
        "timestamp": _time(),
        "type": _enum("foxglove.PointsAnnotationType", ["UNKNOWN", "POINTS", "LINE_LOOP", "LINE_STRIP", "LINE_LIST"]),
        "points": _arr(_POINT2),
        "outline_color": _COLOR,
        "outline_colors": _arr(_COLOR),
        "fill_color": _COLOR,
        "thickness": {"type": "number"},
    },
    ("timestamp", "type", "points"),
)
_TEXT_ANN = _obj(
    "foxglove.TextAnnotation",
    {
        "timestamp": _time(),
        "position": _POINT2,
        "text": {"type": "string"},
        "font_size": {"type": "number"},
        "text_color": _COLOR,
        "background_color": _COLOR,
    },
    ("timestamp", "position", "text"),
)
_CYLINDER = _obj(
    "foxglove.CylinderPrimitive",
    {"pose": _POSE, "size": _VEC3, "bottom_scale": {"type": "number"}, "top_scale": {"type": "number"}, "color": _COLOR},
    ("pose", "size", "color"),
)
_SPHERE = _obj("foxglove.SpherePrimitive", {"pose": _POSE, "size": _VEC3, "color": _COLOR}, ("pose", "size", "color"))
_CUBE = _obj("foxglove.CubePrimitive", {"pose": _POSE, "size": _VEC3, "color": _COLOR}, ("pose", "size", "color"))
_LINE = _obj(
    "foxglove.LinePrimitive",
    {
        "type": _enum("foxglove.LineType", ["LINE_STRIP", "LINE_LOOP", "LINE_LIST"]),
        "pose": _POSE,
        "thickness": {"type": "number"},
        "scale_invariant": {"type": "boolean"},
        "points": _arr(_POINT3),
        "color": _COLOR,
        "colors": _arr(_COLOR),
        "indices": _arr({"type": "integer", "minimum": 0}),
    },
    ("type", "pose", "points"),
)
_TEXT = _obj(
    "foxglove.TextPrimitive",
    {
        "pose": _POSE,
        "billboard": {"type": "boolean"},
        "font_size": {"type": "number"},
        "scale_invariant": {"type": "boolean"},
        "color": _COLOR,
        "text": {"type": "string"},
    },
    ("pose", "text"),
)
_ENTITY = _obj(
    "foxglove.SceneEntity",
    {
        "timestamp": _time(),
        "frame_id": {"type": "string"},
        "id": {"type": "string"},
        "lifetime": _time("duration"),
        "frame_locked": {"type": "boolean"},
        "metadata": _arr(_obj("foxglove.KeyValuePair", {"key": {"type": "string"}, "value": {"type": "string"}})),
        "arrows": _arr({"type": "object"}),
        "cubes": _arr(_CUBE),
        "spheres": _arr(_SPHERE),
        "cylinders": _arr(_CYLINDER),
        "lines": _arr(_LINE),
        "triangles": _arr({"type": "object"}),
        "texts": _arr(_TEXT),
        "models": _arr({"type": "object"}),
    },
    ("timestamp", "frame_id", "id"),
)
_DELETION = _obj(
    "foxglove.SceneEntityDeletion",
    {"timestamp": _time(), "type": _enum("foxglove.SceneEntityDeletionType", ["MATCHING_ID", "ALL"]), "id": {"type": "string"}},
    ("timestamp", "type"),
)
_PACKED_FIELD = _obj(
    "foxglove.PackedElementField",
    {
        "name": {"type": "string"},
        "offset": {"type": "integer", "minimum": 0},
        "type": _enum(
            "foxglove.NumericType", ["UNKNOWN", "UINT8", "INT8", "UINT16", "INT16", "UINT32", "INT32", "FLOAT32", "FLOAT64"]
        ),
    },
    ("name", "offset", "type"),
)

#: Foxglove well-known schema name → JSON schema (the fields Foxglove publishes for it; ``required``
#: lists what this project always fills).
FOXGLOVE_SCHEMAS: dict[str, dict] = {
    "foxglove.ImageAnnotations": _obj(
        "foxglove.ImageAnnotations",
        {"circles": _arr(_CIRCLE), "points": _arr(_POINTS_ANN), "labels": _arr(_TEXT_ANN)},
        ("circles", "points", "labels"),
    ),
    "foxglove.PoseInFrame": _obj(
        "foxglove.PoseInFrame",
        {"timestamp": _time(), "frame_id": {"type": "string"}, "pose": _POSE},
        ("timestamp", "frame_id", "pose"),
    ),
    "foxglove.PosesInFrame": _obj(
        "foxglove.PosesInFrame",
        {"timestamp": _time(), "frame_id": {"type": "string"}, "poses": _arr(_POSE)},
        ("timestamp", "frame_id", "poses"),
    ),
    "foxglove.SceneUpdate": _obj(
        "foxglove.SceneUpdate", {"deletions": _arr(_DELETION), "entities": _arr(_ENTITY)}, ("deletions", "entities")
    ),
    "foxglove.PointCloud": _obj(
        "foxglove.PointCloud",
        {
            "timestamp": _time(),
            "frame_id": {"type": "string"},
            "pose": _POSE,
            "point_stride": {"type": "integer", "minimum": 0},
            "fields": _arr(_PACKED_FIELD),
            "data": _B64,
        },
        ("timestamp", "frame_id", "pose", "point_stride", "fields", "data"),
    ),
    "foxglove.Log": _obj(
        "foxglove.Log",
        {
            "timestamp": _time(),
            "level": _enum("foxglove.LogLevel", ["UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"]),
            "message": {"type": "string"},
            "name": {"type": "string"},
            "file": {"type": "string"},
            "line": {"type": "integer", "minimum": 0},
        },
        ("timestamp", "level", "message", "name", "file", "line"),
    ),
}
for _name, _schema in FOXGLOVE_SCHEMAS.items():
    _schema["$schema"] = _JSON_SCHEMA_DIALECT


# ---------------------------------------------------------------------------------------------
# Conversions to Foxglove messages
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FoxgloveMessage:
    """One Foxglove message to write beside a sewerdrone message: topic, schema name, JSON object."""

    topic: str
    schema: str
    data: dict

    def encode(self) -> bytes:
        return json.dumps(self.data, separators=(",", ":")).encode()


def ftime(t_ns: int) -> dict:
    """Foxglove ``time`` ``{sec, nsec}`` of an epoch time in ns."""
    t = max(int(t_ns), 0)
    return {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}


def _color(r: float, g: float, b: float, a: float = 1.0) -> dict:
    return {"r": r, "g": g, "b": b, "a": a}


def _vec(p: Any) -> dict:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _quat(wxyz: Any) -> dict:
    return {"x": float(wxyz[1]), "y": float(wxyz[2]), "z": float(wxyz[3]), "w": float(wxyz[0])}


_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_LOG_LEVELS = {m.LogLevel.DEBUG: 1, m.LogLevel.INFO: 2, m.LogLevel.WARNING: 3, m.LogLevel.ERROR: 4}


def ellipse_polygon_px(e: m.Ellipse, n: int = 36) -> list[dict]:
    """``n`` points (Foxglove ``Point2``, pixels, to 0.01 px: a drawing, the exact ellipse is in the
    Detections message beside it) around an ellipse."""
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    c, s = math.cos(e.angle_rad), math.sin(e.angle_rad)
    x = e.cx_px + e.a_px * np.cos(t) * c - e.b_px * np.sin(t) * s
    y = e.cy_px + e.a_px * np.cos(t) * s + e.b_px * np.sin(t) * c
    return [{"x": round(float(a), 2), "y": round(float(b), 2)} for a, b in zip(x, y)]


def _detections(key: str, msg: m.Detections, t_ns: int) -> list[FoxgloveMessage]:
    ts = ftime(t_ns)
    points, labels = [], []
    for e in msg.candidates:
        points.append(
            {
                "timestamp": ts,
                "type": 2,
                "points": ellipse_polygon_px(e, 24),  # the candidates: thin outlines
                "outline_color": _color(1.0, 0.8, 0.0, 0.7),
                "thickness": 1.0,
            }
        )
    circles = []
    entities = []
    for mh in msg.manholes:
        selected = mh.track_id != 0 and mh.track_id == msg.selected_track_id
        col = _color(0.1, 0.9, 0.2) if selected else _color(0.2, 0.6, 1.0)
        points.append(
            {"timestamp": ts, "type": 2, "points": ellipse_polygon_px(mh.ellipse), "outline_color": col, "thickness": 3.0}
        )
        circles.append(
            {
                "timestamp": ts,
                "position": {"x": float(mh.center_px[0]), "y": float(mh.center_px[1])},
                "diameter": 6.0,
                "thickness": 2.0,
                "fill_color": col,
                "outline_color": col,
            }
        )
        labels.append(
            {
                "timestamp": ts,
                "position": {"x": float(mh.ellipse.cx_px), "y": float(mh.ellipse.cy_px - mh.ellipse.b_px - 6.0)},
                "text": f"#{mh.track_id} {mh.diameter_m * 1000:.0f} mm {mh.confidence:.2f}",
                "font_size": 12.0,
                "text_color": col,
                "background_color": _color(0, 0, 0, 0.5),
            }
        )
        d = float(mh.diameter_m)
        entities.append(
            {
                "timestamp": ts,
                "frame_id": "map",
                "id": f"manhole-{mh.track_id}",
                "lifetime": {"sec": 2, "nsec": 0},
                "frame_locked": False,
                "metadata": [{"key": "confirmed", "value": str(mh.confirmed)}],
                "cylinders": [
                    {"pose": {"position": _vec(mh.center_map_m), "orientation": _IDENTITY}, "size": {"x": d, "y": d, "z": 0.02}, "bottom_scale": 1.0, "top_scale": 1.0, "color": col}
                ],
                "texts": [
                    {
                        "pose": {"position": _vec((mh.center_map_m[0], mh.center_map_m[1], mh.center_map_m[2] + 0.2)), "orientation": _IDENTITY},
                        "billboard": True,
                        "font_size": 14.0,
                        "scale_invariant": True,
                        "color": col,
                        "text": f"#{mh.track_id}",
                    }
                ],
            }
        )
    out = [
        FoxgloveMessage(
            FOXGLOVE_PREFIX + key + "/annotations",
            "foxglove.ImageAnnotations",
            {"circles": circles, "points": points, "labels": labels},
        )
    ]
    if entities:
        out.append(FoxgloveMessage(FOXGLOVE_PREFIX + key + "/manholes", "foxglove.SceneUpdate", {"deletions": [], "entities": entities}))
    return out


def _vehicle(key: str, msg: m.VehicleState, t_ns: int) -> list[FoxgloveMessage]:
    pose = {"position": _vec(msg.position_m), "orientation": _quat(msg.orientation_wxyz)}
    return [
        FoxgloveMessage(
            FOXGLOVE_PREFIX + key + "/pose", "foxglove.PoseInFrame", {"timestamp": ftime(t_ns), "frame_id": "map", "pose": pose}
        )
    ]


def _plan(key: str, msg: m.DescentPlan, t_ns: int) -> list[FoxgloveMessage]:
    poses = [{"position": _vec(w), "orientation": _IDENTITY} for w in msg.waypoints_m]
    return [
        FoxgloveMessage(
            FOXGLOVE_PREFIX + key + "/path", "foxglove.PosesInFrame", {"timestamp": ftime(t_ns), "frame_id": "map", "poses": poses}
        )
    ]


def _shaft(key: str, msg: m.ShaftEstimate, t_ns: int) -> list[FoxgloveMessage]:
    if not msg.ok or msg.radius_m <= 0:
        return []
    depth = 6.0  # drawn depth of the shaft: the estimate has no bottom
    d = 2.0 * float(msg.radius_m)
    pos = {"x": float(msg.axis_xy_m[0]), "y": float(msg.axis_xy_m[1]), "z": -depth / 2.0}
    entity = {
        "timestamp": ftime(t_ns),
        "frame_id": "map",
        "id": "shaft",
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [{"key": "inlier_fraction", "value": f"{msg.inlier_fraction:.3f}"}],
        "cylinders": [
            {"pose": {"position": pos, "orientation": _IDENTITY}, "size": {"x": d, "y": d, "z": depth}, "bottom_scale": 1.0, "top_scale": 1.0, "color": _color(0.9, 0.3, 0.2, 0.25)}
        ],
    }
    return [FoxgloveMessage(FOXGLOVE_PREFIX + key + "/scene", "foxglove.SceneUpdate", {"deletions": [], "entities": [entity]})]


def _log(key: str, msg: m.LogEvent, t_ns: int) -> list[FoxgloveMessage]:
    data = {
        "timestamp": ftime(t_ns),
        "level": _LOG_LEVELS.get(msg.level, 0),
        "message": f"[{msg.event}] {msg.message}" if msg.event else msg.message,
        "name": msg.node,
        "file": "",
        "line": 0,
    }
    return [FoxgloveMessage(FOXGLOVE_PREFIX + key, "foxglove.Log", data)]


def depth_point_cloud(key: str, msg: m.Image, info: m.CameraInfo, t_ns: int, *, step: int = 4) -> list[FoxgloveMessage]:
    """A ``foxglove.PointCloud`` (float32 x, y, z in the camera's optical frame) from a 16UC1 depth
    image, every ``step``-th pixel; empty when the image does not match ``info``."""
    if msg.encoding != m.ImageEncoding.DEPTH_MM_U16 or msg.width != info.width or msg.height != info.height:
        return []
    mm = np.frombuffer(msg.data, dtype="<u2")
    if mm.size != msg.width * msg.height:
        return []
    z = mm.reshape(msg.height, msg.width)[::step, ::step].astype(np.float32) / 1000.0
    K = info.K_matrix()
    v, u = np.mgrid[0 : msg.height : step, 0 : msg.width : step]
    valid = z > 0
    x = (u[valid] - K[0, 2]) / K[0, 0] * z[valid]
    y = (v[valid] - K[1, 2]) / K[1, 1] * z[valid]
    pts = np.stack([x, y, z[valid]], axis=1).astype("<f4")
    data = {
        "timestamp": ftime(t_ns),
        "frame_id": msg.header.frame_id or f"{msg.camera}_optical",
        "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": _IDENTITY},
        "point_stride": 12,
        "fields": [{"name": n, "offset": 4 * i, "type": 7} for i, n in enumerate("xyz")],
        "data": base64.b64encode(pts.tobytes()).decode("ascii"),
    }
    return [FoxgloveMessage(FOXGLOVE_PREFIX + key + "/points", "foxglove.PointCloud", data)]


_CONVERTERS = {
    m.Detections: _detections,
    m.VehicleState: _vehicle,
    m.DescentPlan: _plan,
    m.ShaftEstimate: _shaft,
    m.LogEvent: _log,
}


def foxglove_messages(key: str, msg: Any, t_ns: int) -> list[FoxgloveMessage]:
    """The Foxglove well-known messages that show ``msg`` (received on Zenoh key ``key``).

    Images have none: the frame itself is stored once as a Foxglove message (:func:`image_record`).
    Detections become ``foxglove.ImageAnnotations`` (in the undistorted image the detector works in) plus a
    ``foxglove.SceneUpdate`` of the manholes in ``map``, vehicle state ``foxglove.PoseInFrame``,
    descent plans ``foxglove.PosesInFrame``, shaft estimates ``foxglove.SceneUpdate`` and log events
    ``foxglove.Log``. Other types give an empty list.
    """
    conv = _CONVERTERS.get(type(msg))
    return conv(key, msg, int(t_ns)) if conv is not None else []


# ---------------------------------------------------------------------------------------------
# Camera frames: one Foxglove protobuf message each (log format 2)
# ---------------------------------------------------------------------------------------------

_U32_MAX = 2**32 - 1


def _proto_classes() -> dict[str, type]:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    return {COMPRESSED_IMAGE: CompressedImage, RAW_IMAGE: RawImage}


def protobuf_schema(name: str) -> bytes:
    """The serialized ``FileDescriptorSet`` of a Foxglove protobuf schema (with its dependencies),
    as MCAP's ``protobuf`` schema encoding wants it."""
    from google.protobuf import descriptor_pb2

    cls = _proto_classes().get(name)
    if cls is None:
        raise ValueError(f"name must be one of {IMAGE_SCHEMAS}, got {name!r}")
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: Any) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        fd.CopyToProto(fds.file.add())

    add(cls.DESCRIPTOR.file)
    return fds.SerializeToString()


@dataclass(frozen=True)
class ImageRecord:
    """One camera frame as it is stored: schema name, the serialized protobuf message, the channel
    metadata it needs (camera, width, height) and the MCAP ``sequence`` (= ``header.seq``)."""

    schema: str
    data: bytes
    metadata: dict
    sequence: int


def image_record(msg: m.Image, *, jpeg_quality: int | None = None) -> ImageRecord | None:
    """The Foxglove message that stores ``msg`` (None when it cannot be stored so that
    :func:`image_from_record` gives ``msg`` back; the caller keeps the codec bytes then).

    JPEG frames are kept byte for byte (``foxglove.CompressedImage``, format ``jpeg``); a raw mono8
    frame is JPEG-compressed at ``jpeg_quality`` (lossy: the replayed frame is that JPEG) or, with
    None, stored as lossless 8-bit PNG; depth (``16UC1`` mm) becomes ``foxglove.RawImage`` with the
    exact millimetres.
    """
    if not isinstance(msg, m.Image):
        raise ValueError(f"msg must be an Image, got {type(msg).__name__}")
    h = msg.header
    if not (0 <= h.seq <= _U32_MAX and h.stamp_ns >= 0 and msg.width > 0 and msg.height > 0):
        return None
    classes = _proto_classes()
    meta = {"type": "Image", "camera": msg.camera, "width": str(msg.width), "height": str(msg.height),
            "log_format": str(LOG_FORMAT), "schema_version": str(m.SCHEMA_VERSION)}
    sec, nsec = divmod(int(h.stamp_ns), 1_000_000_000)
    if msg.encoding == m.ImageEncoding.DEPTH_MM_U16:
        if len(msg.data) != msg.width * msg.height * 2:
            return None
        pb = classes[RAW_IMAGE](frame_id=h.frame_id, width=msg.width, height=msg.height, encoding="16UC1",
                                step=2 * msg.width, data=msg.data)
        pb.timestamp.seconds, pb.timestamp.nanos = sec, nsec
        return ImageRecord(RAW_IMAGE, pb.SerializeToString(), meta, int(h.seq))
    if msg.encoding == m.ImageEncoding.JPEG:
        data, fmt = msg.data, "jpeg"
    elif msg.encoding == m.ImageEncoding.MONO8:
        if len(msg.data) != msg.width * msg.height:
            return None
        import cv2

        arr = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width)
        if jpeg_quality is not None:
            # optimised Huffman tables: the same pixels, ~8 % fewer bytes (0.7 ms more per 640×480 frame)
            ok, buf = cv2.imencode(".jpg", arr, [int(cv2.IMWRITE_JPEG_QUALITY), int(jpeg_quality), int(cv2.IMWRITE_JPEG_OPTIMIZE), 1])
            fmt = "jpeg"
        else:
            ok, buf = cv2.imencode(".png", arr, [int(cv2.IMWRITE_PNG_COMPRESSION), 3])
            fmt = "png"
        if not ok:
            return None
        data = buf.tobytes()
    else:
        return None
    pb = classes[COMPRESSED_IMAGE](frame_id=h.frame_id, data=data, format=fmt)
    pb.timestamp.seconds, pb.timestamp.nanos = sec, nsec
    return ImageRecord(COMPRESSED_IMAGE, pb.SerializeToString(), meta, int(h.seq))


def is_image_channel(schema_name: str, message_encoding: str, metadata: dict) -> bool:
    """True for a log-format-2 image channel (a Foxglove protobuf frame that replays as an Image)."""
    return (schema_name in IMAGE_SCHEMAS and message_encoding == PROTOBUF_ENCODING
            and metadata.get("type") == "Image" and "log_format" in metadata)


def image_from_record(schema_name: str, metadata: dict, data: bytes, sequence: int) -> m.Image:
    """The :class:`~sewerdrone.messages.Image` a stored frame came from (inverse of
    :func:`image_record`; a PNG-stored mono8 frame comes back as the same mono8 bytes).

    Raises
    ------
    DecodeError
        When the bytes or the channel metadata do not make a frame, or the log format is newer than
        this reader.
    """
    from sewerdrone.errors import DecodeError

    try:
        fmt_version = int(metadata.get("log_format", "0"))
        width, height = int(metadata["width"]), int(metadata["height"])
        camera = metadata["camera"]
    except (KeyError, ValueError) as exc:
        raise DecodeError(f"image channel metadata lacks {exc} (camera, width, height, log_format)") from None
    if fmt_version > LOG_FORMAT:
        raise DecodeError(f"log format {fmt_version} is newer than this reader (log format {LOG_FORMAT})")
    cls = _proto_classes().get(schema_name)
    if cls is None:
        raise DecodeError(f"not an image schema: {schema_name!r}")
    pb = cls()
    try:
        pb.ParseFromString(data)
    except Exception as exc:  # google.protobuf.message.DecodeError
        raise DecodeError(f"{schema_name} does not parse: {exc}") from None
    header = m.Header(pb.timestamp.seconds * 1_000_000_000 + pb.timestamp.nanos, pb.frame_id, int(sequence))
    if schema_name == RAW_IMAGE:
        if pb.encoding != "16UC1" or pb.width != width or pb.height != height or len(pb.data) != width * height * 2:
            raise DecodeError(f"RawImage {pb.width}×{pb.height} {pb.encoding!r} ({len(pb.data)} bytes) is not "
                              f"the channel's 16UC1 {width}×{height}")
        return m.Image(header, camera, width, height, m.ImageEncoding.DEPTH_MM_U16, bytes(pb.data))
    if pb.format == "jpeg":
        return m.Image(header, camera, width, height, m.ImageEncoding.JPEG, bytes(pb.data))
    if pb.format == "png":
        import cv2

        arr = cv2.imdecode(np.frombuffer(pb.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if arr is None or arr.dtype != np.uint8 or arr.shape != (height, width):
            raise DecodeError(f"PNG frame does not decode to mono8 {width}×{height}")
        return m.Image(header, camera, width, height, m.ImageEncoding.MONO8, arr.tobytes())
    raise DecodeError(f"unsupported CompressedImage format {pb.format!r}")
