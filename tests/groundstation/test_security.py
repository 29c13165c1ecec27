"""A ground station safe on a real network (issue 17 §4): where a token is accepted, rate limits on
targets as on commands, replay controls only for the operator, Secure cookies over HTTPS."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from conftest import OPERATOR, VIEWER, auth
from groundstation.api.app import create_app
from groundstation.settings import GroundStationSettings
from sewerdrone.link import InMemoryLink


def test_the_api_ignores_a_token_in_the_url(app_and_drone):
    app, _ = app_and_drone
    with TestClient(app) as c:
        assert c.get("/api/drones", headers=auth()).status_code == 200
        r = c.get("/api/drones", params={"token": OPERATOR})
        assert r.status_code == 401, r.text
        r = c.post("/api/drones/drone1/commands", params={"token": OPERATOR}, json={"command": "hold"})
        assert r.status_code == 401
        assert c.get("/api/session", params={"token": OPERATOR}).json()["role"] == "none"


def test_the_page_and_the_websocket_take_the_token_from_the_url(app_and_drone):
    app, _ = app_and_drone
    with TestClient(app) as c:
        r = c.get("/", params={"token": OPERATOR}, follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"] == "/"  # the token leaves the address bar
        assert "gs_token=" in r.headers["set-cookie"] and "HttpOnly" in r.headers["set-cookie"]
        assert "Secure" not in r.headers["set-cookie"]  # plain HTTP: a Secure cookie would never come back
        c.cookies.clear()
        with c.websocket_connect(f"/ws/live?drone=drone1&token={VIEWER}") as ws:
            hello = ws.receive_json()
            assert hello["type"] == "hello" and hello["role"] == "viewer"


def test_target_requests_are_rate_limited_like_commands_and_hold_abort_still_pass(bus, drone):
    gs_link, _ = bus
    app = create_app(GroundStationSettings(token=OPERATOR, enable_3d=False, command_rate_per_s=0.1, command_burst=3),
                     link=gs_link)
    drone.start()
    try:
        with TestClient(app) as c:
            from sewerdrone.link import wait_for

            assert wait_for(lambda: app.state.gs.state.known("drone1"), 2.0)
            codes = [c.post("/api/drones/drone1/targets", headers=auth(), json={"track_id": 1}).status_code for _ in range(5)]
            assert codes[:3] == [200, 200, 200] and codes[3:] == [429, 429], codes
            r = c.post("/api/drones/drone1/targets", headers=auth(), json={"track_id": 1})
            assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1 and "targets" in r.json()["detail"]
            # a flood of clicks does not use up the commands' budget, and HOLD/ABORT are never limited
            assert c.post("/api/drones/drone1/commands", headers=auth(), json={"command": "takeoff"}).status_code == 200
            for _ in range(6):
                assert c.post("/api/drones/drone1/commands", headers=auth(), json={"command": "hold"}).status_code == 200
            assert c.post("/api/drones/drone1/commands", headers=auth(), json={"command": "abort"}).status_code == 200
    finally:
        app.state.gs.close()


class _Replay:
    """A ReplayControl that records calls (the app only calls these methods)."""

    def __init__(self) -> None:
        self.calls: list[str] = []
        self.pos = 1_000

    def play(self) -> None:
        self.calls.append("play")

    def pause(self) -> None:
        self.calls.append("pause")

    def set_speed(self, x: float) -> None:
        self.calls.append("speed")

    def seek(self, t_ns: int) -> None:
        self.calls.append("seek")
        self.pos = t_ns

    def step(self, n_frames: int) -> None:
        self.calls.append("step")

    def status(self) -> dict:
        return {"position_ns": self.pos, "start_ns": 1_000, "end_ns": 9_000, "playing": False, "speed": 1.0, "live": False}

    def events(self) -> list:
        return []


def test_replay_controls_need_the_operator():
    rc = _Replay()
    app = create_app(GroundStationSettings(token=OPERATOR, viewer_token=VIEWER, enable_3d=False), link=InMemoryLink(), replay=rc)
    try:
        with TestClient(app) as c:
            assert c.get("/api/replay/status", headers=auth(VIEWER)).status_code == 200  # watching is a viewer's
            for path, body in (("play", None), ("pause", None), ("speed", {"speed": 2}), ("seek", {"t_ns": 2000}),
                               ("step", {"n_frames": 1})):
                assert c.post(f"/api/replay/{path}", headers=auth(VIEWER), json=body).status_code == 403, path
                assert c.post(f"/api/replay/{path}", json=body).status_code == 401, path
            assert rc.calls == []
            for path, body in (("play", None), ("speed", {"speed": 2}), ("seek", {"t_ns": 2000}), ("step", {"n_frames": 1}),
                               ("pause", None)):
                assert c.post(f"/api/replay/{path}", headers=auth(), json=body).status_code == 200, path
            assert rc.calls == ["play", "speed", "seek", "step", "pause"]
    finally:
        app.state.gs.close()


def test_over_https_the_login_cookie_is_secure(tmp_path):
    from sewerdrone.secure import make_dev_certificates

    certs = make_dev_certificates(tmp_path, names=("groundstation",))
    s = GroundStationSettings(token=OPERATOR, enable_3d=False, tls_cert=str(certs / "groundstation.pem"),
                              tls_key=str(certs / "groundstation.key"))
    assert s.tls and s.scheme == "https"
    app = create_app(s, link=InMemoryLink())
    try:
        with TestClient(app, base_url="https://testserver") as c:
            r = c.get("/", params={"token": OPERATOR}, follow_redirects=False)
            assert r.status_code == 303 and "Secure" in r.headers["set-cookie"]
            r = c.post("/login", content=f"token={OPERATOR}", headers={"content-type": "application/x-www-form-urlencoded"},
                       follow_redirects=False)
            assert "Secure" in r.headers["set-cookie"]
    finally:
        app.state.gs.close()


@pytest.mark.parametrize("kind", ["cookie", "bearer"])
def test_the_api_still_takes_the_cookie_and_the_bearer_header(app_and_drone, kind):
    app, _ = app_and_drone
    with TestClient(app) as c:
        if kind == "cookie":
            c.get("/", params={"token": OPERATOR}, follow_redirects=False)
            assert c.get("/api/drones").status_code == 200
        else:
            assert c.get("/api/drones", headers=auth()).status_code == 200
