"""A replay feeding the ground station app: the browser receives what was recorded."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from sewerdrone import messages as m

from groundstation.logs.replay import Replayer

pytest.importorskip("groundstation.api.app")

TOKEN = "op-Rq8vN2kLp4Zx7Wt9sY"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


class FakeClock:
    def __init__(self) -> None:
        self.t = 50.0

    def __call__(self) -> float:
        return self.t


def _receive(ws, pred, limit=600):
    for _ in range(limit):
        msg = ws.receive()
        if msg.get("bytes") is not None:
            item = ("bytes", msg["bytes"])
        elif msg.get("text") is not None:
            item = ("text", json.loads(msg["text"]))
        else:
            raise AssertionError(f"socket closed: {msg}")
        if pred(item):
            return item
    raise AssertionError("not received")


@pytest.fixture
def replay_app(mission_log):
    from fastapi.testclient import TestClient

    from groundstation.api.app import create_app
    from groundstation.settings import GroundStationSettings

    clock = FakeClock()
    r = Replayer(mission_log.path, clock=clock, start_thread=False)
    app = create_app(GroundStationSettings(port=0, token=TOKEN, enable_3d=False), link=r.link, replay=r)
    with TestClient(app) as c:
        yield c, r, clock, mission_log
    r.close()


def test_browser_receives_the_recorded_frames_detections_and_state(replay_app):
    from groundstation.state import jsonable, parse_frame_message

    c, r, clock, wl = replay_app
    recorded = {}
    for key, payload, t in wl.items:
        recorded.setdefault(key, []).append((t, m.decode(payload)))
    dets = {msg.header.stamp_ns: msg for _t, msg in recorded[m.key("sim1", m.Keys.DETECTIONS)]}
    imgs = {msg.header.stamp_ns: msg for _t, msg in recorded[m.key("sim1", m.Keys.TRACKING_IMAGE)]}
    st = r.status()
    t_seek = st["start_ns"] + int(0.3 * (st["end_ns"] - st["start_ns"]))  # approaching: detections flow
    with c.websocket_connect("/ws/live?drone=sim1", headers=AUTH) as ws:
        hello = json.loads(ws.receive_text())
        assert hello["replay"] is True
        r.seek(t_seek)
        r.play()
        for _ in range(25):  # 0.5 s of log in 20 ms ticks
            clock.t += 0.02
            r.pump()
        r.pause()
        got_dets, frame = {}, None
        for _ in range(600):
            kind, item = _receive(ws, lambda it: True)
            if kind == "text" and item["type"] == "detections":
                got_dets[int(item["stamp"])] = item
            elif kind == "bytes":
                hdr, jpeg = parse_frame_message(item)
                if hdr["camera"] == "tracking" and int(hdr["stamp"]) > t_seek:
                    frame = (hdr, jpeg)
            if frame is not None and int(frame[0]["stamp"]) in got_dets:
                break
        hdr, jpeg = frame
        stamp = int(hdr["stamp"])
        # The detections the browser got are the recorded ones, field for field.
        assert got_dets[stamp]["data"] == jsonable(dets[stamp])
        # The frame is the recorded frame (re-encoded as JPEG for the browser).
        shown = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
        info = recorded[m.key("sim1", m.Keys.TRACKING_INFO)][0][1]

        def as_shown(img):  # the page shows the undistorted frame
            a = m.image_to_array(img)
            if hdr.get("undistorted") and info.D_array() is not None:
                from sewerdrone.geometry import fisheye_rectify_maps

                K_new = np.asarray(dets[stamp].K_undistorted or info.K, dtype=float).reshape(3, 3)
                m1, m2 = fisheye_rectify_maps(info.K_matrix(), info.D_array(), (info.width, info.height), K_new)
                a = cv2.remap(a, m1, m2, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            return a

        original = as_shown(imgs[stamp])
        assert shown.shape == original.shape

        def diff(a):
            return np.abs(shown.astype(int) - a.astype(int)).mean()

        others = [as_shown(img) for t, img in sorted(imgs.items()) if t != stamp][:30]
        assert diff(original) < 8 and diff(original) < min(diff(o) for o in others)  # that frame, no other
        # And the vehicle state pushed is a recorded one, near the play position.
        _, state = _receive(ws, lambda it: it[0] == "text" and it[1]["type"] == "state" and it[1].get("vehicle"))
        pos = tuple(state["vehicle"]["position_m"])
        assert pos in {msg.position_m for _t, msg in recorded[m.key("sim1", m.Keys.VEHICLE_STATE)]}


def test_replay_controls_and_commands_over_http(replay_app):
    c, r, _clock, _wl = replay_app
    st = c.get("/api/replay/status", headers=AUTH).json()
    assert int(st["start_ns"]) == r.status()["start_ns"] and st["playing"] is False
    mid = (r.status()["start_ns"] + r.status()["end_ns"]) // 2
    res = c.post("/api/replay/seek", headers=AUTH, json={"t_ns": mid}).json()
    assert int(res["position_ns"]) == mid == r.status()["position_ns"]
    assert c.post("/api/replay/speed", headers=AUTH, json={"speed": 8}).json()["speed"] == 8.0
    before = r.status()["position_ns"]
    c.post("/api/replay/step", headers=AUTH, json={"n_frames": 3})
    assert r.status()["position_ns"] > before
    kinds = {e["kind"] for e in c.get("/api/replay/events", headers=AUTH).json()["events"]}
    assert {"target_selected", "descent_started", "hold", "collision"} <= kinds
    resp = c.post("/api/drones/sim1/commands", headers=AUTH, json={"command": "abort"})
    assert resp.status_code == 409
