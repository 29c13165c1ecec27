"""The message contract: every message round-trips; malformed payloads raise DecodeError with a reason."""

from __future__ import annotations

import dataclasses
import json
import struct
import typing

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sewerdrone import messages as m
from sewerdrone.errors import DecodeError

H = m.Header(stamp_ns=1_765_000_000_123_456_789, frame_id="tracking_optical", seq=7)
ELL = m.Ellipse(320.5, 240.25, 60.0, 40.0, 0.3, 0.91)
I3 = tuple(float(x) for x in np.eye(3).ravel())
I4 = tuple(float(x) for x in np.eye(4).ravel())


def examples() -> dict[str, object]:
    """One populated example of every top-level message type."""
    return {
        "CameraInfo": m.CameraInfo(H, "tracking", 640, 480, I3, (0.1, -0.01, 0.002, 0.0), m.DistortionModel.EQUIDISTANT, I4, 30.0),
        "Image": m.image_from_array(np.arange(12, dtype=np.uint8).reshape(3, 4), stamp_ns=5, camera="tracking"),
        "Detections": m.Detections(
            H, "aamed", (ELL,), (m.Manhole(3, ELL, (4.0, 0.1, 0.0), (321.0, 245.0), 0.61, 0.9, True, 12),), I3, 4.2, 3
        ),
        "VehicleState": m.VehicleState(H, (1.0, 2.0, 3.0), (0.0, 0.1, -0.2), (1.0, 0.0, 0.0, 0.0), True, "OFFBOARD", False, True, 0.3, 88.0, 15.9, "ok"),
        "DescentPlan": m.DescentPlan(
            H, True, "", ((1.0, 2.0, 1.5), (1.0, 2.0, 1.0)),
            (m.IntervalCenter(0.5, 0.9, (112.0, 86.0), 30.0, 0.2, True, "", (1.0, 2.0, 1.2)),
             m.IntervalCenter(0.9, 1.4, (10.0, 3.0), 2.0, 0.01, False, "centre 80 px from the image centre", None)),
            (1.0, 2.0, 2.0), 0.12, 3.9, 2.5,
        ),
        "ShaftEstimate": m.ShaftEstimate(H, True, "", (4.0, 0.0), (0.02, -0.01), 0.3, 0.85, 1.57, 0.12),
        "MissionState": m.MissionState(H, m.MissionStateName.DESCEND, m.MissionStateName.ALIGN, "operator started descent", (4.0, 0.0, 0.0), 3),
        "Health": m.Health(H, "detection", True, "ok", (m.StreamStat("tracking", 29.8, 12.0, 1),), 0),
        "TargetRequest": m.TargetRequest("req-1", "operator", 0, (320.0, 250.0), 123),
        "TargetReply": m.TargetReply("req-1", False, "no manhole at this pixel"),
        "Command": m.Command("req-2", "operator", m.CommandName.ABORT),
        "CommandAck": m.CommandAck("req-2", m.CommandName.ABORT, True, "", m.MissionStateName.ABORT),
        "LogEvent": m.LogEvent(H, m.LogLevel.WARNING, "mission", "transition", "HOLD: link lost"),
        "SimTruth": m.SimTruth(H, (0.0, 0.0, 2.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, "", 12.5),
        "VisualOdometry": m.VisualOdometry(H, (0.1, -0.2, 2.0), (1.0, 0.0, 0.0, 0.0), (0.3, 0.0, -0.1), (0.0, 0.0, 0.05),
                                           (1e-4, 1e-4, 4e-4), (1e-3, 1e-3, 1e-3), 1e-4, 2, 90),
    }


def _rebody(payload: bytes, edit) -> bytes:
    """Re-encode ``payload`` with its JSON body changed by ``edit(body_dict)``."""
    prefix = struct.Struct("<4sHHI")
    magic, ver, tlen, jlen = prefix.unpack_from(payload)
    body = json.loads(payload[prefix.size + tlen : prefix.size + tlen + jlen])
    edit(body)
    nb = json.dumps(body).encode()
    return prefix.pack(magic, ver, tlen, len(nb)) + payload[prefix.size : prefix.size + tlen] + nb + payload[prefix.size + tlen + jlen :]


def test_every_message_type_has_an_example_and_hints_resolve():
    ex = examples()
    assert set(ex) == set(m.MESSAGE_TYPES)
    for cls in m.MESSAGE_TYPES.values():
        typing.get_type_hints(cls)  # raises if a hint does not resolve
        assert dataclasses.is_dataclass(cls) and cls.__dataclass_params__.frozen


@pytest.mark.parametrize("name", sorted(m.MESSAGE_TYPES))
def test_round_trip(name):
    msg = examples()[name]
    payload = m.encode(msg)
    assert m.peek_type(payload) == name
    assert m.decode(payload) == msg
    assert m.decode(payload, expected=type(msg)) == msg


@pytest.mark.parametrize("name", sorted(m.MESSAGE_TYPES))
def test_malformed_payloads_raise_decode_error(name):
    payload = m.encode(examples()[name])
    with pytest.raises(DecodeError, match="truncated"):
        m.decode(payload[: len(payload) // 2] if len(payload) > 24 else payload[:8])
    bad_version = payload[:4] + struct.pack("<H", m.SCHEMA_VERSION + 1) + payload[6:]
    with pytest.raises(DecodeError, match="schema version"):
        m.decode(bad_version)
    with pytest.raises(DecodeError, match="magic"):
        m.decode(b"XXXX" + payload[4:])
    other = "Command" if name != "Command" else "Image"
    with pytest.raises(DecodeError, match=f"expected a {other}"):
        m.decode(payload, expected=m.MESSAGE_TYPES[other])
    # a body whose first field has the wrong type names the field
    first = next(iter(dataclasses.fields(m.MESSAGE_TYPES[name]))).name

    def wrong_type(body):
        body[first] = [1, 2, 3] if not isinstance(body[first], list) else "x"

    with pytest.raises(DecodeError, match=f"{name}.{first}"):
        m.decode(_rebody(payload, wrong_type))
    with pytest.raises(DecodeError, match=f"{name}.{first}: missing required field"):
        m.decode(_rebody(payload, lambda body: body.pop(first)))
    with pytest.raises(DecodeError, match="unknown field"):
        m.decode(_rebody(payload, lambda body: body.update(surprise=1)))


def test_a_shaft_estimate_logged_before_the_ladder_inset_existed_decodes_without_it():
    payload = m.encode(examples()["ShaftEstimate"])
    old = _rebody(payload, lambda body: body.pop("ladder_inset_m"))
    assert b"ladder_inset_m" not in old
    back = m.decode(old, m.ShaftEstimate)
    assert back.ladder_inset_m is None and back.ladder_bearing_rad == pytest.approx(1.57)


def test_decode_error_messages_name_the_problem():
    payload = m.encode(examples()["Command"])
    with pytest.raises(DecodeError, match=r"Command.command: 'explode' is not one of"):
        m.decode(_rebody(payload, lambda body: body.update(command="explode")))
    with pytest.raises(DecodeError, match="unknown message type"):
        m.decode(payload.replace(b"Command", b"Commanx", 1))
    with pytest.raises(DecodeError, match="must be bytes"):
        m.decode("a string")  # type: ignore[arg-type]
    with pytest.raises(DecodeError, match="exceeds the limit"):
        m.decode(b"\0" * (m.MAX_PAYLOAD_BYTES + 1))


def test_images_travel_as_bytes_not_json():
    img = m.image_from_array(np.full((480, 640), 7, dtype=np.uint8), stamp_ns=1, camera="tracking")
    payload = m.encode(img)
    assert len(payload) < 640 * 480 + 400  # raw bytes plus a small header, no JSON list
    assert b"[7,7" not in payload


def test_depth_image_millimetres_and_invalid():
    depth = np.array([[0.5, 1.2345], [np.nan, 70.0]], dtype=np.float32)
    img = m.image_from_array(depth, stamp_ns=1, camera="tof")
    assert img.encoding == m.ImageEncoding.DEPTH_MM_U16
    back = m.image_to_array(m.decode(m.encode(img)))
    assert back[0, 0] == pytest.approx(0.5) and back[0, 1] == pytest.approx(1.234, abs=6e-4)
    assert np.isnan(back[1, 0]) and np.isnan(back[1, 1])  # NaN and beyond 65.535 m are invalid


def test_jpeg_image_round_trip():
    a = np.tile(np.arange(64, dtype=np.uint8) * 4, (48, 1))
    img = m.image_from_array(a, stamp_ns=1, camera="tracking", jpeg_quality=90)
    assert img.encoding == m.ImageEncoding.JPEG and len(img.data) < a.size
    back = m.image_to_array(m.decode(m.encode(img)))
    assert back.shape == a.shape and np.abs(back.astype(int) - a).max() < 12


def test_image_size_mismatch_is_a_decode_error():
    img = m.Image(H, "tracking", 10, 10, m.ImageEncoding.MONO8, b"\0" * 99)
    with pytest.raises(DecodeError, match="needs 100 bytes, got 99"):
        m.image_to_array(img)


def test_blob_reference_out_of_range():
    img = m.image_from_array(np.zeros((2, 2), np.uint8), stamp_ns=1, camera="x")
    payload = m.encode(img)
    with pytest.raises(DecodeError, match="blob"):
        m.decode(payload[:-1])


def test_keys():
    assert m.key("drone1", m.Keys.DETECTIONS) == "sewerdrone/drone1/detections"
    assert m.drone_id_of("sewerdrone/d-2/camera/tof/depth") == "d-2"
    for bad in ("", "a/b", "a*", "x y"):
        with pytest.raises(ValueError, match="drone_id"):
            m.key(bad, "x")


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_fuzzed_bytes_never_escape_as_other_errors(data):
    try:
        msg = m.decode(data)
    except DecodeError as exc:
        assert str(exc)  # it says what is wrong
    else:
        assert type(msg).TYPE in m.MESSAGE_TYPES


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 400), st.binary(min_size=1, max_size=8))
def test_fuzzed_corruption_of_valid_payloads(pos, junk):
    payload = bytearray(m.encode(examples()["DescentPlan"]))
    pos = pos % len(payload)
    payload[pos : pos + len(junk)] = junk
    try:
        msg = m.decode(bytes(payload))
    except DecodeError as exc:
        assert str(exc)  # it says what is wrong
    else:
        assert isinstance(msg, m.DescentPlan)  # a corruption that still decodes is still the same type
