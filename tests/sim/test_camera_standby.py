"""Camera standby: while a liveliness token under ``Keys.TRACKING_STANDBY`` / ``Keys.TOF_STANDBY`` is
alive the simulator runs that camera at ``standby_rate_hz``; when the last one goes, at full rate again
from the next step on."""

from __future__ import annotations

import socket

from sewerdrone.link import InMemoryLink
from sewerdrone.messages import Keys, key
from sim.runner import SimRunner, SimSettings
from sim.scenario import default_scenario


def _port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def test_a_standby_token_slows_its_camera_only_and_its_release_restores_the_rate():
    link = InMemoryLink()
    frames = {"tracking": [], "tof": []}
    link.subscribe(key("d1", Keys.TRACKING_IMAGE), lambda k, m: frames["tracking"].append(m.header.stamp_ns))
    link.subscribe(key("d1", Keys.TOF_DEPTH), lambda k, m: frames["tof"].append(m.header.stamp_ns))
    settings = SimSettings(mavlink_url=f"udpout:127.0.0.1:{_port()}", epoch_start_ns=1_700_000_000_000_000_000,
                           standby_rate_hz=2.0)
    r = SimRunner(default_scenario(), link, "d1", settings=settings)
    peer = link.peer()
    try:
        r.run(1.0, realtime=False)
        full = {c: len(v) for c, v in frames.items()}
        assert 28 <= full["tracking"] <= 31 and 14 <= full["tof"] <= 16, full
        tok = peer.declare_token(key("d1", Keys.TOF_STANDBY) + "/mission")
        assert r.camera_rate_hz("tof") == 2.0 and r.camera_rate_hz("tracking") == 30.0
        for v in frames.values():
            v.clear()
        r.run(2.0, realtime=False)
        assert 3 <= len(frames["tof"]) <= 5, len(frames["tof"])  # 2 Hz
        assert 58 <= len(frames["tracking"]) <= 61  # the other camera untouched
        second = peer.declare_token(key("d1", Keys.TOF_STANDBY) + "/other")
        tok.close()
        assert r.camera_rate_hz("tof") == 2.0  # one holder left: still resting
        second.close()
        frames["tof"].clear()
        r.step()
        r.step()
        assert len(frames["tof"]) == 1  # the next frame at once, not after the standby period
        r.run(1.0, realtime=False)
        assert 14 <= len(frames["tof"]) <= 17
    finally:
        r.close()


def test_standby_rate_is_validated():
    import pytest

    from sewerdrone.errors import SettingsError

    with pytest.raises(SettingsError, match="standby_rate_hz"):
        SimSettings(standby_rate_hz=0.0)
