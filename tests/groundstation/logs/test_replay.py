"""Replay: recorded timing, seek, step, events, read-only link, tailing a log being written."""

from __future__ import annotations

import numpy as np
import pytest

from sewerdrone import messages as m
from sewerdrone.errors import LinkError

from groundstation.logs.replay import ReplayLink, Replayer
from evaluation.synth_logs import SynthParams
from groundstation.replay_api import ReplayControl


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _run(r: Replayer, clock: FakeClock, dt: float, until_s: float | None = None) -> None:
    spent = 0.0
    while r.status()["playing"] and (until_s is None or spent < until_s):
        clock.t += dt
        spent += dt
        r.pump()


@pytest.fixture
def replayer(mission_log):
    clock = FakeClock()
    r = Replayer(mission_log.path, clock=clock, start_thread=False)
    yield r, clock, mission_log
    r.close()


def test_is_a_replay_control(replayer):
    r, _clock, wl = replayer
    assert isinstance(r, ReplayControl)
    st = r.status()
    assert st["start_ns"] == min(t for _, _, t in wl.items) and st["end_ns"] == max(t for _, _, t in wl.items)
    assert st["position_ns"] == st["start_ns"] and not st["playing"] and st["speed"] == 1.0 and st["live"] is False
    assert r.drone_ids == ("sim1",)


def test_playback_delivers_every_message_bit_exact_at_its_recorded_time(replayer):
    r, clock, wl = replayer
    got = []
    r.link.subscribe_raw("sewerdrone/**", lambda k, p: got.append((k, p, r.status()["position_ns"])))
    r.play()
    _run(r, clock, dt=0.002)  # ticks shorter than any stream's period: nothing is skipped
    assert not r.status()["playing"] and r.status()["position_ns"] == r.status()["end_ns"]
    assert sorted((k, p) for k, p, _ in got) == sorted((k, p) for k, p, _ in wl.items)
    # Each message arrives when the play position has reached its log time, within one tick.
    t_of = {(k, p): t for k, p, t in wl.items}
    lateness = [pos - t_of[(k, p)] for k, p, pos in got]
    assert min(lateness) >= 0 and max(lateness) <= 2_000_000


def test_speed_scales_the_timeline(replayer):
    r, clock, _wl = replayer
    r.set_speed(4.0)
    r.play()
    clock.t += 1.0
    r.pump()
    assert r.status()["position_ns"] - r.status()["start_ns"] == pytest.approx(4e9, abs=1e6)
    r.set_speed(0.25)
    clock.t += 2.0
    r.pump()
    assert r.status()["position_ns"] - r.status()["start_ns"] == pytest.approx(4.5e9, abs=1e6)
    r.pause()
    clock.t += 5.0
    r.pump()
    assert r.status()["position_ns"] - r.status()["start_ns"] == pytest.approx(4.5e9, abs=1e6)
    for bad in (0.1, 17, "fast"):
        with pytest.raises(ValueError, match="speed"):
            r.set_speed(bad)


def test_fast_playback_drops_stale_frames_not_state(replayer):
    r, clock, wl = replayer
    got = []
    r.link.subscribe_raw("sewerdrone/**", lambda k, p: got.append(k))
    r.set_speed(16.0)
    r.play()
    _run(r, clock, dt=0.05)
    img_key = m.key("sim1", m.Keys.TRACKING_IMAGE)
    vs_key = m.key("sim1", m.Keys.VEHICLE_STATE)
    n_img = sum(k == img_key for k, _, _ in wl.items)
    assert 0 < got.count(img_key) < n_img  # latest frame wins
    assert got.count(vs_key) == sum(k == vs_key for k, _, _ in wl.items)


def test_seek_delivers_the_state_at_that_time_then_plays_on(replayer):
    r, clock, wl = replayer
    got = {}
    r.link.subscribe("sewerdrone/**", lambda k, msg: got.setdefault(k, []).append(msg))
    st = r.status()
    t = st["start_ns"] + int(0.75 * (st["end_ns"] - st["start_ns"]))
    r.seek(t)
    assert r.status()["position_ns"] == t
    vs = got[m.key("sim1", m.Keys.VEHICLE_STATE)]
    assert len(vs) == 1 and t - 20_000_000 <= vs[0].header.stamp_ns <= t
    ms = got[m.key("sim1", m.Keys.MISSION_STATE)][-1]
    assert ms.state == m.MissionStateName.DESCEND
    assert m.key("sim1", m.Keys.TRACKING_INFO) in got and m.key("sim1", m.Keys.LOG) not in got  # state, not events
    got.clear()
    r.play()
    clock.t += 0.5
    r.pump()
    stamps = [x.header.stamp_ns for x in got[m.key("sim1", m.Keys.VEHICLE_STATE)]]
    assert stamps and min(stamps) > t and max(stamps) <= t + 500_000_000
    r.seek(0)  # clamped
    assert r.status()["position_ns"] == r.status()["start_ns"]
    with pytest.raises(ValueError, match="t_ns"):
        r.seek("soon")


