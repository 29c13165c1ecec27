"""The live websocket and the latest-frame-wins feeds."""

from __future__ import annotations

import asyncio
import json
import threading

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from conftest import OPERATOR, VIEWER, auth
from groundstation.state import LiveFeed, frame_message, jsonable, parse_frame_message
from sewerdrone import messages as m


def _receive_until(ws, pred, limit=200):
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


def test_live_socket_pushes_state_frames_and_the_same_frames_detections(app_and_drone):
    app, drone = app_and_drone
    with TestClient(app) as c, c.websocket_connect("/ws/live?drone=drone1", headers=auth(VIEWER)) as ws:
        hello = json.loads(ws.receive_text())
        assert hello == {"type": "hello", "drone": "drone1", "role": "viewer", "replay": False}
        _receive_until(ws, lambda it: it[0] == "text" and it[1]["type"] == "drones"
                       and it[1]["drones"][0]["alive"] is True)
        _, st = _receive_until(ws, lambda it: it[0] == "text" and it[1]["type"] == "state" and it[1]["vehicle"])
        assert st["drone"] == "drone1" and st["vehicle"]["mode"] == "OFFBOARD"
        # like the page: keep detections by stamp, and match the frame's stamp (detections may come
        # before or after their frame)
        dets, frame = {}, None
        for _ in range(400):
            kind, item = _receive_until(ws, lambda it: True)
            if kind == "text" and item["type"] == "detections":
                dets[item["stamp"]] = item
            elif kind == "bytes":
                hdr, jpeg = parse_frame_message(item)
                assert hdr["drone"] == "drone1"
                if hdr["camera"] == "tracking":
                    frame = (hdr, jpeg)
            if frame is not None and frame[0]["stamp"] in dets:
                break
        hdr, jpeg = frame
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
        assert img.shape == (hdr["h"], hdr["w"]) == (480, 640)
        stamp = hdr["stamp"]
        assert isinstance(stamp, str) and int(stamp) > 0
        det = dets[stamp]
        assert det["data"]["manholes"][0]["track_id"] == 1
        assert det["data"]["header"]["stamp_ns"] == stamp
        e = det["data"]["manholes"][0]["ellipse"]
        assert img[int(e["cy_px"]), int(e["cx_px"])] < 60  # the overlay lies on the dark manhole of that frame


def test_live_socket_needs_a_token_and_a_valid_drone_name(app_and_drone):
    app, _ = app_and_drone
    with TestClient(app) as c:
        with pytest.raises(WebSocketDisconnect) as exc:
            with c.websocket_connect("/ws/live?drone=drone1") as ws:
                ws.receive_text()
        assert exc.value.code == 4401
        with pytest.raises(WebSocketDisconnect) as exc:
            with c.websocket_connect("/ws/live?drone=bad/id", headers=auth()) as ws:
                ws.receive_text()
        assert exc.value.code == 4400
        with pytest.raises(WebSocketDisconnect) as exc:
            with c.websocket_connect("/ws/live?drone=drone1", headers={**auth(), "Origin": "http://evil.example"}) as ws:
                ws.receive_text()
        assert exc.value.code == 4403
        with c.websocket_connect(f"/ws/live?drone=drone1&token={OPERATOR}") as ws:
            assert json.loads(ws.receive_text())["role"] == "operator"


def test_3d_relay_is_closed_when_3d_is_off_and_needs_the_operator(app_and_drone):
    app, _ = app_and_drone
    with TestClient(app) as c:
        with pytest.raises(WebSocketDisconnect) as exc:
            with c.websocket_connect("/viser-ws", headers=auth(), subprotocols=["viser-v1.1.1"]) as ws:
                ws.receive_bytes()
        assert exc.value.code == 4404


def test_feed_keeps_only_the_newest_frame_and_never_blocks():
    loop = asyncio.new_event_loop()
    try:
        feed = LiveFeed(loop, "d")
        for i in range(100):
            feed.put("tracking", i)
        for i in range(20):
            feed.put("detections", {"i": i}, key=str(i))
        feed.put("state", "s")
        items = feed.take()
        kinds = [k for k, _ in items]
        assert kinds[0] == "state" and kinds[-1] == "tracking"
        assert dict((k, v) for k, v in items if k == "tracking")["tracking"] == 99
        dets = [v["i"] for k, v in items if k == "detections"]
        assert dets == list(range(12, 20))  # the newest 8
        assert feed.dropped == 99 + 12
        assert feed.take() == []
    finally:
        loop.close()


