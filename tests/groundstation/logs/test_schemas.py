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
    expected = {"foxglove.CompressedImage", "foxglove.ImageAnnotations", "foxglove.PoseInFrame",
                "foxglove.PosesInFrame", "foxglove.SceneUpdate", "foxglove.Log"}
    assert expected <= set(got)
    for name, items in got.items():
        assert schemas[name] == S.FOXGLOVE_SCHEMAS[name]  # the schema written into the file
        validator = jsonschema_rs.validator_for(S.FOXGLOVE_SCHEMAS[name])
        for topic, data in items:
            assert topic.startswith("foxglove/sewerdrone/")
            validator.validate(data)
            for req in S.FOXGLOVE_SCHEMAS[name]["required"]:
                assert req in data, f"{name} on {topic} lacks {req}"
    # Epoch times in {sec, nsec}; images base64 of real JPEG / PNG.
    for topic, data in got["foxglove.CompressedImage"]:
        assert data["timestamp"]["sec"] > 1_600_000_000
        raw = base64.b64decode(data["data"])
        if data["format"] == "jpeg":
            assert raw[:2] == b"\xff\xd8"
        else:
            assert data["format"] == "png" and raw[:8] == b"\x89PNG\r\n\x1a\n"
    levels = {d["level"] for _t, d in got["foxglove.Log"]}
    assert levels <= {1, 2, 3, 4}


def test_depth_png_keeps_millimetres():
    import cv2

    depth = np.full((10, 12), 2.345, np.float32)
    img = m.image_from_array(depth, stamp_ns=5, camera="tof")
    (fx,) = S.foxglove_messages("sewerdrone/d/camera/tof/depth", img, 5)
    png = cv2.imdecode(np.frombuffer(base64.b64decode(fx.data["data"]), np.uint8), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and int(png[3, 4]) == 2345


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