def test_step_moves_frame_by_frame(replayer):
    r, _clock, wl = replayer
    frames = []
    r.link.subscribe("sewerdrone/*/" + m.Keys.TRACKING_IMAGE, lambda k, img: frames.append(img.header.stamp_ns))
    img_times = sorted(t for k, _, t in wl.items if k.endswith(m.Keys.TRACKING_IMAGE))
    r.seek(img_times[10])
    frames.clear()
    r.step(1)
    assert frames == [img_times[11]] and r.status()["position_ns"] == img_times[11]
    r.step(5)
    assert frames[-1] == img_times[16]
    r.step(-3)
    assert frames[-1] == img_times[13] and not r.status()["playing"]
    r.step(-1000)
    assert frames[-1] == img_times[0]
    with pytest.raises(ValueError, match="n_frames"):
        r.step("x")


def test_events_on_the_timeline(replayer):
    r, _clock, wl = replayer
    ev = r.events()
    kinds = [e["kind"] for e in ev]
    for kind in ("target_selected", "descent_started", "hold", "collision"):
        assert kind in kinds, kinds
    assert all(set(e) >= {"t_ns", "kind", "text"} for e in ev)
    assert [e["t_ns"] for e in ev] == sorted(e["t_ns"] for e in ev)
    st = r.status()
    assert all(st["start_ns"] <= e["t_ns"] <= st["end_ns"] for e in ev)
    # The scripted order: target before descent, descent before the hold, hold before the collision.
    first = {k: next(e["t_ns"] for e in ev if e["kind"] == k) for k in ("target_selected", "descent_started", "hold", "collision")}
    assert first["target_selected"] < first["descent_started"] < first["hold"] < first["collision"]


def test_replay_link_is_read_only_and_reports_the_drone_alive(replayer):
    r, _clock, _wl = replayer
    alive = []
    r.link.watch_liveliness("sewerdrone/*/alive/**", lambda k, a: alive.append((k, a)))
    assert alive == [("sewerdrone/sim1/alive/replay", True)]
    with pytest.raises(LinkError):
        r.link.publish(m.key("sim1", m.Keys.COMMAND), m.Command("r", "op", m.CommandName.ABORT))
    with pytest.raises(LinkError, match="disabled"):
        r.link.request(m.key("sim1", m.Keys.COMMAND), m.Command("r", "op", m.CommandName.ABORT))
    r.link.declare_token("sewerdrone/sim1/alive/groundstation").close()  # a no-op, not an error


def test_replay_follows_a_log_still_being_written(tmp_path, make_log):
    from groundstation.logs.writer import LogWriter
    from evaluation.synth_logs import synthetic_mission

    path = tmp_path / "growing.mcap"
    items = list(synthetic_mission(SynthParams(duration_s=6.0, seed=5)))
    half = len(items) // 2
    w = LogWriter(path)
    for key, msg, t in items[:half]:
        w.write(key, m.encode(msg), receive_ns=t, msg=msg)
    w.flush()
    clock = FakeClock()
    r = Replayer(path, clock=clock, start_thread=False, poll_s=0.1)
    try:
        got = []
        r.link.subscribe_raw("sewerdrone/**", lambda k, p: got.append(p))
        st = r.status()
        assert st["following"] and not st["live"] and st["messages"] == half
        r.play()
        _run(r, clock, dt=0.01, until_s=st["end_ns"] / 1e9 - st["start_ns"] / 1e9 + 1.0)
        assert r.status()["playing"]  # waiting at the end of a growing log, not stopped
        n_first = len(got)
        for key, msg, t in items[half:]:
            w.write(key, m.encode(msg), receive_ns=t, msg=msg)
        w.close()
        _run(r, clock, dt=0.01, until_s=60.0)
        st = r.status()
        assert not st["following"] and st["messages"] == len(items)
        assert n_first > 0 and len(got) > n_first
    finally:
        r.close()


def test_background_thread_plays(mission_log):
    from sewerdrone.link import wait_for

    with Replayer(mission_log.path) as r:
        got = []
        r.link.subscribe_raw("sewerdrone/**", lambda k, p: got.append(k))
        r.set_speed(16.0)
        r.play()
        assert wait_for(lambda: len(got) > 50, timeout_s=20.0)
        r.pause()
        assert not r.status()["playing"]