def test_a_stuck_client_does_not_hold_up_the_link(app_and_drone):
    """A feed nobody reads: publishing goes on at full speed and the feed holds one frame."""
    app, drone = app_and_drone
    state = app.state.gs.state
    loop = asyncio.new_event_loop()  # never run: the 'browser' never reads
    feed = LiveFeed(loop, "drone1")
    state.add_feed(feed)
    try:
        for _ in range(30):
            drone.publish_once()
        from sewerdrone.link import wait_for

        assert wait_for(lambda: any(k == "tracking" for k, _ in list(feed._slots.items())), 3.0)
        assert sum(1 for k in feed._slots if k == "tracking") == 1
    finally:
        state.remove_feed(feed)
        loop.close()


def test_jsonable_and_frame_messages():
    d = jsonable(m.Header(stamp_ns=1_700_000_000_123_456_789, frame_id="x", seq=3))
    assert d == {"stamp_ns": "1700000000123456789", "frame_id": "x", "seq": 3}
    assert jsonable(float("nan")) is None and jsonable(b"abc") == {"bytes": 3}
    hdr, payload = parse_frame_message(frame_message({"a": 1}, b"\xff\xd8"))
    assert hdr == {"a": 1} and payload == b"\xff\xd8"
    with pytest.raises(ValueError):
        parse_frame_message(b"nope")


def test_several_browsers_watch_at_once(app_and_drone):
    app, drone = app_and_drone
    with TestClient(app) as c, \
            c.websocket_connect("/ws/live?drone=drone1", headers=auth()) as a, \
            c.websocket_connect("/ws/live?drone=drone1", headers=auth(VIEWER)) as b:
        for ws in (a, b):
            _, data = _receive_until(ws, lambda it: it[0] == "bytes"
                                     and parse_frame_message(it[1])[0]["camera"] == "tracking", limit=400)
            assert parse_frame_message(data)[0]["drone"] == "drone1"
        assert len(app.state.gs.state._feeds) == 2


def test_two_drones_each_browser_gets_only_the_drone_it_watches(settings, bus):
    from fake_drone import FakeDrone
    from groundstation.api.app import create_app
    from sewerdrone.link import wait_for

    gs_link, drone_link = bus
    app = create_app(settings, link=gs_link)
    d1 = FakeDrone(drone_link, "alpha", use_sim=False).start()
    d2 = FakeDrone(drone_link.peer(), "bravo", use_sim=False).start()
    try:
        assert wait_for(lambda: app.state.gs.state.drone_ids() == ["alpha", "bravo"], 3.0)
        with TestClient(app) as c:
            listed = c.get("/api/drones", headers=auth()).json()["drones"]
            assert [d["drone_id"] for d in listed] == ["alpha", "bravo"] and all(d["alive"] for d in listed)
            with c.websocket_connect("/ws/live?drone=bravo", headers=auth()) as ws:
                seen = set()
                for _ in range(300):
                    msg = ws.receive()
                    if msg.get("bytes") is not None:
                        seen.add(parse_frame_message(msg["bytes"])[0]["drone"])
                    elif msg.get("text") is not None:
                        j = json.loads(msg["text"])
                        if j["type"] in ("state", "detections", "plan"):
                            seen.add(j["drone"])
                    if len(seen) >= 1 and "bravo" in seen and len(d2.requests) == 0 and _ > 60:
                        break
                assert seen == {"bravo"}
            # commands name their drone: only bravo gets bravo's abort
            c.post("/api/drones/bravo/commands", headers=auth(), json={"command": "abort"})
            assert len(d2.requests) == 1 and len(d1.requests) == 0
    finally:
        d1.stop()
        d2.stop()
        app.state.gs.close()


def test_stream_rates_and_ages():
    from groundstation.state import _StreamStat

    st = _StreamStat()
    for i in range(21):
        st.add(100.0 + i * 0.1, 5.0 + i % 3)
    s = st.summary(102.05)
    assert s["rate_hz"] == pytest.approx(10.0, rel=0.01) and s["latency_ms"] == 6.0 and s["age_s"] == pytest.approx(0.05)
    assert st.summary(200.0)["rate_hz"] == 0.0  # the stream stopped


