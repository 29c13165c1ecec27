"""The app's HTTP API against an in-memory link, with a fake drone as the peer."""

from __future__ import annotations

import time

import cv2
import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from conftest import OPERATOR, VIEWER, auth
from groundstation.api.app import create_app
from groundstation.settings import GroundStationSettings
from sewerdrone import messages as m
from sewerdrone.link import InMemoryLink, wait_for


@pytest.fixture
def client(app_and_drone):
    app, drone = app_and_drone
    with TestClient(app) as c:
        yield c, drone


def _wait_frame(app, drone_id="drone1"):
    assert wait_for(lambda: app.state.gs.state.latest_frame(drone_id) is not None, 3.0)


def test_drone_appears_by_liveliness_and_its_state_by_messages(client):
    c, drone = client
    r = c.get("/api/drones", headers=auth())
    assert r.status_code == 200
    (d,) = r.json()["drones"]
    assert d["drone_id"] == "drone1" and d["alive"] is True and d["nodes"] == ["onboard"]
    assert wait_for(lambda: c.get("/api/drones/drone1/state", headers=auth()).json()["vehicle"] is not None, 3.0)
    s = c.get("/api/drones/drone1/state", headers=auth()).json()
    assert s["vehicle"]["mode"] == "OFFBOARD" and s["vehicle"]["battery_pct"] == 87.0
    assert s["link"]["alive"] is True
    assert "camera/tracking/image" in s["streams"]
    # ns stamps travel as strings (JavaScript numbers cannot hold them)
    assert isinstance(s["vehicle"]["header"]["stamp_ns"], str)


def test_latest_frame_is_a_jpeg_of_the_camera_and_detections_share_its_stamp(client):
    c, drone = client
    _wait_frame(c.app)
    r = c.get("/api/drones/drone1/frame.jpg", headers=auth())
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (480, 640)
    e = drone.ellipse
    assert img[int(e.cy_px), int(e.cx_px)] < 60 and img[20, 20] > 100  # the dark manhole is where detected
    stamp = int(r.headers["x-stamp-ns"])
    det = c.get(f"/api/drones/drone1/detections/{stamp}", headers=auth())
    assert det.status_code == 200 and det.json()["manholes"][0]["track_id"] == 1


def test_click_on_the_manhole_is_accepted_with_its_goal(client):
    c, drone = client
    _wait_frame(c.app)
    e = drone.ellipse
    r = c.post("/api/drones/drone1/targets", headers=auth(),
               json={"pixel_uv": [e.cx_px, e.cy_px], "image_stamp_ns": str(time.time_ns())})
    assert r.status_code == 200, r.text
    b = r.json()
    assert b["delivered"] and b["accepted"] and b["track_id"] == 1
    assert b["goal_m"] == pytest.approx(list(drone.goal))
    # the station's own time, for the browser's network panel and bench latency: at least the drone's part
    name, _, dur = r.headers["server-timing"].partition(";dur=")
    assert name == "app" and float(dur) >= b["rtt_ms"] - 0.1
    req = drone.requests[-1]
    assert isinstance(req, m.TargetRequest) and req.pixel_uv == pytest.approx((e.cx_px, e.cy_px))
    s = c.get("/api/drones/drone1/state", headers=auth()).json()
    assert s["target"]["accepted"] is True and s["acks"][-1]["kind"] == "TargetReply"


def test_click_on_empty_ground_is_rejected_with_the_reason(client):
    c, drone = client
    _wait_frame(c.app)
    r = c.post("/api/drones/drone1/targets", headers=auth(), json={"pixel_uv": [30, 450]})
    assert r.status_code == 200
    b = r.json()
    assert b["delivered"] and not b["accepted"] and "empty ground" in b["reason"]


def test_commands_round_trip_to_an_ack(client):
    c, drone = client
    r = c.post("/api/drones/drone1/commands", headers=auth(), json={"command": "abort"})
    assert r.status_code == 200
    b = r.json()
    assert b["accepted"] and b["command"] == "abort" and b["state"] == "ABORT" and b["delivered"]
    assert isinstance(drone.requests[-1], m.Command) and drone.requests[-1].command == m.CommandName.ABORT


