"""The ground station records the mission: every message on the link, plus the operator's requests and
the drone's replies (which request/reply never shows a subscriber), into one MCAP per run."""

from __future__ import annotations

import dataclasses

import pytest
from fastapi.testclient import TestClient

from conftest import OPERATOR
from fake_drone import FakeDrone
from groundstation.settings import GroundStationSettings
from sewerdrone import messages as m
from sewerdrone.errors import SettingsError
from sewerdrone.link import InMemoryLink, wait_for


def test_record_needs_a_log_dir():
    with pytest.raises(SettingsError, match="groundstation.record"):
        GroundStationSettings(token=OPERATOR, record=True)


def test_mission_log_holds_link_messages_commands_and_replies(tmp_path, settings):
    from groundstation.api.app import create_app
    from groundstation.logs.index import LogIndex

    gs_link = InMemoryLink()
    drone = FakeDrone(gs_link.peer(), "drone1", use_sim=False)
    app = create_app(dataclasses.replace(settings, log_dir=str(tmp_path), record=True), link=gs_link)
    try:
        drone.start()
        assert wait_for(lambda: app.state.gs.state.known("drone1"), 2.0)
        with TestClient(app) as client:
            r = client.post("/api/drones/drone1/commands", json={"command": "hold"},
                            headers={"Authorization": f"Bearer {OPERATOR}"})
            assert r.status_code == 200 and r.json()["delivered"]
            r = client.post("/api/drones/drone1/targets", json={"pixel_uv": [5.0, 5.0]},
                            headers={"Authorization": f"Bearer {OPERATOR}"})
            assert r.status_code == 200
    finally:
        drone.stop()
        app.state.gs.close()
    logs = sorted(tmp_path.glob("mission-*.mcap"))
    assert len(logs) == 1
    idx = LogIndex(logs[0])
    topics = set(idx.topics())
    for suffix in (m.Keys.OPERATOR_COMMAND, m.Keys.OPERATOR_COMMAND_ACK, m.Keys.OPERATOR_TARGET, m.Keys.OPERATOR_TARGET_REPLY):
        assert m.key("drone1", suffix) in topics, f"{suffix} missing from {sorted(topics)}"
    assert m.key("drone1", m.Keys.TRACKING_IMAGE) in topics  # what the drone published
    acks = []
    for i in range(len(idx)):
        ch, _, payload = idx.read(i)
        if ch.topic == m.key("drone1", m.Keys.OPERATOR_COMMAND_ACK):
            acks.append(m.decode(payload))
    assert len(acks) == 1 and acks[0].command == m.CommandName.HOLD


def test_recorder_stores_raw_camera_frames_as_jpeg(tmp_path):
    import numpy as np

    from groundstation.logs.index import LogIndex
    from groundstation.logs.recorder import MissionRecorder

    rng = np.random.default_rng(1)
    frame = (np.tile(np.linspace(0, 255, 640, dtype=np.uint8), (480, 1)) // 2 + rng.integers(0, 8, (480, 640)).astype(np.uint8))
    raw = m.image_from_array(frame, stamp_ns=1_700_000_000_000_000_000, camera="tracking", frame_id="tracking_optical", seq=4)
    depth = m.image_from_array(np.full((4, 5), 1.5, np.float32), stamp_ns=1_700_000_000_000_000_001, camera="tof")
    rec = MissionRecorder(tmp_path / "m.mcap", jpeg_quality=90, foxglove=False)
    rec.write("sewerdrone/d1/camera/tracking/image", m.encode(raw))
    rec.write("sewerdrone/d1/camera/tof/depth", m.encode(depth))
    rec.write("sewerdrone/d1/log", b"not a message")  # kept as it came
    rec.close()
    idx = LogIndex(tmp_path / "m.mcap")
    got = {idx.read(i)[0].topic: idx.read(i)[2] for i in range(len(idx))}
    img = m.decode(got["sewerdrone/d1/camera/tracking/image"])
    assert img.encoding == m.ImageEncoding.JPEG and len(img.data) < len(raw.data) / 3
    assert img.header == raw.header and img.camera == raw.camera
    assert np.abs(m.image_to_array(img).astype(int) - frame).mean() < 3
    assert m.decode(got["sewerdrone/d1/camera/tof/depth"]) == depth  # depth stays exact
    assert got["sewerdrone/d1/log"] == b"not a message"
    with pytest.raises(ValueError, match="jpeg_quality"):
        MissionRecorder(tmp_path / "x.mcap", jpeg_quality=5)
