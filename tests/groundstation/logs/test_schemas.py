"""Schemas derived from the contract; Foxglove messages valid against Foxglove's schemas."""

from __future__ import annotations

import base64
import json
import struct

import jsonschema_rs
import numpy as np
import pytest

from sewerdrone import messages as m

from groundstation.logs import schemas as S
from groundstation.logs.index import LogIndex
from evaluation.synth_logs import SynthParams, synthetic_mission


def _body(payload: bytes) -> dict:
    _magic, _v, tlen, jlen = struct.unpack_from("<4sHHI", payload, 0)
    return json.loads(payload[12 + tlen : 12 + tlen + jlen])


def _examples() -> dict[str, object]:
    """One message of every type the synthetic mission produces, plus the rest by hand."""
    out = {}
    for _k, msg, _t in synthetic_mission(SynthParams(duration_s=8.0, hold_at=0.6)):
        out.setdefault(type(msg).TYPE, msg)
    h = m.Header(1_700_000_000_000_000_000, "map")
    out["TargetRequest"] = m.TargetRequest("r1", "op", pixel_uv=(3.0, 4.0), image_stamp_ns=5)
    out["Command"] = m.Command("r2", "op", m.CommandName.ABORT)
    out["LogEvent"] = m.LogEvent(h, m.LogLevel.ERROR, "mission", "abort", "aborted by operator")
    return out


def test_every_message_type_gets_a_schema_named_after_it():
    schemas = S.sewerdrone_schemas()
    assert set(schemas) == {f"sewerdrone.{n}" for n in m.MESSAGE_TYPES}
    for name, data in schemas.items():
        doc = json.loads(data)
        assert doc["title"] == name
        assert doc["x-sewerdrone-schema-version"] == m.SCHEMA_VERSION


@pytest.mark.parametrize("name", sorted(m.MESSAGE_TYPES))
def test_codec_json_body_validates_against_the_generated_schema(name):
    ex = _examples()
    if name not in ex:
        pytest.skip(f"no example of {name}")
    msg = ex[name]
    validator = jsonschema_rs.validator_for(S.json_schema_for(type(msg)))
    body = _body(m.encode(msg))
    validator.validate(body)
    # The schema is strict enough to catch a broken body.
    bad = dict(body)
    first_required = S.json_schema_for(type(msg))["required"][0]
    del bad[first_required]
    assert not validator.is_valid(bad)
    bad2 = dict(body, unexpected_field=1)
    assert not validator.is_valid(bad2)


def test_schema_follows_type_hints():
    sch = S.json_schema_for(m.VehicleState)
    assert sch["properties"]["position_m"]["minItems"] == 3 == sch["properties"]["position_m"]["maxItems"]
    assert sch["properties"]["armed"] == {"type": "boolean"}
    assert "battery_v" not in sch["required"] and "battery_pct" in sch["required"]
    img = S.json_schema_for(m.Image)
    assert img["properties"]["encoding"]["enum"] == [e.value for e in m.ImageEncoding]
    assert img["properties"]["data"]["required"] == ["$blob"]
    ms = S.json_schema_for(m.MissionState)
    assert {"type": "null"} in ms["properties"]["target_m"]["anyOf"]
    with pytest.raises(ValueError, match="cls"):
        S.json_schema_for(m.Header)


def test_log_time_is_the_capture_stamp_else_receive_time():
    h = m.Header(123, "map")
    ev = m.LogEvent(h, m.LogLevel.INFO, "n", "e", "x")
    assert S.log_time_ns(ev, 999) == 123
    assert S.log_time_ns(m.Command("r", "op", m.CommandName.HOLD), 999) == 999
    assert S.log_time_ns(m.LogEvent(m.Header(0), m.LogLevel.INFO, "n", "e", "x"), 999) == 999


def _foxglove_from_log(path) -> dict[str, list[tuple[str, dict]]]:
    out: dict[str, list] = {}
    with LogIndex(path, accept=lambda ch: ch.message_encoding == "json") as idx:
        for i in range(len(idx)):
            ch, _t, data = idx.read(i)
            out.setdefault(ch.schema_name, []).append((ch.topic, json.loads(data)))
        schemas = {name: json.loads(data) for name, enc, data in idx.schemas.values() if enc == "jsonschema"}
    return out, schemas


def test_foxglove_messages_validate_and_carry_required_fields(mission_log):
    got, schemas = _foxglove_from_log(mission_log.path)
    expected = {"foxglove.ImageAnnotations", "foxglove.PoseInFrame", "foxglove.PosesInFrame", "foxglove.SceneUpdate",
                "foxglove.Log"}
    assert expected <= set(got)
    assert "foxglove.CompressedImage" not in got  # frames are not copied into JSON any more
    for name, items in got.items():
        assert schemas[name] == S.FOXGLOVE_SCHEMAS[name]  # the schema written into the file
        validator = jsonschema_rs.validator_for(S.FOXGLOVE_SCHEMAS[name])
        for topic, data in items:
            assert topic.startswith("foxglove/sewerdrone/")
            validator.validate(data)
            for req in S.FOXGLOVE_SCHEMAS[name]["required"]:
                assert req in data, f"{name} on {topic} lacks {req}"
    levels = {d["level"] for _t, d in got["foxglove.Log"]}
    assert levels <= {1, 2, 3, 4}