def test_no_token_is_401_and_viewer_token_is_read_only(client):
    c, _ = client
    assert c.get("/api/drones").status_code == 401
    assert c.get("/api/drones", headers=auth("wrong-token-wrong-token")).status_code == 401
    assert c.post("/api/drones/drone1/commands", json={"command": "abort"}).status_code == 401
    assert c.post("/api/drones/drone1/targets", json={"track_id": 1}).status_code == 401
    assert c.get("/api/drones", headers=auth(VIEWER)).status_code == 200
    r = c.post("/api/drones/drone1/commands", headers=auth(VIEWER), json={"command": "abort"})
    assert r.status_code == 403 and "read-only" in r.json()["detail"]


@pytest.mark.parametrize("path, body", [
    ("/api/drones/drone1/commands", {"command": "fly"}),
    ("/api/drones/drone1/commands", {}),
    ("/api/drones/drone1/commands", {"command": "abort", "extra": 1}),
    ("/api/drones/drone1/commands", [1, 2]),
    ("/api/drones/drone1/targets", {}),
    ("/api/drones/drone1/targets", {"pixel_uv": [1]}),
    ("/api/drones/drone1/targets", {"pixel_uv": ["a", "b"]}),
    ("/api/drones/drone1/targets", {"track_id": -3}),
    ("/api/drones/drone1/targets", {"pixel_uv": [10, 10], "image_stamp_ns": "yesterday"}),
    ("/api/drones/drone1/targets", {"pixel_uv": [5000, 10]}),
])
def test_bad_bodies_are_4xx_with_a_message(client, path, body):
    c, _ = client
    _wait_frame(c.app)
    r = c.post(path, headers=auth(), json=body)
    assert 400 <= r.status_code < 500, r.text
    assert isinstance(r.json()["detail"], str) and r.json()["detail"]


def test_malformed_json_and_unknown_drone_are_4xx(client):
    c, _ = client
    r = c.post("/api/drones/drone1/commands", headers={**auth(), "Content-Type": "application/json"}, content=b"{nope")
    assert r.status_code == 422 and r.json()["detail"]
    r = c.post("/api/drones/ghost/commands", headers=auth(), json={"command": "abort"})
    assert r.status_code == 404 and "unknown drone" in r.json()["detail"]
    r = c.get("/api/drones/bad$id/state", headers=auth())
    assert r.status_code in (404, 422)
    assert c.get("/api/drones/drone1/detections/123", headers=auth()).status_code == 404
    assert c.get("/api/drones/drone1/detections/notanumber", headers=auth()).status_code == 422


def test_commands_are_rate_limited_but_hold_and_abort_never(client):
    c, _ = client
    codes = [c.post("/api/drones/drone1/commands", headers=auth(), json={"command": "land"}).status_code
             for _ in range(8)]
    assert 429 in codes and codes[0] == 200
    for _ in range(8):
        assert c.post("/api/drones/drone1/commands", headers=auth(), json={"command": "abort"}).status_code == 200
    assert c.post("/api/drones/drone1/commands", headers=auth(), json={"command": "hold"}).status_code == 200


def test_a_silent_drone_gives_an_unaccepted_reply_not_a_5xx(settings, bus):
    gs_link, drone_link = bus
    app = create_app(settings.__class__(**{**settings.__dict__, "request_timeout_s": 0.1}), link=gs_link)
    tok = drone_link.declare_token(m.key("mute", "alive/onboard"))
    try:
        with TestClient(app) as c:
            r = c.post("/api/drones/mute/commands", headers=auth(), json={"command": "abort"})
            assert r.status_code == 200
            assert r.json()["delivered"] is False and r.json()["accepted"] is False and "no reply" in r.json()["reason"]
    finally:
        tok.close()


def test_lost_drone_is_shown_at_once_and_our_token_is_held(settings, bus):
    gs_link, drone_link = bus
    seen = []
    drone_link.watch_liveliness("sewerdrone/*/alive/**", lambda k, alive: seen.append((k, alive)))
    app = create_app(settings, link=gs_link)
    tok = drone_link.declare_token(m.key("d7", "alive/onboard"))
    try:
        with TestClient(app) as c:
            assert wait_for(lambda: ("sewerdrone/d7/alive/groundstation", True) in seen, 2.0)
            assert c.get("/api/drones", headers=auth()).json()["drones"][0]["alive"] is True
            tok.close()
            d = c.get("/api/drones", headers=auth()).json()["drones"][0]
            assert d["drone_id"] == "d7" and d["alive"] is False
    finally:
        tok.close()


