"""The simulator's top ToF camera: rendered looking up at the true pose and published on its own key, only
while a consumer asks for it (a liveliness token under ``Keys.TOF_TOP_WANTED``) or it is enabled."""

from __future__ import annotations

import socket

import numpy as np

from sewerdrone.link import InMemoryLink
from sewerdrone.messages import CameraInfo, Image, Keys, image_to_array, key
from sim.runner import SimRunner, SimSettings

EPOCH = 1_700_000_000_000_000_000


def _port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def _runner(link):
    from sim import scenario

    world = scenario.default_scenario()
    settings = SimSettings(mavlink_url=f"udpout:127.0.0.1:{_port()}", epoch_start_ns=EPOCH, tracking_rate_hz=0.0)
    return world, SimRunner(world, link, "d1", settings=settings)


def test_top_tof_costs_nothing_unasked_and_looks_up_when_asked():
    link = InMemoryLink()
    bottom: list = []
    link.subscribe(key("d1", Keys.TOF_DEPTH), lambda k, m: bottom.append(m))
    link.subscribe("sewerdrone/**", lambda k, m: None)  # a recorder's catch-all: not a reason to render
    world, r = _runner(link)
    try:
        shaft = world.shafts[0]
        cx, cy = shaft.center_xy_m
        r.vehicle.place((cx, cy, -2.0))
        r.run(0.5, realtime=False)
        assert bottom and r.stats().tof_top_frames == 0 and "tof_top_render" not in r.stats().timings_ms
        top: list = []
        infos: list = []
        peer = link.peer()
        peer.subscribe(key("d1", Keys.TOF_TOP_DEPTH), lambda k, m: top.append(m))
        peer.subscribe(key("d1", Keys.TOF_TOP_INFO), lambda k, m: infos.append(m))
        r.run(0.5, realtime=False)
        assert not top  # subscribed by name but not asked for: still nothing rendered
        h = peer.declare_token(key("d1", Keys.TOF_TOP_WANTED) + "/test")
        r.run(1.0, realtime=False)
        assert 10 <= len(top) <= 17, len(top)  # 15 Hz (a few dropped at most)
        assert all(isinstance(m, Image) and m.header.frame_id == "tof_top_optical" and m.camera == "tof_top" for m in top)
        assert infos and isinstance(infos[0], CameraInfo) and infos[0].camera == "tof_top"
        assert infos[0].T_base_optical_matrix()[2, 2] > 0.99  # looking up
        d = image_to_array(top[-1])
        # 2 m below the street in a shaft: the walls around, the opening above beyond the camera's range
        valid = d[np.isfinite(d) & (d > 0)]
        assert valid.size > 500 and float(np.median(valid)) < 4.0
        cy_, cx_ = d.shape[0] // 2, d.shape[1] // 2
        assert not np.isfinite(d[cy_ - 5 : cy_ + 5, cx_ - 5 : cx_ + 5]).any()  # the sky through the opening: no return
        h.close()
        n = len(top)
        r.run(1.0, realtime=False)
        assert len(top) == n  # the token gone: no more frames
        r.set_top_tof_enabled(True)
        r.run(0.5, realtime=False)
        assert r.stats().tof_top_frames > n  # enabled: rendered although nobody listens
    finally:
        r.close()


def test_a_zenoh_catch_all_subscriber_does_not_start_the_top_camera_but_a_token_does():
    """Over a real Zenoh session (peer mode on loopback): the ground station's recorder subscribes to
    everything, which Zenoh's matching status cannot tell from a consumer; only the token starts it."""
    from sewerdrone.link import ZenohLink
    from sewerdrone.settings import LinkSettings

    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    ep = f"tcp/127.0.0.1:{port}"
    a = ZenohLink(LinkSettings(drone_id="d1", listen=(ep,), connect=()))
    b = ZenohLink(LinkSettings(drone_id="d1", listen=("tcp/127.0.0.1:0",), connect=(ep,)))
    world, r = _runner(a)
    try:
        top: list = []
        b.subscribe("sewerdrone/**", lambda k, m: top.append(k) if k.endswith("tof_top/depth") else None)
        r.run(1.0, realtime=False)
        assert r.stats().tof_top_frames == 0 and not top
        tok = b.declare_token(key("d1", Keys.TOF_TOP_WANTED) + "/climb")
        import time

        deadline = time.monotonic() + 5.0
        while r.stats().tof_top_frames == 0 and time.monotonic() < deadline:
            r.run(0.2, realtime=False)
            time.sleep(0.02)
        assert r.stats().tof_top_frames > 0
        tok.close()
        time.sleep(0.5)
        r.run(0.2, realtime=False)
        n = r.stats().tof_top_frames
        r.run(1.0, realtime=False)
        assert r.stats().tof_top_frames == n
    finally:
        r.close()
        a.close()
        b.close()
