"""Re-run during a replay, the replay command serving the page, and recording from real Zenoh."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from sewerdrone import messages as m
from sewerdrone.link import wait_for

from groundstation.logs.replay import Replayer
from groundstation.logs.rerun import RerunFeeder, rerun_log


def test_headless_descent_rerun_compares_with_the_logged_plans(mission_log):
    s = rerun_log(mission_log.path, "descent")
    assert s, s.reason
    n_depth = sum(1 for k, _p, _t in mission_log.items if k.endswith(m.Keys.TOF_DEPTH))
    assert s.frames + s.skipped == n_depth and s.frames > 0
    assert s.old_results == sum(1 for k, _p, _t in mission_log.items if k.endswith(m.Keys.DESCENT_PLAN))
    assert s.both_found + s.only_old == s.old_found
    with pytest.raises(ValueError, match="which"):
        rerun_log(mission_log.path, "everything")


def test_live_rerun_publishes_beside_the_logged_drone(mission_log):
    clock_t = [0.0]
    r = Replayer(mission_log.path, clock=lambda: clock_t[0], start_thread=False)
    feeder = RerunFeeder(r.link, "descent")
    try:
        alive, plans, frames = [], [], []
        r.link.watch_liveliness("sewerdrone/*/alive/**", lambda k, a: alive.append(k))
        r.link.subscribe(m.key("sim1-rerun", m.Keys.DESCENT_PLAN), lambda k, p: plans.append(p))
        r.link.subscribe(m.key("sim1-rerun", m.Keys.TOF_DEPTH), lambda k, p: frames.append(p))
        st = r.status()
        r.seek(st["start_ns"] + int(0.6 * (st["end_ns"] - st["start_ns"])))
        r.play()
        for _ in range(100):
            clock_t[0] += 0.02
            r.pump()
        assert wait_for(lambda: len(plans) > 0, timeout_s=20.0)
        assert frames  # the frames are mirrored for the page
        assert "sewerdrone/sim1-rerun/alive/replay" in alive
        assert {p.header.stamp_ns for p in plans} <= {f.header.stamp_ns for f in frames}
    finally:
        feeder.close()
        r.close()


def test_replay_command_serves_the_page_and_its_controls(mission_log, tmp_path):
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[3]))
    proc = subprocess.Popen(
        [sys.executable, "-m", "sewerdrone.cli", "replay", str(mission_log.path), "--port", "0", "--no-3d", "--paused"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True,
    )
    try:
        url = None
        deadline = time.monotonic() + 60
        while url is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            hit = re.search(r"Ground station: (http://\S+)", line)
            url = hit.group(1) if hit else None
        assert url, proc.stderr.read() if proc.poll() is not None else "no URL announced"
        base, token = url.split("/?token=")
        req = urllib.request.Request(base + "/api/replay/status", headers={"Authorization": f"Bearer {token}"})
        st = json.loads(urllib.request.urlopen(req, timeout=10).read())
        assert st["playing"] is False and int(st["end_ns"]) > int(st["start_ns"])
        assert st["drone_ids"] == ["sim1"]
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_replay_command_refuses_a_missing_or_bad_log(tmp_path, capsys):
    from sewerdrone.cli import main

    assert main(["replay", str(tmp_path / "none.mcap")]) == 2
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not mcap at all")
    assert main(["replay", str(bad)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err


def test_recorder_on_a_real_zenoh_link(tmp_path, zenoh_settings):
    from dataclasses import replace

    from sewerdrone.link import ZenohLink

    from groundstation.logs.recorder import MissionRecorder

    ep = zenoh_settings.listen[0]
    rec_link = ZenohLink(zenoh_settings)
    pub_link = ZenohLink(replace(zenoh_settings, listen=(ep.rsplit(":", 1)[0] + ":0",), connect=(ep,)))
    path = tmp_path / "zenoh.mcap"
    rec = MissionRecorder(path)
    try:
        rec.attach(rec_link)
        key = m.key("z1", m.Keys.VEHICLE_STATE)
        sent = []
        deadline = time.monotonic() + 20
        i = 0
        while rec.stats.messages + rec.backlog < 20 and time.monotonic() < deadline:
            msg = m.VehicleState(m.Header(time.time_ns(), "map", i), (float(i), 0.0, 2.0), (0.0, 0.0, 0.0),
                                 (1.0, 0.0, 0.0, 0.0), True, "OFFBOARD", False, True, 0.1, 90.0)
            pub_link.publish(key, msg)
            sent.append(m.encode(msg))
            i += 1
            time.sleep(0.02)
        assert rec.flush(timeout_s=5.0)
    finally:
        rec.close()
        pub_link.close()
        rec_link.close()
    from groundstation.logs.index import LogIndex

    with LogIndex(path) as idx:
        got = [idx.read(i)[2] for i in range(len(idx))]
    assert len(got) >= 20 and set(got) <= set(sent)  # bit-exact payloads