def test_configured_drones_are_listed_before_they_appear(bus):
    gs_link, drone_link = bus
    seen = []
    drone_link.watch_liveliness("sewerdrone/*/alive/**", lambda k, alive: seen.append(k))
    app = create_app(GroundStationSettings(port=0, token=OPERATOR, enable_3d=False, drone_ids=("alpha",)), link=gs_link)
    with TestClient(app) as c:
        assert [d["drone_id"] for d in c.get("/api/drones", headers=auth()).json()["drones"]] == ["alpha"]
        assert "sewerdrone/alpha/alive/groundstation" in seen
        # a drone not configured is ignored
        drone_link.publish(m.key("other", m.Keys.VEHICLE_STATE), m.VehicleState(
            m.Header(1), (0, 0, 0), (0, 0, 0), (1, 0, 0, 0), False, "", True, True, 0.0, 50.0))
        assert [d["drone_id"] for d in c.get("/api/drones", headers=auth()).json()["drones"]] == ["alpha"]


def test_page_link_sets_a_cookie_and_login_form_works(client):
    c, _ = client
    r = c.get("/", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/login"
    r = c.get(f"/?token={OPERATOR}&drone=drone1", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/?drone=drone1" and "gs_token" in r.cookies
    assert "httponly" in r.headers["set-cookie"].lower() and "samesite=strict" in r.headers["set-cookie"].lower()
    page = c.get("/")
    assert page.status_code == 200 and "camera" in page.text
    assert c.get("/api/session").json()["role"] == "operator"
    c.cookies.clear()
    r = c.get("/?token=not-the-token-at-all", follow_redirects=False)
    assert r.headers["location"].startswith("/login?error")
    r = c.post("/login", content=f"token={VIEWER}", headers={"Content-Type": "application/x-www-form-urlencoded"},
               follow_redirects=False)
    assert r.status_code == 303 and c.get("/api/session").json()["role"] == "viewer"
    assert c.get("/ui/app.js").status_code == 200 and c.get("/openapi.json").status_code == 200


class FakeReplay:
    def __init__(self):
        self.calls = []
        self.pos = 1_000

    def play(self): self.calls.append("play")
    def pause(self): self.calls.append("pause")
    def set_speed(self, x): self.calls.append(("speed", x))
    def seek(self, t_ns): self.calls.append(("seek", t_ns)); self.pos = t_ns
    def step(self, n): self.calls.append(("step", n))
    def status(self):
        return {"position_ns": self.pos, "start_ns": 1_000, "end_ns": 9_000_000_000_000_000_000, "playing": False,
                "speed": 1.0, "live": False}
    def events(self): return [{"t_ns": 2_000, "kind": "transition", "text": "TAKEOFF"}]


def test_replay_disables_commands_and_serves_its_controls(settings):
    from groundstation.replay_api import ReplayControl

    replay = FakeReplay()
    assert isinstance(replay, ReplayControl)
    link = InMemoryLink()
    peer = link.peer()
    app = create_app(settings, link=link, replay=replay)
    tok = peer.declare_token(m.key("drone1", "alive/onboard"))
    try:
        with TestClient(app) as c:
            for path, body in (("commands", {"command": "abort"}), ("targets", {"track_id": 1})):
                r = c.post(f"/api/drones/drone1/{path}", headers=auth(), json=body)
                assert r.status_code == 409 and r.json()["detail"] == "replaying: commands are disabled"
            assert c.get("/api/session").json()["replay"] is True
            assert c.post("/api/replay/play", headers=auth()).status_code == 200
            assert c.post("/api/replay/speed", headers=auth(), json={"speed": 4}).json()["speed"] == 1.0
            assert c.post("/api/replay/speed", headers=auth(), json={"speed": 32}).status_code == 422
            big = 8_000_000_000_000_000_123
            assert c.post("/api/replay/seek", headers=auth(), json={"t_ns": str(big)}).json()["position_ns"] == str(big)
            assert c.post("/api/replay/seek", headers=auth(), json={"t_ns": 5}).status_code == 422
            assert c.post("/api/replay/step", headers=auth(), json={"n_frames": -2}).status_code == 200
            assert c.get("/api/replay/events", headers=auth()).json()["events"][0]["kind"] == "transition"
            assert c.get("/api/replay/status").status_code == 401
            assert replay.calls == ["play", ("speed", 4.0), ("seek", big), ("step", -2)]
            # no liveliness token of our own in replay
            assert not app.state.gs.state._tokens
    finally:
        tok.close()


def test_replay_routes_are_404_when_live(client):
    c, _ = client
    r = c.get("/api/replay/status", headers=auth())
    assert r.status_code == 404 and "live" in r.json()["detail"]


def test_missions_without_log_dir_and_with_one(tmp_path, bus):
    gs_link, _ = bus
    app = create_app(GroundStationSettings(token=OPERATOR, enable_3d=False), link=gs_link)
    with TestClient(app) as c:
        r = c.get("/api/missions", headers=auth()).json()
        assert r["missions"] == [] and "no log directory" in r["reason"]
    (tmp_path / "report.html").write_text("<html>report</html>")
    (tmp_path / "secret.key").write_text("x")
    app = create_app(GroundStationSettings(token=OPERATOR, enable_3d=False, log_dir=str(tmp_path)), link=gs_link)
    with TestClient(app) as c:
        r = c.get("/api/missions", headers=auth())
        assert r.status_code == 200 and isinstance(r.json()["missions"], list)
        assert c.get("/api/missions/files/report.html", headers=auth()).text == "<html>report</html>"
        assert c.get("/api/missions/files/secret.key", headers=auth()).status_code == 403
        assert c.get("/api/missions/files/../../etc/passwd", headers=auth()).status_code in (400, 404)
        assert c.get("/api/missions/files/nothere.html", headers=auth()).status_code == 404


@pytest.mark.anyio
async def test_httpx_async_client_round_trip(app_and_drone):
    app, drone = app_and_drone
    transport = httpx.ASGITransport(app=app)
    async with httpx.AsyncClient(transport=transport, base_url="http://gs") as c:
        r = await c.post("/api/drones/drone1/targets", headers=auth(), json={"track_id": 1})
        assert r.status_code == 200 and r.json()["accepted"] is True
        r = await c.post("/api/drones/drone1/commands", headers=auth(), json={"command": "hold"})
        assert r.json()["state"] == "HOLD"


@pytest.fixture
def anyio_backend():
    return "asyncio"


def test_the_mission_summary_links_a_report_that_the_route_builds(settings, tmp_path):
    from groundstation.api.app import create_app
    from groundstation.logs.replay import Replayer
    from groundstation.logs.writer import LogWriter
    from evaluation.synth_logs import SynthParams, synthetic_mission

    path = tmp_path / "mission.mcap"
    w = LogWriter(path)
    for key, msg, t in synthetic_mission(SynthParams(duration_s=2.0, seed=1)):
        w.write(key, m.encode(msg), receive_ns=t, msg=msg)
    w.close()
    r = Replayer(path, start_thread=False)
    try:
        app = create_app(settings, link=r.link, replay=r)
        with TestClient(app) as c:
            assert app.state.gs.state.report_url == "/api/missions/current/report"
            res = c.get("/api/missions/current/report", headers=auth())
            assert res.status_code == 200, res.text
            assert "text/html" in res.headers["content-type"] and "<html" in res.text.lower()
            assert (tmp_path / "mission.html").is_file()
            assert c.get("/api/missions/current/report").status_code == 401
    finally:
        r.close()


def test_without_a_recording_the_report_route_says_why(settings, bus):
    from groundstation.api.app import create_app

    gs_link, _ = bus
    app = create_app(settings, link=gs_link)
    with TestClient(app) as c:
        res = c.get("/api/missions/current/report", headers=auth())
        assert res.status_code == 404 and "--record" in res.json()["detail"]
        assert app.state.gs.state.report_url is None
        assert c.get("/favicon.ico").status_code == 200
