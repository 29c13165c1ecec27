"""``sewerdrone evaluate --autopilot``: the missions against an external autopilot (PX4 SITL).

Unit tests: the command line's checks, a silent URL fails fast with a clear error, the scene is
placed at the vehicle's pose, the MAVLink tee relays both ways. The end-to-end test flies one mission
against ``sewerdrone sim --autopilot-only`` in a separate process (the stand-in for PX4 SITL with SIH).
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import time

import numpy as np
import pytest

from evaluation import evaluate
from tests.conftest import free_port


def _parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    evaluate.configure(p)
    return p.parse_args(list(argv))


def test_autopilot_refuses_parallel_jobs_faults_and_drift(capsys):
    assert evaluate.run(_parse("--autopilot", "udpin:127.0.0.1:1", "--jobs", "2")) == 2
    assert "--jobs must be 1" in capsys.readouterr().err
    assert evaluate.run(_parse("--autopilot", "udpin:127.0.0.1:1", "--faults")) == 2
    assert "--faults" in capsys.readouterr().err
    assert evaluate.run(_parse("--autopilot", "udpin:127.0.0.1:1", "--drift")) == 2
    assert "--drift" in capsys.readouterr().err
    assert evaluate.run(_parse("--autopilot", "udpin:127.0.0.1:1", "--vehicle-params", "identify.json")) == 2
    assert "--vehicle-params" in capsys.readouterr().err


def test_autopilot_refuses_one_url_for_both_streams_and_a_shallow_offset(capsys):
    url = "udpin:0.0.0.0:14540"
    assert evaluate.run(_parse("--autopilot", url, "--autopilot-state", url)) == 2
    assert "own MAVLink stream" in capsys.readouterr().err
    assert evaluate.run(_parse("--autopilot", "udpin:127.0.0.1:1", "--autopilot-state", "udpin:127.0.0.1:2",
                               "--world-offset-z", "5", "--depth-range", "4.5", "8")) == 2
    assert "below the deepest floor" in capsys.readouterr().err
    assert evaluate.run(_parse("--autopilot", "nonsense")) == 2
    assert "pymavlink URL" in capsys.readouterr().err


def test_the_stand_in_takes_no_scene_or_fast_mode(capsys):
    from sim import cli

    p = argparse.ArgumentParser()
    cli.configure(p)
    assert cli.run(p.parse_args(["--autopilot-only", "--fast"])) == 2
    assert "--autopilot-only" in capsys.readouterr().err
    assert cli.run(p.parse_args(["--autopilot-only", "--gcs-mavlink", "udpin:0.0.0.0:14550"])) == 2
    assert "udpout:HOST:PORT" in capsys.readouterr().err
    assert cli.run(p.parse_args(["--external-autopilot", "udpin:127.0.0.1:1", "--gcs-mavlink", "udpout:127.0.0.1:2"])) == 2
    assert "with --external-autopilot there is none" in capsys.readouterr().err


def test_start_and_depth_ranges_are_checked():
    with pytest.raises(ValueError, match="start_x_range_m"):
        evaluate.EvalSettings(start_x_range_m=(0.2, 3.0))
    with pytest.raises(ValueError, match="min ≤ max"):
        evaluate.EvalSettings(depth_range_m=(6.0, 5.0))
    s = evaluate.EvalSettings(depth_range_m=(4.5, 4.5), start_x_range_m=(1.5, 1.5), start_y_range_m=(0.0, 0.0))
    scene = evaluate.mission_scene(np.random.default_rng(1), 1, s)
    assert scene.depth_m == 4.5 and scene.axis_xy_m == (1.5, 0.0)
    # the defaults keep the lockstep missions' scenes as they were
    from evaluation.descent_montecarlo import random_scene

    assert evaluate.mission_scene(np.random.default_rng(9), 9, evaluate.EvalSettings()) == random_scene(np.random.default_rng(9))


def test_a_silent_autopilot_url_fails_fast_with_a_clear_error(capsys):
    a, b = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    t0 = time.monotonic()
    rc = evaluate.run(_parse("--missions", "1", "--autopilot", f"udpin:127.0.0.1:{a}",
                             "--autopilot-state", f"udpin:127.0.0.1:{b}", "--connect-timeout", "0.5"))
    assert time.monotonic() - t0 < 10.0
    err = capsys.readouterr().err
    assert rc == 1
    assert f"no autopilot heartbeat on udpin:127.0.0.1:{b}" in err


def test_the_scene_is_placed_at_the_vehicle_turned_to_its_heading():
    from sim.world import Ladder, Shaft, World

    w = World(shafts=(Shaft(name="t", center_xy_m=(2.0, 0.0), depth_m=4.5, radius_profile=((0.0, 0.35),), ladder=Ladder(bearing_rad=0.0)),))
    placed = evaluate.placed_world(w, (10.0, -3.0), math.pi / 2)
    sh = placed.shafts[0]
    assert sh.center_xy_m == pytest.approx((10.0, -1.0))  # 2 m ahead of a vehicle facing +y
    assert sh.ladder.bearing_rad == pytest.approx(math.pi / 2)
    assert placed.shaft_at(10.0, -1.0) is not None and placed.shaft_at(12.0, -3.0) is None


def test_the_mavlink_tee_relays_the_autopilot_to_every_link_and_back():
    from sim.runner import MavlinkTee

    pa, pb = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    la, lb = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    la.bind(("127.0.0.1", pa))
    lb.bind(("127.0.0.1", pb))
    la.settimeout(1.0)
    lb.settimeout(1.0)
    tee = MavlinkTee([f"udpout:127.0.0.1:{pa}", f"udpout:127.0.0.1:{pb}"])
    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap.settimeout(1.0)
    try:
        port = int(tee.autopilot_url.rsplit(":", 1)[1])
        ap.sendto(b"telemetry", ("127.0.0.1", port))
        time.sleep(0.05)
        tee.pump()
        got_a, _ = la.recvfrom(100)
        got_b, addr_b = lb.recvfrom(100)  # from the tee's socket of that link (as PX4's 18570 → 14550)
        assert got_a == got_b == b"telemetry"
        lb.sendto(b"command", addr_b)
        time.sleep(0.05)
        tee.pump()
        assert ap.recvfrom(100)[0] == b"command"
    finally:
        tee.close()
        for s in (la, lb, ap):
            s.close()
    with pytest.raises(Exception, match="udpout:HOST:PORT"):
        MavlinkTee(["udpin:0.0.0.0:14540"])


def _standin(a: int, b: int, **kw):
    """The PX4 stand-in of ``sewerdrone sim --autopilot-only`` in this process, stepping in real time."""
    import threading

    from sewerdrone.link import InMemoryLink
    from sim.runner import SimRunner, SimSettings
    from sim.world import World

    settings = SimSettings(mavlink_url=f"udpout:127.0.0.1:{a}", gcs_mavlink_url=f"udpout:127.0.0.1:{b}", send_hil_state=True,
                           tracking_rate_hz=0.0, tof_rate_hz=0.0, truth_rate_hz=0.0, **kw)
    runner = SimRunner(World(shafts=()), InMemoryLink(), "standin", settings=settings)
    thread = threading.Thread(target=runner.run, kwargs={"realtime": True}, daemon=True)
    return runner, thread


def test_a_refused_take_off_stops_the_evaluation_with_the_reason():
    a, b = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    runner, thread = _standin(a, b, estimator_init_s=0.5)
    runner.vehicle.set_battery_fraction(0.2)  # below the mission's 30 % for a take-off
    thread.start()
    ext = evaluate.ExternalSettings(autopilot_url=f"udpin:127.0.0.1:{a}", state_url=f"udpin:127.0.0.1:{b}", connect_timeout_s=5.0)
    t0 = time.monotonic()
    try:
        with pytest.raises(evaluate.ExternalAutopilotError, match="refused the take-off.*batter"):
            evaluate.evaluate_external(1, 0, evaluate.EvalSettings(depth_range_m=(4.5, 4.5)), ext)
    finally:
        runner.stop()
        thread.join(timeout=5)
        runner.close()
    assert time.monotonic() - t0 < 20.0
    assert not runner.autopilot.armed


def test_a_silent_offboard_link_fails_fast_naming_the_bridges_url():
    a, b, silent = (free_port(socket.SOCK_DGRAM) for _ in range(3))
    runner, thread = _standin(a, b, estimator_init_s=0.5)  # its offboard link goes to a, nobody listens on silent
    thread.start()
    ext = evaluate.ExternalSettings(autopilot_url=f"udpin:127.0.0.1:{silent}", state_url=f"udpin:127.0.0.1:{b}", connect_timeout_s=1.0)
    t0 = time.monotonic()
    try:
        with pytest.raises(evaluate.ExternalAutopilotError, match=f"no autopilot heartbeat on udpin:127.0.0.1:{silent} within"):
            evaluate.evaluate_external(1, 0, evaluate.EvalSettings(depth_range_m=(4.5, 4.5)), ext)
    finally:
        runner.stop()
        thread.join(timeout=5)
        runner.close()
    assert time.monotonic() - t0 < 10.0


def test_a_refused_arming_names_px4s_reason():
    from types import SimpleNamespace

    from sewerdrone.messages import MissionStateName as S

    h = evaluate.ExternalMissionHarness.__new__(evaluate.ExternalMissionHarness)
    h.ext = evaluate.ExternalSettings()
    h.takeoff_attempts = 1
    h.onboard = SimpleNamespace(mission=SimpleNamespace(reason="arming failed: arm denied (result DENIED): Arming denied: battery level too low"))
    h._check_arming(S.ARMING)  # still trying: fine
    with pytest.raises(evaluate.ExternalAutopilotError, match="refused to arm: .*Arming denied: battery level too low"):
        h._check_arming(S.IDLE)


@pytest.mark.slow
def test_one_mission_against_the_px4_stand_in_in_another_process(tmp_path, capsys, px4_stand_in):
    """A 4.5 m shaft 1.5 m ahead, flown in real time against ``sewerdrone sim --autopilot-only``."""
    a, b = px4_stand_in
    rc = evaluate.run(_parse(
        "--missions", "1", "--seed", "3", "--json", "--out", str(tmp_path), "--plots", "1",
        "--autopilot", f"udpin:127.0.0.1:{a}", "--autopilot-state", f"udpin:127.0.0.1:{b}",
        "--depth-range", "4.5", "4.5", "--start-x-range", "1.5", "1.5", "--start-y-range", "0", "0",
        "--max-time", "240", "--record", str(tmp_path / "px4.mcap"),
    ))
    out = json.loads(capsys.readouterr().out)
    run = out["runs"][0]
    assert rc == 0 and out["success_rate"] == 1.0, run["reason"]
    assert out["collisions"] == 0 and run["collision_surfaces"] == []
    assert run["reached_bottom"] and run["final_state"] == "LANDED" and run["landed"]
    assert run["shaft_depth_m"] == 4.5 and run["world_offset_z_m"] == pytest.approx(5.5)
    assert run["autopilot"].startswith("PX4 system 1 at udpin:127.0.0.1:")
    assert list(out["autopilots"].values()) == [[run["seed"]]]
    assert 0 < out["lateral_max_m"] < 0.3
    assert run["time_s"] > 30.0  # real time: take-off from PX4's ground 5.5 m below the street and back
    # --record: the mission's log against the external autopilot holds the simulator's truth, and the report opens it
    from groundstation.logs.index import LogIndex
    from groundstation.logs.report import build_report

    with LogIndex(tmp_path / "px4.mcap") as idx:
        topics = {ch.topic for ch in idx.channels.values()}
    assert "sewerdrone/eval/sim/truth" in topics and "sewerdrone/eval/mission/state" in topics, sorted(topics)
    rep = build_report(tmp_path / "px4.mcap", tmp_path / "px4.html")
    assert rep, rep.reason
