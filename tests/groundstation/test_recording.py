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