def test_frames_are_foxglove_protobuf_images_with_foxglove_schemas(mission_log):
    """The frames' channels carry Foxglove's own protobuf schemas (a FileDescriptorSet naming the
    message exactly), and each message parses with Foxglove's generated classes: epoch timestamps,
    the JPEG / PNG bytes, depth as 16UC1 millimetres."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from google.protobuf import descriptor_pb2
    from mcap.reader import make_reader

    with open(mission_log.path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        by_schema: dict[str, list] = {}
        for schema, ch, msg in reader.iter_messages(log_time_order=False):
            if ch.message_encoding == "protobuf":
                by_schema.setdefault(schema.name, []).append((schema, ch, msg))
    assert set(by_schema) == {"foxglove.CompressedImage", "foxglove.RawImage"}
    for name, cls in (("foxglove.CompressedImage", CompressedImage), ("foxglove.RawImage", RawImage)):
        schema = by_schema[name][0][0]
        assert schema.encoding == "protobuf"
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
        names = {f"{fd.package}.{mt.name}" for fd in fds.file for mt in fd.message_type}
        assert name in names and "google.protobuf.Timestamp" in names
        assert cls.DESCRIPTOR.full_name == name
    sent = {(k, t): p for k, p, t in mission_log.items}
    for _schema, ch, msg in by_schema["foxglove.CompressedImage"]:
        pb = CompressedImage.FromString(msg.data)
        assert pb.timestamp.seconds > 1_600_000_000 and pb.frame_id == "tracking_optical"
        assert pb.format == "png" and pb.data[:8] == b"\x89PNG\r\n\x1a\n"  # raw mono8 kept lossless
        orig = m.decode(sent[(ch.topic, msg.log_time)])
        assert msg.sequence == orig.header.seq
    for _schema, ch, msg in by_schema["foxglove.RawImage"]:
        pb = RawImage.FromString(msg.data)
        orig = m.decode(sent[(ch.topic, msg.log_time)])
        assert (pb.encoding, pb.width, pb.height, pb.step) == ("16UC1", orig.width, orig.height, 2 * orig.width)
        assert pb.data == orig.data  # millimetres, exact
    assert all(c.metadata.get("log_format") == str(S.LOG_FORMAT) for c in summary.channels.values()
               if c.message_encoding == "protobuf")


def test_image_records_round_trip_exactly():
    import cv2

    rng = np.random.default_rng(4)
    arr = rng.integers(0, 256, (48, 64), dtype=np.uint8)
    ok, jpg = cv2.imencode(".jpg", arr, [int(cv2.IMWRITE_JPEG_QUALITY), 80])
    jpeg = m.Image(m.Header(1_700_000_000_123_456_789, "tracking_optical", 7), "tracking", 64, 48, m.ImageEncoding.JPEG, jpg.tobytes())
    mono = m.image_from_array(arr, stamp_ns=1_700_000_000_000_000_001, camera="tracking", frame_id="", seq=2**32 - 1)
    mm = rng.integers(0, 65536, (43, 56), dtype=np.uint16)
    mm[0, :5] = (0, 1, 65535, 500, 4000)
    depth = m.image_from_array(mm, stamp_ns=1_700_000_000_000_000_002, camera="tof", frame_id="tof_optical", seq=3)
    for img in (jpeg, mono, depth):
        rec = S.image_record(img)
        back = S.image_from_record(rec.schema, rec.metadata, rec.data, rec.sequence)
        assert back == img and m.encode(back) == m.encode(img)
    assert S.image_record(jpeg).schema == "foxglove.CompressedImage" and S.image_record(depth).schema == "foxglove.RawImage"
    back = S.image_from_record(*(lambda r: (r.schema, r.metadata, r.data, r.sequence))(S.image_record(depth)))
    assert np.array_equal(np.frombuffer(back.data, "<u2").reshape(43, 56), mm)  # every millimetre
    # With a quality, a raw mono8 frame is stored as JPEG (lossy) and replays as that JPEG.
    rec = S.image_record(mono, jpeg_quality=60)
    back = S.image_from_record(rec.schema, rec.metadata, rec.data, rec.sequence)
    assert back.encoding == m.ImageEncoding.JPEG and back.header == mono.header and back.data[:2] == b"\xff\xd8"
    # What cannot come back the same is refused (the writer keeps the codec bytes then).
    assert S.image_record(m.Image(m.Header(5, "x", 2**32), "tracking", 64, 48, m.ImageEncoding.JPEG, jpg.tobytes())) is None
    assert S.image_record(m.Image(m.Header(5, "x"), "tof", 4, 4, m.ImageEncoding.DEPTH_MM_U16, b"\0" * 7)) is None
    # A newer log format is named in the error.
    rec = S.image_record(jpeg)
    with pytest.raises(m.DecodeError, match="log format 3"):
        S.image_from_record(rec.schema, dict(rec.metadata, log_format="3"), rec.data, rec.sequence)
    with pytest.raises(m.DecodeError, match="does not parse"):
        S.image_from_record(rec.schema, rec.metadata, b"\xff\xff\xff", 0)


def test_point_cloud_validates():
    from evaluation.synth_logs import _tof_info

    p = SynthParams()
    info = _tof_info(p, 10)
    depth = np.full(p.depth_hw, 2.0, np.float32)
    img = m.image_from_array(depth, stamp_ns=10, camera="tof")
    (pc,) = S.depth_point_cloud("sewerdrone/d/camera/tof/depth", img, info, 10, step=2)
    jsonschema_rs.validator_for(S.FOXGLOVE_SCHEMAS["foxglove.PointCloud"]).validate(pc.data)
    pts = np.frombuffer(base64.b64decode(pc.data["data"]), "<f4").reshape(-1, 3)
    assert np.allclose(pts[:, 2], 2.0)