def test_descent_node_outside_the_shaft_is_standby_not_a_fault():
    from onboard.descent.node import DescentNode
    from sewerdrone.link import InMemoryLink

    node = DescentNode(InMemoryLink(), "d1", threaded=False)
    node._info = object()  # a camera info arrived
    node._processed, node._last_processed_s = 5, node._clock()
    node._plan = m.DescentPlan(m.Header(1), False, "no valid centre", (), (), (0.0, 0.0, 1.0), 0.9)
    node._last_reason = "no valid centre"
    assert not node.health().ok  # no mission heard (a bench): a failed plan is a fault
    for state, previous, ok in (("AWAIT_TARGET", "SEARCH", True), ("APPROACH", "AWAIT_TARGET", True),
                                ("HOLD", "APPROACH", True), ("DESCEND", "ALIGN", False), ("HOLD", "DESCEND", False)):
        node._on_mission("k", m.MissionState(m.Header(1), m.MissionStateName(state), m.MissionStateName(previous), ""))
        h = node.health()
        assert h.ok is ok, (state, previous, h)
        assert h.detail.startswith("standby") is ok


def test_a_click_that_hits_no_manhole_says_why():
    from onboard.detection.manhole import ManholeParams
    from onboard.detection.node import explain_miss

    # a camera 3 m above the street looking straight down: 100 px on the image are 1 m on the ground
    K = np.array([[300.0, 0, 320], [0, 300.0, 240], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    T[:3, 3] = (0.0, 0.0, 3.0)
    small = m.Ellipse(320.0, 240.0, 17.5, 17.5, 0.0, 0.9)   # 0.35 m across
    big = m.Ellipse(100.0, 100.0, 75.0, 75.0, 0.0, 0.9)     # 1.5 m across
    fit = ((small, big), T, K)
    p = ManholeParams()
    assert explain_miss((320.0, 240.0), (), fit, p).startswith("ellipse 0.35 m across: too small for a manhole")
    assert "too large for a manhole" in explain_miss((100.0, 100.0), (), fit, p)
    assert explain_miss((600.0, 450.0), (), fit, p) == "no ellipse here"
    assert explain_miss((600.0, 450.0), (), None, p).startswith("no ellipse here")

    class Track:
        track_id, confirmed, hits, ellipse = 3, False, 2, m.Ellipse(500.0, 400.0, 30.0, 30.0, 0.0, 0.9)

    assert explain_miss((500.0, 400.0), (Track(),), fit, p).startswith("manhole #3 not confirmed yet")


def test_frames_wait_for_the_pages_acks_and_the_newest_wins():
    from groundstation.api.live import MAX_FRAMES_IN_FLIGHT, _Flow, _sender

    class WS:
        def __init__(self):
            self.sent = []

        async def send_bytes(self, b):
            self.sent.append(b)

        async def send_text(self, t):
            pass

    async def run():
        loop = asyncio.get_running_loop()
        feed, ws, flow = LiveFeed(loop, "d1"), WS(), _Flow()
        flow.acks = True  # the page acknowledges frames
        task = asyncio.create_task(_sender(ws, feed, None, flow))
        for i in range(6):
            feed.put("tracking", b"frame%d" % i)
            await asyncio.sleep(0.02)
        assert ws.sent == [b"frame0", b"frame1"][:MAX_FRAMES_IN_FLIGHT]
        assert flow.held == b"frame5"  # the newest waits, the others were dropped
        flow.in_flight -= 1  # an ack (what live() does on {"type": "ack"})
        feed.put("_wake", None)
        await asyncio.sleep(0.05)
        assert ws.sent[-1] == b"frame5" and flow.held is None
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)

    asyncio.run(run())


def test_a_camera_in_standby_is_marked_in_the_streams_not_alarming():
    import time

    from groundstation.state import GroundStationState
    from sewerdrone.link import InMemoryLink

    link = InMemoryLink()
    drone = link.peer()
    gs = GroundStationState(link, drone_ids=("d1",))
    try:
        img = m.image_from_array(np.zeros((4, 4), np.uint8), stamp_ns=time.time_ns(), camera="tracking", frame_id="tracking_optical")
        depth = m.image_from_array(np.zeros((4, 4), np.float32), stamp_ns=time.time_ns(), camera="tof", frame_id="tof_optical")
        drone.publish(m.key("d1", m.Keys.TRACKING_IMAGE), img)
        drone.publish(m.key("d1", m.Keys.TOF_DEPTH), depth)
        for _ in range(50):
            st = gs.snapshot("d1")["streams"]
            if "camera/tracking/image" in st and "camera/tof/depth" in st:
                break
            time.sleep(0.02)
        assert not st["camera/tracking/image"]["standby"] and not st["camera/tof/depth"]["standby"]
        tok = drone.declare_token(m.key("d1", m.Keys.TOF_STANDBY) + "/mission")
        st = gs.snapshot("d1")["streams"]
        assert st["camera/tof/depth"]["standby"] and not st["camera/tracking/image"]["standby"]
        tok.close()
        assert not gs.snapshot("d1")["streams"]["camera/tof/depth"]["standby"]
    finally:
        gs.close()
