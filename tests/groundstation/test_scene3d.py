"""The 3D scene's geometry and the viser relay (real viser server, relayed through the app)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from conftest import OPERATOR, VIEWER, auth
from groundstation.scene3d import circle_segments, cylinder_wireframe, ladder_segments, tof_points_map
from sewerdrone import messages as m


def test_cylinder_wireframe_lies_on_the_cylinder():
    segs = cylinder_wireframe((4.0, 1.0), 0.0, -4.5, 0.3, rings=5, verticals=8)
    pts = segs.reshape(-1, 3)
    r = np.hypot(pts[:, 0] - 4.0, pts[:, 1] - 1.0)
    assert np.allclose(r, 0.3) and pts[:, 2].max() == pytest.approx(0.0) and pts[:, 2].min() == pytest.approx(-4.5)
    assert segs.shape == (5 * 48 + 8, 2, 3)
    c = circle_segments(np.array([0.0, 0.0, -1.0]), 2.0, n=12)
    assert c.shape == (12, 2, 3) and np.allclose(np.linalg.norm(c[..., :2], axis=-1), 2.0)


def test_ladder_sits_inside_the_wall_at_its_bearing():
    segs = ladder_segments((0.0, 0.0), 0.3, math.pi / 2, 0.0, -3.0, width_m=0.4, standoff_m=0.1, rung_step_m=0.5)
    pts = segs.reshape(-1, 3)
    assert np.allclose(pts[:, 1], 0.2)  # on +y, 0.1 m in from the 0.3 m wall
    assert np.allclose(np.abs(pts[:, 0]), 0.2)  # rails ±0.2 m wide
    assert len(segs) == 2 + 5  # two rails, rungs every 0.5 m strictly between top and bottom


def test_tof_points_land_on_the_floor_below_the_drone():
    from sewerdrone.geometry import T_map_base, camera_mount_transform, intrinsics_matrix

    K = intrinsics_matrix(110.0, 110.0, 111.5, 85.5)
    info = m.CameraInfo(m.Header(0), "tof", 224, 172, tuple(K.ravel()), (), m.DistortionModel.NONE,
                        tuple(camera_mount_transform((0.0, 0.0, 0.0), math.pi / 2).ravel()), 15.0, 0.5, 4.0)
    depth = np.full((172, 224), 2.0, np.float32)
    depth[:10] = np.nan
    depth[-10:] = np.nan  # symmetric: the mean stays under the drone
    pts = tof_points_map(depth, info, T_map_base((10.0, 5.0, 2.0), (1.0, 0.0, 0.0, 0.0)), stride=2)
    assert pts.dtype == np.float32 and len(pts) == 76 * 112
    assert np.allclose(pts[:, 2], 0.0, atol=1e-4)  # metric precision far from the origin
    assert abs(pts[:, 0].mean() - 10.0) < 0.05 and abs(pts[:, 1].mean() - 5.0) < 0.2


@pytest.fixture
def app3d(bus):
    from groundstation.api.app import create_app
    from groundstation.settings import GroundStationSettings

    gs_link, _ = bus
    app = create_app(GroundStationSettings(port=0, token=OPERATOR, viewer_token=VIEWER), link=gs_link)
    yield app
    app.state.gs.close()


def test_share_url_is_disabled_and_client_build_is_served(app3d):
    scene = app3d.state.gs.scene
    assert scene.server.request_share_url() is None
    with TestClient(app3d) as c:
        r = c.get("/viser/")
        assert r.status_code == 200 and "<html" in r.text.lower()


def test_viser_websocket_is_relayed_with_its_subprotocol_and_needs_the_operator(app3d):
    scene = app3d.state.gs.scene
    proto = f"viser-v{scene.version}"
    with TestClient(app3d) as c:
        with pytest.raises(WebSocketDisconnect) as exc:
            with c.websocket_connect("/viser-ws", subprotocols=[proto]) as ws:
                ws.receive_bytes()
        assert exc.value.code == 4401
        with pytest.raises(WebSocketDisconnect) as exc:
            with c.websocket_connect("/viser-ws", headers=auth(VIEWER), subprotocols=[proto]) as ws:
                ws.receive_bytes()
        assert exc.value.code == 4401
        with pytest.raises(WebSocketDisconnect) as exc:
            with c.websocket_connect("/viser-ws", headers=auth(), subprotocols=["other"]) as ws:
                ws.receive_bytes()
        assert exc.value.code == 4400
        with c.websocket_connect("/viser-ws", headers=auth(), subprotocols=[proto]) as ws:
            assert ws.accepted_subprotocol == proto
            data = ws.receive_bytes()  # viser's scene backlog (msgpack), through the relay
            assert len(data) > 0


def test_scene_follows_the_drone(app3d, bus, drone):
    from sewerdrone.link import wait_for

    drone.start()
    scene = app3d.state.gs.scene
    assert wait_for(lambda: "body" in scene._d("drone1") and scene._d("drone1")["plan"] is not None, 5.0)
    assert wait_for(lambda: 1 in scene._d("drone1")["manholes"], 5.0)
    center, diameter = scene._d("drone1")["manholes"][1]
    assert np.allclose(center, drone.goal) and diameter == pytest.approx(drone.diameter_m)
    drone.on_target("k", m.TargetRequest("r", "op", track_id=1))  # the drone now reports its target
    assert wait_for(lambda: scene._d("drone1")["drawn_shaft"] is not None, 5.0)
    assert scene._d("drone1")["drawn_shaft"][:2] == (round(drone.goal[0], 3), round(drone.goal[1], 3))


def test_labels_never_overlap_and_paths_and_clouds_are_decimated():
    from groundstation.scene3d import decimate, place_label

    taken: list[np.ndarray] = []
    for _ in range(4):  # four labels anchored at one point (a manhole, its goal, ...) stack up
        taken.append(place_label(np.array([4.0, 0.0, 0.1]), taken, gap_m=0.2))
    z = sorted(p[2] for p in taken)
    assert all(b - a >= 0.2 - 1e-9 for a, b in zip(z, z[1:]))
    far = place_label(np.array([8.0, 0.0, 0.1]), taken, gap_m=0.2)  # nothing near: stays put
    assert far[2] == pytest.approx(0.1)
    pts = np.random.default_rng(0).normal(size=(5000, 3))
    d = decimate(pts, 400)
    assert len(d) <= 400 and np.array_equal(d[0], pts[0]) and np.array_equal(d[-1], pts[-1])
    assert decimate(pts[:10], 400) is not None and len(decimate(pts[:10], 400)) == 10
    with pytest.raises(ValueError, match="max_points"):
        decimate(pts, 1)


def test_scene_labels_of_a_manhole_and_its_goal_do_not_overlap_and_reset_forgets():
    from groundstation.scene3d import Scene3D

    scene = Scene3D(port=0)
    try:
        e = m.Ellipse(320, 300, 60, 40, 0.0, 0.9)
        det = m.Detections(m.Header(1), "contour", (e,), (
            m.Manhole(1, e, (4.0, 0.0, 0.0), (320.0, 300.0), 0.6, 0.9, True, 9),
            m.Manhole(2, e, (4.3, 0.1, 0.0), (330.0, 300.0), 0.62, 0.9, True, 9)))
        scene.update("d1", "manholes", det, None)
        scene.update("d1", "target", m.TargetReply("r", True, "ok", 1, (4.0, 0.0, 0.0)), None)
        labels = [pos for _t, _a, pos in scene._d("d1")["labels"].values()]
        assert len(labels) == 3
        for i, p in enumerate(labels):
            for q in labels[i + 1:]:
                assert np.hypot(*(p[:2] - q[:2])) >= 0.6 or abs(p[2] - q[2]) >= scene.params.label_gap_m - 1e-9
        scene.reset("d1")
        assert scene._d("d1")["target"] is None and not scene._d("d1")["labels"]
    finally:
        scene.close()


def test_the_3d_frame_opens_the_relay_with_an_operators_ticket_only(app3d):
    scene = app3d.state.gs.scene
    proto = f"viser-v{scene.version}"
    with TestClient(app3d) as c:
        r = c.get("/viser/")
        assert '<script src="/ui/budget3d.js"></script>' in r.text  # the render budget comes first
        assert c.post("/api/scene/ticket", headers=auth(VIEWER)).status_code == 403
        assert c.post("/api/scene/ticket").status_code == 401
        ticket = c.post("/api/scene/ticket", headers=auth()).json()["ticket"]
        for bad in ("nope", ticket[:-1] + ("A" if ticket[-1] != "A" else "B")):
            with pytest.raises(WebSocketDisconnect) as exc:
                with c.websocket_connect(f"/viser-ws?ticket={bad}", subprotocols=[proto]) as ws:
                    ws.receive_bytes()
            assert exc.value.code == 4401
        with c.websocket_connect(f"/viser-ws?ticket={ticket}", subprotocols=[proto]) as ws:  # no cookie, no header
            assert ws.accepted_subprotocol == proto
            assert len(ws.receive_bytes()) > 0


def test_a_hovering_drone_is_not_redrawn_until_it_moves_past_the_deadband():
    import contextlib
    from dataclasses import replace

    from groundstation.scene3d import SceneParams, Scene3D

    class _State:  # the ground station's state, as far as a pose update reads it
        def locked(self):
            return contextlib.nullcontext()

        def data(self, _drone_id):
            return None

    params = replace(SceneParams(), pose_period_s=0.0, pose_refresh_s=3600.0)
    scene = Scene3D(port=0, params=params)
    try:
        def pose(x: float, yaw_deg: float = 0.0) -> m.VehicleState:
            h = math.radians(yaw_deg) / 2.0
            return m.VehicleState(m.Header(1), (x, 0.0, 1.5), (0.0, 0.0, 0.0), (math.cos(h), 0.0, 0.0, math.sin(h)),
                                  True, "OFFBOARD", False, True, 0.1, 90.0)

        scene.update("d1", "pose", pose(0.0), _State())
        assert scene.sent.get("pose") == 1
        for dx in (0.004, -0.008, 0.015):  # a hover's wobble: nothing to redraw
            scene.update("d1", "pose", pose(dx, yaw_deg=0.8), _State())
        assert scene.sent.get("pose") == 1
        scene.update("d1", "pose", pose(0.025), _State())  # 25 mm: drawn
        assert scene.sent.get("pose") == 2
        scene.update("d1", "pose", pose(0.025, yaw_deg=3.0), _State())  # turned 3°: drawn
        assert scene.sent.get("pose") == 3
    finally:
        scene.close()


def test_kinds_of_one_period_fall_due_together_on_the_clocks_boundaries(monkeypatch):
    from groundstation import scene3d

    scene = scene3d.Scene3D.__new__(scene3d.Scene3D)  # only the clock's bookkeeping
    scene._last = {}
    now = [10.3]
    monkeypatch.setattr(scene3d.time, "monotonic", lambda: now[0])
    assert scene._due("d", "trail", 1.0)
    now[0] = 10.95  # 0.65 s later but in the same slot: not yet
    assert not scene._due("d", "trail", 1.0)
    now[0] = 11.02
    assert scene._due("d", "cloud", 1.0) and scene._due("d", "trail", 1.0)  # one burst, one redraw
    now[0] = 11.5
    assert not scene._due("d", "cloud", 1.0) and not scene._due("d", "trail", 1.0)


def test_the_ladder_is_drawn_as_far_in_as_the_tof_measured_it(app3d):
    scene = app3d.state.gs.scene
    d = scene._d("drone9")
    d["target"] = np.array([2.0, 1.0, 0.0])

    def drawn(inset):
        d["shaft"] = m.ShaftEstimate(m.Header(1), True, "", (2.0, 1.0), (0.0, 0.0), 0.3, 0.9, ladder_bearing_rad=0.5, ladder_inset_m=inset)
        d["drawn_shaft"] = None
        scene._draw_shaft("drone9")
        return d["drawn_shaft"][-1]

    assert drawn(0.13) == pytest.approx(0.13)
    assert drawn(None) == pytest.approx(round(scene.params.ladder_depth_m, 2))
    assert drawn(0.9) == pytest.approx(round(scene.params.ladder_depth_m, 2))  # implausible (beyond half the radius)
