"""The mission evaluation: the lockstep pieces (bridge pump on an injected clock), the harness's
scene, fault driving and totals, and one full mission in the simulator (slow)."""

from __future__ import annotations

import argparse
import json
import math
import socket
import threading

import numpy as np
import pytest

from sewerdrone.messages import MissionStateName as S
from evaluation import evaluate


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_bridge_pump_runs_on_the_injected_clock_without_threads():
    from onboard.mavlink_bridge import MavlinkBridge
    from sim.autopilot import AutopilotParams, SimAutopilot
    from sim.vehicle import Quadrotor

    port = free_udp_port()
    t = [100.0]
    vehicle = Quadrotor(seed=1)
    ap = SimAutopilot(vehicle, f"udpout:127.0.0.1:{port}", settings=AutopilotParams(estimator_init_s=0.5))
    bridge = MavlinkBridge(f"udpin:127.0.0.1:{port}", clock=lambda: t[0], stamp_clock_ns=lambda: int(t[0] * 1e9), threaded=False)
    result = {}
    th = threading.Thread(target=lambda: result.setdefault("loss", bridge.connect(timeout_s=20.0)), daemon=True)
    try:
        th.start()
        sim_t = 0.0
        for _ in range(400):  # 4 simulated seconds, as fast as the CPU goes
            vehicle.step(0.01, ground_z_m=0.0, in_shaft=False)
            sim_t += 0.01
            t[0] = 100.0 + sim_t
            ap.update(sim_t)
            bridge.pump()
            if "loss" in result and bridge.setpoints_sent > 50:
                break
        th.join(5)
        assert "loss" in result and bridge.connected
        assert not [x for x in bridge._threads if x.is_alive()]  # no rx/tx threads in lockstep
        n0 = bridge.setpoints_sent
        for _ in range(100):  # one simulated second more: 25 setpoints at 25 Hz by the injected clock
            vehicle.step(0.01, ground_z_m=0.0, in_shaft=False)
            sim_t += 0.01
            t[0] = 100.0 + sim_t
            ap.update(sim_t)
            bridge.pump()
        assert 23 <= bridge.setpoints_sent - n0 <= 27
        st = bridge.state()
        assert st.header.stamp_ns == int(t[0] * 1e9)  # VehicleState stamped by the injected clock
        assert st.heartbeat_age_s < 1.5
    finally:
        bridge.close()
        ap.close()


def test_scene_world_has_the_scene_shaft_and_no_distractor_on_it():
    from evaluation.descent_montecarlo import random_scene

    for seed in range(5):
        scene = random_scene(np.random.default_rng(seed))
        world = evaluate.scene_world(scene, seed)
        (shaft,) = world.shafts
        assert shaft.center_xy_m == pytest.approx(scene.axis_xy_m)
        assert shaft.depth_m == pytest.approx(scene.depth_m)
        assert world.floor_z_at(*scene.axis_xy_m) == pytest.approx(-scene.depth_m, abs=0.2)
        assert (shaft.ladder is None) == (scene.ladder_bearing_rad is None)
        for d in world.distractors:
            assert math.dist(d.center_xy_m, scene.axis_xy_m) > shaft.max_radius_m + d.diameter_m / 2


def _result(**kw) -> evaluate.MissionResult:
    base = dict(
        seed=1, success=True, reason="ok", final_state="LANDED", reached_bottom=True, landed=True, hovering_in_open=False,
        collisions=0, collision_surfaces=(), goal_error_m=0.05, lateral_rms_m=0.02, lateral_max_m=0.06,
        min_clearance_m=0.05, time_s=100.0, wall_s=30.0, shaft_depth_m=6.0, radius_m=0.3, varying=False, ladder=True,
        drift=False, start_to_shaft_m=(3.0, 1.0), states=("LANDED",),
    )
    base.update(kw)
    return evaluate.MissionResult(**base)


def test_summary_fields_and_unsafe_outcomes():
    rs = [
        _result(),
        _result(seed=2, success=False, collisions=1, collision_surfaces=("wall:target",), lateral_max_m=0.2, fault="gs_loss"),
        _result(seed=3, success=False, final_state="HOLD", landed=False, hovering_in_open=True, fault="gs_loss"),
        _result(seed=4, success=False, final_state="DESCEND", landed=False, goal_error_m=math.nan, fault="tof_freeze"),
    ]
    s = evaluate.summarize(rs)
    for k in ("missions", "success_rate", "collisions", "goal_error_p95_m", "lateral_rms_m", "lateral_max_m", "unsafe_outcomes"):
        assert k in s
    assert s["missions"] == 4 and s["success_rate"] == 0.25 and s["collisions"] == 1
    assert s["lateral_max_m"] == 0.2
    assert s["unsafe_outcomes"] == 2  # the contact and the one left in the shaft; hovering in the open is safe
    assert s["faults"]["gs_loss"]["missions"] == 2 and s["faults"]["gs_loss"]["hovering_in_open"] == 1
    assert s["faults"]["tof_freeze"]["final_states"] == {"DESCEND": 1}
    json.dumps(s)


class _FakeFault:
    name = "fake"
    trigger_state = S.APPROACH
    trigger_time_s = 1.0
    duration_s = 2.0

    def __init__(self):
        self.calls = []

    def start(self, h):
        self.calls.append(("start", h.now_s))

    def stop(self, h):
        self.calls.append(("stop", h.now_s))


class _Clock:
    def __init__(self):
        self.sim_time_s = 0.0


def test_fault_starts_after_its_state_and_stops_after_its_duration():
    h = evaluate.MissionHarness.__new__(evaluate.MissionHarness)
    h.runner, h._t0 = _Clock(), 0.0
    h.onboard = argparse.Namespace(mission=argparse.Namespace(state=S.APPROACH))
    f = _FakeFault()
    entered = {S.TAKEOFF: 0.0}
    started = stopped = None
    for i in range(1000):
        h.runner.sim_time_s = i * 0.05
        if i == 100:
            entered[S.APPROACH] = h.now_s  # APPROACH entered at 5 s
        started, stopped = h._drive_fault(f, entered, started, stopped)
    assert [c[0] for c in f.calls] == ["start", "stop"]
    assert f.calls[0][1] == pytest.approx(6.0, abs=0.06) and f.calls[1][1] == pytest.approx(8.0, abs=0.06)


def test_cli_rejects_bad_counts():
    p = argparse.ArgumentParser()
    evaluate.configure(p)
    assert evaluate.run(p.parse_args(["--missions", "0"])) == 2
    assert evaluate.run(p.parse_args(["--jobs", "0"])) == 2


@pytest.mark.slow
def test_one_full_mission_lands_after_the_floor_without_contact(tmp_path, capsys):
    p = argparse.ArgumentParser()
    evaluate.configure(p)
    rc = evaluate.run(p.parse_args(["--missions", "1", "--seed", "3", "--json", "--out", str(tmp_path), "--plots", "1"]))
    out = json.loads(capsys.readouterr().out)
    for k in ("missions", "success_rate", "collisions", "goal_error_p95_m", "lateral_rms_m", "lateral_max_m"):
        assert k in out
    run = out["runs"][0]
    assert rc == 0 and out["success_rate"] == 1.0, run["reason"]
    assert out["collisions"] == 0
    assert run["reached_bottom"] and run["final_state"] == "LANDED"
    assert out["goal_error_p95_m"] < 0.3
    assert 0 < out["lateral_max_m"] < 0.3
    assert any(f.endswith(".png") for f in out["figures"]) and (tmp_path / "descent_path_0.png").exists()
