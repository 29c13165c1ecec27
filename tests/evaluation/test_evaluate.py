"""The mission evaluation: the lockstep pieces (bridge pump on an injected clock), the harness's
scene, fault driving and totals, and one full mission in the simulator (slow)."""

from __future__ import annotations

import argparse
import json
import math
import socket
import threading
import time
from types import SimpleNamespace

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
    # CPU per simulated second over the missions whose CPU time is known
    rows = [dict(r.to_dict(), cpu_s=c, time_s=t) for r, (c, t) in zip(rs, [(10.0, 100.0), (math.nan, 50.0), (20.0, 100.0), (6.0, 0.0)])]
    assert evaluate.summarize(rows)["cpu_s_per_sim_s"] == pytest.approx(0.15)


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


def test_the_first_step_waits_for_the_bridge_socket_so_the_first_heartbeat_is_not_lost(caplog):
    # the bridge's connect thread opens its socket some wall time after start; the simulated autopilot's
    # first HEARTBEAT goes out at the first step, so the harness must not step before the socket is there
    opened = threading.Event()
    threading.Timer(0.15, opened.set).start()
    h = evaluate.MissionHarness.__new__(evaluate.MissionHarness)
    h.udp = SimpleNamespace(attached=False)

    def attach():
        if opened.is_set():
            h.udp.attached = True

    h._attach_udp = attach
    t0 = time.monotonic()
    h._await_bridge_socket(timeout_s=5.0)
    assert h.udp.attached and time.monotonic() - t0 >= 0.14
    h.udp = SimpleNamespace(attached=False)
    h._attach_udp = lambda: None  # a socket that never opens: the wait ends, with a warning
    h._await_bridge_socket(timeout_s=0.1)
    assert not h.udp.attached and "opened no MAVLink socket" in caplog.text
    h.udp = None  # no ledger (an external autopilot): nothing to wait for
    h._await_bridge_socket(timeout_s=5.0)


def test_cli_rejects_bad_counts():
    p = argparse.ArgumentParser()
    evaluate.configure(p)
    assert evaluate.run(p.parse_args(["--missions", "0"])) == 2
    assert evaluate.run(p.parse_args(["--jobs", "0"])) == 2


@pytest.mark.slow
@pytest.mark.timeout(1200)  # one full mission: ~45 s of CPU, several minutes on a loaded machine
def test_one_full_field_mission_lands_back_home_and_its_log_opens(tmp_path, capsys):
    p = argparse.ArgumentParser()
    evaluate.configure(p)
    log_path = tmp_path / "mission.mcap"
    # mission i of an evaluation flies seed SEED + i: --seed S --missions 1 is the mission of seed S alone
    assert evaluate.mission_seeds(3, 1576890649) == [1576890649, 1576890650, 1576890651]
    rc = evaluate.run(p.parse_args(["--missions", "1", "--seed", "1576890651", "--json", "--out", str(tmp_path), "--plots", "1",
                                    "--record", str(log_path), "--no-progress"]))
    out = json.loads(capsys.readouterr().out)
    for k in ("profile", "missions", "success_rate", "collisions", "goal_error_p95_m", "lateral_rms_median_m",
              "lateral_max_p99_m", "outcomes", "cpu_s_per_mission_median", "cpu_s_per_sim_s", "cpu_model"):
        assert k in out
    run = out["runs"][0]
    assert out["profile"] == "field" and run["drift"] and run["seed"] == 1576890651
    assert rc == 0 and out["success_rate"] == 1.0, run["reason"]
    assert out["outcomes"]["success"] == 1 and run["outcome"] == "success"
    assert out["collisions"] == 0
    assert run["reached_bottom"] and run["climbed_out"] and run["final_state"] == "LANDED"
    assert run["landing_offset_m"] <= 0.5
    assert 1 <= run["operator_clicks"] <= 5 and not run["operator_gave_up"]
    assert run["detection_cpu_ms"] > 0 and run["descent_cpu_ms"] > 0  # the nodes' work took simulated time
    assert out["goal_error_p95_m"] < 0.3
    # over the opening the ToF camera's sightings took the goal onto the axis, its tilt measured away
    assert run["descent_goal_error_m"] < 0.04
    # scored in the drone's frame; the world's figure adds the estimate's drift since take-off (field: on)
    assert math.isfinite(run["goal_error_world_m"]) and run["goal_error_world_m"] != run["goal_error_m"]
    assert 0 < out["lateral_max_p99_m"] < 0.3
    for f in ("descent_path_0.png", "outcomes.png", "lateral_vs_depth.png", "goal_error.png", "missions.csv"):
        assert (tmp_path / f).exists(), f
    assert evaluate.read_table(tmp_path / "missions.csv")[0]["seed"] == run["seed"]
    # the mission's log: the replay's index and the report open it
    from groundstation.logs.report import build_report

    assert log_path.exists() and log_path.stat().st_size > 10_000
    rep = build_report(log_path, tmp_path / "report.html")
    assert rep, rep.reason
    assert (tmp_path / "report.html").exists()


# -- the person at the page -------------------------------------------------------------------------


def _infos():
    from sim import cameras

    return cameras.tracking_camera_info()


def test_click_lands_on_the_projected_centre_through_the_pages_undistortion():
    from evaluation.operator import click_pixel
    from onboard.detection.undistort import Undistorter
    from sewerdrone.geometry import T_map_base, back_project

    info = _infos()
    und = Undistorter(info)
    T = T_map_base(np.array([0.0, 0.0, 2.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    target = np.array([3.0, 0.5, 0.0])
    uv = click_pixel(target, T, info, info, und.K_undistorted)
    assert uv is not None
    # back through the undistorted pinhole camera onto the street: the same point
    import inspect

    sig = inspect.signature(back_project)
    assert "K" in sig.parameters or len(sig.parameters) >= 3
    from sewerdrone.geometry import invert_transform, transform_points

    T_opt = T @ info.T_base_optical_matrix()
    p = transform_points(invert_transform(T_opt), target.reshape(1, 3))[0]
    K = und.K_undistorted
    assert uv[0] == pytest.approx(K[0, 0] * p[0] / p[2] + K[0, 2], abs=0.5)
    assert uv[1] == pytest.approx(K[1, 1] * p[1] / p[2] + K[1, 2], abs=0.5)
    # behind the camera: not in view
    assert click_pixel(np.array([-3.0, 0.0, 0.0]), T, info, info, und.K_undistorted) is None


class _Reply:
    def __init__(self, accepted, reason="", goal=None):
        self.accepted, self.reason, self.goal_m, self.track_id = accepted, reason, goal, 1


class _FakeLink:
    def __init__(self, accept_after=None):
        self.requests = []
        self.accept_after = accept_after
        self.subs = {}

    def subscribe(self, k, cb):
        self.subs[k] = cb
        return argparse.Namespace(close=lambda: None)

    def request(self, k, req, timeout_s=1.0):
        self.requests.append(req)
        if self.accept_after is not None and len(self.requests) > self.accept_after:
            return _Reply(True, "ok", (3.0, 0.5, 0.0))
        return _Reply(False, "no manhole at this pixel")


def _operator(link, seed=0, **kw):
    from evaluation.operator import OperatorParams, PersonOperator
    from onboard.detection.undistort import Undistorter
    from sewerdrone import messages as m
    from sewerdrone.geometry import T_map_base

    info = _infos()
    T = T_map_base(np.array([0.0, 0.0, 2.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    op = PersonOperator(link, "d", (3.0, 0.5), info, lambda stamp: T, np.random.default_rng(seed), OperatorParams(**kw))
    op._on_info("", info)
    det = argparse.Namespace(K_undistorted=tuple(Undistorter(info).K_undistorted.ravel()))
    op._on_detections("", det)
    op._on_image("", argparse.Namespace(header=m.Header(stamp_ns=123)))
    return op


def test_pose_history_gives_the_nearest_pose_as_a_transform_however_it_was_added():
    from evaluation.operator import PoseHistory
    from sewerdrone.geometry import T_map_base

    h = PoseHistory(keep=3)
    q = np.array([math.cos(0.3), 0.0, 0.0, math.sin(0.3)])
    h.add(1_000_000_000, (np.array([1.0, 2.0, 3.0]), q))  # (position, orientation): made a transform when asked
    h.add(1_010_000_000, T_map_base([4.0, 5.0, 6.0], q))
    assert np.array_equal(h.at(1_000_000_000), T_map_base([1.0, 2.0, 3.0], q))
    assert np.array_equal(h.at(1_004_000_000), T_map_base([1.0, 2.0, 3.0], q))  # the nearest stamp
    assert np.array_equal(h.at(1_009_000_000), T_map_base([4.0, 5.0, 6.0], q))
    assert h.at(1_100_000_000) is None  # 90 ms from every pose kept
    for k in range(3):
        h.add(2_000_000_000 + k, (np.zeros(3), q))
    assert h.at(1_000_000_000) is None and len(h._d) == 3  # only the last ``keep``


def test_operator_clicks_the_pixel_after_a_reaction_time_and_gives_up_after_five_rejections():
    link = _FakeLink()
    op = _operator(link)
    t = 0.0
    while not op.done and t < 60:
        op.step(t, True)
        t += 0.05
    assert op.gave_up and op.accepted is None
    assert len(link.requests) == 5
    for r in link.requests:
        assert r.track_id == 0 and r.pixel_uv is not None and r.image_stamp_ns == 123  # the page's request
    times = [c["t_s"] for c in op.clicks]
    gaps = np.diff([0.0] + times)
    assert np.all(gaps >= 1.0 - 0.06) and np.all(gaps <= 3.0 + 0.06)  # reaction time 1–3 s
    # accepted on the third click: stops clicking
    link2 = _FakeLink(accept_after=2)
    op2 = _operator(link2, seed=1)
    t = 0.0
    while not op2.done and t < 60:
        op2.step(t, True)
        t += 0.05
    assert op2.accepted is not None and len(link2.requests) == 3 and not op2.gave_up
    # nothing happens while the mission does not wait for a target
    link3 = _FakeLink()
    op3 = _operator(link3)
    for i in range(200):
        op3.step(i * 0.05, False)
    assert not link3.requests


def test_the_person_clicks_in_search_after_waiting_for_the_drone_to_mark_a_manhole():
    from evaluation.operator import OperatorParams

    with pytest.raises(ValueError, match="search_patience_s"):
        OperatorParams(search_patience_s=-1.0)
    seen = []
    op = SimpleNamespace(clicks=[], accepted=None, gave_up=False, params=OperatorParams(search_patience_s=8.0),
                         step=lambda now, waiting: seen.append((now, waiting)))
    h = SimpleNamespace(_flown=True, operator=op, recorder=None, now_s=0.0, target_reply=None, _gave_up_sent=False)
    for t, st in ((10.0, S.SEARCH), (17.9, S.SEARCH), (18.0, S.SEARCH), (19.0, S.AWAIT_TARGET), (20.0, S.SEARCH), (27.0, S.SEARCH)):
        h.now_s = t
        evaluate.MissionHarness._people(h, st)
    # 8 s into SEARCH they look for the manhole they came for; AWAIT_TARGET at once; a new SEARCH waits again
    assert [w for _, w in seen] == [False, False, True, True, False, False]


def test_click_errors_have_the_hands_statistics():
    link = _FakeLink()
    errs, slips = [], 0
    for seed in range(400):
        op = _operator(link, seed=seed, max_clicks=1)
        t = 0.0
        while not op.done:
            op.step(t, True)
            t += 0.1
        c = op.clicks[0]
        e = np.subtract(c["pixel_uv"], c["aim_uv"])
        if c["slip"]:
            slips += 1
            assert 10.0 - 1e-9 <= np.hypot(*e) <= 20.0 + 1e-9
        else:
            errs.append(e)
    errs = np.asarray(errs)
    assert 0.05 < slips / 400 < 0.16
    assert 3.4 < errs.std() < 4.6


# -- outcomes, profiles, world effects -------------------------------------------------------------------


def test_outcome_classes():
    from evaluation.outcomes import Outcome, classify

    ok = dict(reached_bottom=True, climbed_out=True, landed=True, landing_offset_m=0.2)
    assert classify(**ok)[0] == Outcome.SUCCESS
    assert classify(**{**ok, "landing_offset_m": 0.7})[0] == Outcome.ABORTED_SAFELY
    assert classify(**ok, contacts=1, contact_surfaces=("wall:t",))[0] == Outcome.CONTACT
    assert classify(**ok, gave_up=True)[0] == Outcome.OPERATOR_GAVE_UP
    assert classify(**ok, error="boom")[0] == Outcome.ERROR
    assert classify(reached_bottom=True, timed_out=True, final_state="DESCEND")[0] == Outcome.TIMEOUT
    assert classify(reached_bottom=False, landed=True, landing_offset_m=0.1, final_state="LANDED")[0] == Outcome.ABORTED_SAFELY
    assert classify(reached_bottom=True, climbed_out=False, landed=False, safe_hover=False)[0] == Outcome.TIMEOUT


def test_profiles_and_calibration_error_within_bounds():
    from evaluation.profiles import Calibration, draw_calibration, perturbed_info, profile

    with pytest.raises(ValueError, match="profile must be one of"):
        profile("gentle")
    with pytest.raises(ValueError, match="profile"):
        evaluate.EvalSettings(profile="gentle")
    assert evaluate.EvalSettings().profile == "field" and evaluate.EvalSettings().drift_on
    assert not evaluate.EvalSettings(profile="ideal").drift_on
    assert draw_calibration(np.random.default_rng(0), profile("ideal")) == Calibration()
    info = _infos()
    for seed in range(20):
        c = draw_calibration(np.random.default_rng(seed), profile("field"))
        assert abs(c.tracking_focal - 1) <= 0.02 and abs(c.tof_focal - 1) <= 0.02
        assert max(map(abs, c.tracking_pp_px + c.tof_pp_px)) <= 3.0
        assert max(map(abs, c.tracking_rot_rad + c.tof_rot_rad)) <= math.radians(1.0)
        assert max(map(abs, c.tof_xyz_m)) <= 0.005
        pub = perturbed_info(info, c.tracking_focal, c.tracking_pp_px, c.tracking_rot_rad)
        K0, K1 = info.K_matrix(), pub.K_matrix()
        assert K1[0, 0] == pytest.approx(K0[0, 0] * c.tracking_focal) and K1[0, 2] == pytest.approx(K0[0, 2] + c.tracking_pp_px[0])
        R0, R1 = info.T_base_optical_matrix()[:3, :3], pub.T_base_optical_matrix()[:3, :3]
        ang = math.acos(max(-1.0, min(1.0, (np.trace(R0.T @ R1) - 1) / 2)))
        assert 0 < ang <= math.radians(1.0) * math.sqrt(3) + 1e-9


def test_field_scenes_ladders_and_near_distractors():
    from evaluation.descent_montecarlo import random_scene
    from evaluation.profiles import profile

    field, ideal = profile("field"), profile("ideal")
    near_counts = []
    for seed in range(30):
        base = random_scene(np.random.default_rng(seed))
        sc = evaluate.profile_scene(base, seed, field)
        assert sc.axis_xy_m == base.axis_xy_m and sc.depth_m == base.depth_m  # the same shaft in every profile
        if base.ladder_bearing_rad is not None:
            assert 0.10 <= sc.ladder_width_m <= 0.20 and 0.05 <= sc.ladder_protrusion_m <= 0.15
            si = evaluate.profile_scene(base, seed, ideal)
            assert si.ladder_width_m == 0.14 and si.ladder_protrusion_m == 0.10
        w = evaluate.scene_world(sc, seed, near_distractors=True)
        (shaft,) = w.shafts
        near = [d for d in w.distractors if 1.0 <= math.dist(d.center_xy_m, sc.axis_xy_m) <= 3.0]
        near_counts.append(len(near))
        for d in w.distractors:
            assert math.dist(d.center_xy_m, sc.axis_xy_m) > shaft.max_radius_m + d.diameter_m / 2
    assert min(near_counts) >= 2
    assert any(d.kind == "closed_cover" and 0.6 <= d.diameter_m <= 0.8
               for seed in range(10) for d in evaluate.scene_world(random_scene(np.random.default_rng(seed)), seed, near_distractors=True).distractors)


def test_node_latency_holds_outputs_until_the_work_is_done():
    from evaluation.profiles import DelayedDescent, NodeLatency

    published = []

    class Link:
        def publish(self, k, msg, **kw):
            published.append((k, msg))

    class Node:
        def __init__(self):
            self.link = Link()
            self.plan = None

        def latest_plan(self):
            return self.plan

        def latest_shaft(self):
            return None

        def process_pending(self):
            t = time.thread_time()
            while time.thread_time() - t < 0.02:  # 20 ms of CPU
                pass
            self.plan = "plan"
            self.link.publish("k/plan", "plan")
            return "plan"

    node = Node()
    delayed = DelayedDescent(node)
    gate = NodeLatency(node, enabled=True, descent=delayed)
    gate.run(10.0, node.process_pending)
    assert published == [] and delayed.latest_plan() is None  # still working (simulated)
    assert gate.cpu_s[0] >= 0.019
    gate.run(10.001, node.process_pending)  # busy: not run again
    assert len(gate.cpu_s) == 1
    gate.poll(10.0 + gate.cpu_s[0] + 1e-6)
    assert published == [("k/plan", "plan")] and delayed.latest_plan() == "plan"
    # zero-time (ideal): at once
    published.clear()
    node2 = Node()
    d2 = DelayedDescent(node2)
    NodeLatency(node2, enabled=False, descent=d2).run(0.0, node2.process_pending)
    assert published == [("k/plan", "plan")] and d2.latest_plan() == "plan"


def test_latency_model_draws_the_measured_quantiles_and_the_gate_uses_it():
    from evaluation.profiles import DESCENT_CPU_MS_Q, LATENCY_Q, LatencyModel, NodeLatency, latency_summary

    m = LatencyModel(DESCENT_CPU_MS_Q, np.random.default_rng(5))
    raw = [m.draw() for _ in range(4000)]
    draws = np.array(raw) * 1e3
    assert np.percentile(draws, 50) == pytest.approx(np.interp(0.5, LATENCY_Q, DESCENT_CPU_MS_Q), abs=0.15)
    assert np.percentile(draws, 95) == pytest.approx(np.interp(0.95, LATENCY_Q, DESCENT_CPU_MS_Q), abs=0.3)
    assert DESCENT_CPU_MS_Q[0] <= draws.min() and draws.max() <= DESCENT_CPU_MS_Q[-1]
    again = LatencyModel(DESCENT_CPU_MS_Q, np.random.default_rng(5))
    assert [again.draw() for _ in range(4000)] == raw  # seeded: the same draws
    for bad in ((1.0, 2.0), (3.0, 2.0) + (4.0,) * 8, (-1.0,) + (1.0,) * 9):
        with pytest.raises(ValueError, match="q_ms"):
            LatencyModel(bad, np.random.default_rng(0))
    summary = latency_summary([0.002, 0.004, 0.006], DESCENT_CPU_MS_Q)
    assert summary["frames"] == 3 and summary["median"] == pytest.approx(4.0)

    published = []

    class Node:
        link = SimpleNamespace(publish=lambda k, msg, **kw: published.append(msg))

        def process_pending(self):
            self.link.publish("k", "out")
            return True

    class Fixed:
        def draw(self):
            return 0.25

    gate = NodeLatency(Node(), enabled=True, model=Fixed())
    gate.run(1.0, gate.node.process_pending)
    gate.poll(1.249)
    assert published == []  # the model's 250 ms, not the few µs of CPU the frame took
    gate.poll(1.25)
    assert published == ["out"] and gate.cpu_s[0] < 0.25

    class Idle(Node):  # no frame waiting: its bookkeeping runs, nothing is timed or held
        calls = 0

        def has_pending(self):
            return False

        def process_pending(self):
            self.calls += 1
            return False

    idle = NodeLatency(Idle(), enabled=True, model=Fixed())
    idle.run(2.0, idle.node.process_pending)
    assert idle.node.calls == 1 and idle.cpu_s == [] and idle._busy_until < 2.0


def test_prop_wash_pulls_towards_the_near_wall_and_conserves_mass():
    from sim.propwash import PropWash
    from sim.world import Shaft, World

    w = World(shafts=(Shaft("s", (2.0, 0.0), 6.0, ((0.0, 0.30),)),))
    wash = PropWash(w, seed=1)
    u, a0, sigma = wash.flow(0.30, 0.0)
    assert a0 == 0.0 and sigma > 0
    # mass conservation: the returning flow's flux equals the discs' flux
    P = wash.params
    assert u * (math.pi * 0.3**2 - wash.footprint_area_m2) == pytest.approx(P.disc_area_m2 * P.induced_velocity_m_s)
    a_small, a_big = wash.flow(0.30, 0.02)[1], wash.flow(0.30, 0.05)[1]
    assert 0 < a_small < a_big
    assert wash.flow(0.40, 0.05)[1] < a_big  # a wider shaft pulls less
    # above the street or outside the shaft: nothing
    assert not np.any(wash(np.array([2.0, 0.0, 1.0]), 0.0))
    assert not np.any(wash(np.array([0.0, 0.0, 0.11]), 0.01))
    # inside, off the axis towards +x: mean pull towards +x
    acc = np.array([wash(np.array([2.05, 0.0, -2.0]), 0.02 + i * 0.01) for i in range(3000)])
    assert acc[:, 0].mean() == pytest.approx(a_big, abs=0.02) and abs(acc[:, 1].mean()) < 0.02
    assert acc[:, 2].max() == 0.0


def test_sensor_effects():
    from sim.sensor_effects import ExposureSteps, motion_blur_px, multipath, wet_floor

    assert motion_blur_px(300.0, 0.008, 1.0, 0.0, 2.0) == pytest.approx(2.4)
    assert motion_blur_px(300.0, 0.008, 0.0, 1.0, 2.0) == pytest.approx(1.2)
    with pytest.raises(ValueError, match="exposure_s"):
        motion_blur_px(300.0, 0.0, 1.0, 1.0, 2.0)
    ex = ExposureSteps(np.random.default_rng(0))
    vals = [ex.factor(t * 0.1) for t in range(600)]
    assert 0.5 <= min(vals) and max(vals) <= 1.8 and len(set(vals)) >= 8  # steps, held in between
    assert sum(a != b for a, b in zip(vals, vals[1:])) <= 60 / 2 + 1
    # a floor (3 m) beside a wall (1 m): the floor next to the wall reads farther, at most 3 cm
    d = np.full((40, 40), 3.0, np.float32)
    d[:, :10] = 1.0
    d[0, 0] = np.nan
    mp = multipath(d)
    assert np.isnan(mp[0, 0])
    assert mp[20, 12] == pytest.approx(3.03, abs=1e-5) and mp[20, 30] == pytest.approx(3.0)
    assert np.all(mp[:, 1:10][np.isfinite(mp[:, 1:10])] == 1.0)
    wf = wet_floor(d, np.random.default_rng(0))
    floor = d >= 2.95
    dropped = np.isnan(wf) & floor
    assert 0.2 < dropped.sum() / floor.sum() < 0.4
    assert np.all(wf[~floor & np.isfinite(d)] == 1.0)
    assert np.nanmax(wf) > 3.1  # mirror returns
    flat = np.full((40, 40), 2.0, np.float32)
    assert np.array_equal(wet_floor(flat, np.random.default_rng(0)), flat)  # no floor in view


# -- many missions: shards, tables, Ray ----------------------------------------------------------------


def test_shards_partition_the_missions_and_tables_merge_into_one_summary(tmp_path):
    assert evaluate.parse_shard("2/4") == (2, 4)
    for bad in ("0/2", "3/2", "x", "1/0"):
        with pytest.raises(ValueError, match="shard"):
            evaluate.parse_shard(bad)
    seeds = evaluate.mission_seeds(10, 5)
    assert seeds == evaluate.mission_seeds(10, 5) and len(set(seeds)) == 10
    rs = [_result(seed=s, index=i, outcome="success", profile="field") for i, s in enumerate(seeds)]
    rs[3] = _result(seed=seeds[3], index=3, success=False, collisions=1, collision_surfaces=("wall:target",), outcome="contact",
                    profile="field", reason="1 contact(s): wall:target")
    whole = evaluate.summarize(rs)
    a = evaluate.write_table([r for r in rs if r.index % 2 == 0], tmp_path / "a.csv")
    b = evaluate.write_table([r for r in rs if r.index % 2 == 1], tmp_path / "b.csv")
    merged = evaluate.merge_tables([a, b, a])  # a shard given twice counts once
    for k in ("missions", "success_rate", "collisions", "outcomes", "goal_error_p95_m", "lateral_rms_median_m", "lateral_max_p99_m", "profile"):
        assert merged[k] == whole[k], k
    assert merged["outcomes"]["contact"] == 1 and merged["failures"][0]["seed"] == seeds[3]
    with pytest.raises(ValueError, match="not a per-mission table"):
        (tmp_path / "x.csv").write_text("a,b\n1,2\n")
        evaluate.read_table(tmp_path / "x.csv")


def test_merge_on_the_command_line_writes_the_outcomes_and_goal_figures(tmp_path, capsys):
    rs = [_result(seed=s, index=i, outcome="success", profile="field", goal_error_m=0.01 * (i + 1), descent_goal_error_m=0.002 * (i + 1))
          for i, s in enumerate(evaluate.mission_seeds(6, 9))]
    a = evaluate.write_table(rs[:3], tmp_path / "a.csv")
    b = evaluate.write_table(rs[3:], tmp_path / "b.csv")
    p = argparse.ArgumentParser()
    evaluate.configure(p)
    out = tmp_path / "figs"
    assert evaluate.run(p.parse_args(["--merge", str(a), str(b), str(a), "--out", str(out), "--json"])) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["missions"] == 6
    assert summary["descent_goal_error_p95_m"] == pytest.approx(np.percentile([0.002 * k for k in range(1, 7)], 95))
    for f in ("outcomes.png", "goal_error.png"):
        assert (out / f).stat().st_size > 5_000, f


def _square(job):
    return job * job


def test_ray_returns_results_in_mission_order_on_any_worker_count():
    pytest.importorskip("ray")
    jobs = list(range(6))
    seen = []
    out = evaluate._ray(jobs, 2, "", lambda i, n, r: seen.append((i, n)), fn=_square)
    assert out == [j * j for j in jobs]
    assert seen[-1] == (6, 6)


def test_cli_record_and_shard_checks(capsys):
    p = argparse.ArgumentParser()
    evaluate.configure(p)
    assert evaluate.run(p.parse_args(["--missions", "3", "--record", "x.mcap"])) == 2
    assert evaluate.run(p.parse_args(["--shard", "5/2"])) == 2
    assert evaluate.run(p.parse_args(["--profile", "ideal", "--merge", "/nonexistent.csv"])) == 2


def test_shared_metrics():
    from sewerdrone import metrics

    d, ref = metrics.lateral_deviation(np.array([[1.0, 0.0], [0.0, 2.0]]), true_axis_xy_m=(0.0, 0.0), fitted_axis_xy_m=(5.0, 5.0))
    assert ref == metrics.TRUE_AXIS and d.tolist() == [1.0, 2.0]
    d, ref = metrics.lateral_deviation(np.array([[5.0, 6.0]]), fitted_axis_xy_m=(5.0, 5.0))
    assert ref == metrics.FITTED_AXIS and d.tolist() == [1.0]
    with pytest.raises(ValueError, match="axis"):
        metrics.lateral_deviation(np.zeros((1, 2)))
    st = metrics.deviation_stats([0.03, 0.04, math.nan])
    assert st.rms_m == pytest.approx(math.sqrt((0.03**2 + 0.04**2) / 2)) and st.max_m == 0.04 and st.samples == 2
    assert not metrics.deviation_stats([])
    s = metrics.summary_metrics([0.01, 0.02, math.nan], [0.01, 0.03], [0.05, 0.09])
    assert s["lateral_rms_median_m"] == pytest.approx(0.02) and s["goal_error_p95_m"] == pytest.approx(0.0195)
    assert metrics.goal_error_m(None, (0, 0)) != metrics.goal_error_m(None, (0, 0))  # NaN


def test_the_live_page_measures_lateral_deviation_by_the_same_definition():
    from groundstation.state import _lateral
    from sewerdrone import metrics

    d = argparse.Namespace(shaft=argparse.Namespace(ok=True, axis_xy_m=(1.0, 2.0)),
                           vehicle=argparse.Namespace(position_m=(1.03, 2.04, -1.0)))
    out = _lateral(d)
    assert out == {"deviation_m": pytest.approx(0.05), "reference": metrics.FITTED_AXIS}
    assert _lateral(argparse.Namespace(shaft=None, vehicle=d.vehicle)) is None


def test_the_way_home_moves_by_the_drift_the_shaft_shows_on_the_way_out():
    """Field missions drift in the dark shaft: the mission lands where it took off, not where its drifted
    estimate says (the shaft's axis is a landmark; ALIGN put the goal on it)."""
    from onboard.mission.flight import _drift_seen_at_the_shaft
    from onboard.mission.settings import MissionSettings

    goal = np.array([3.0, 1.0, 0.0])
    hist = [(10.0, np.array([3.0, 1.0])), (50.0, np.array([3.11, 0.93])), (50.5, np.array([3.13, 0.95]))]
    m = argparse.Namespace(shaft=argparse.Namespace(history=hist), _goal=goal, vio=None, settings=MissionSettings())
    assert _drift_seen_at_the_shaft(m) == pytest.approx([0.12, -0.06])  # the last 2 s of sightings
    m.vio = object()  # the VIO's own correction moves the sightings: nothing more to do
    assert not np.any(_drift_seen_at_the_shaft(m))
    m.bridge = argparse.Namespace(fuses_vision_xy=False)  # an autopilot that does not fuse it: the drift again
    assert _drift_seen_at_the_shaft(m) == pytest.approx([0.12, -0.06])
    del m.bridge
    m.vio = None
    m.shaft.history = [(50.0, np.array([4.0, 1.0]))]  # beyond drift_bound_m, alone: not the shaft's word
    assert not np.any(_drift_seen_at_the_shaft(m))
    # beyond it but told again and again (a long dark shaft): corrected up to the bound, in its direction
    m.shaft.history = [(49.0 + 0.2 * k, np.array([3.0 + 0.48 + 0.004 * (k % 3), 1.0 - 0.36])) for k in range(8)]
    d = _drift_seen_at_the_shaft(m)
    assert float(np.hypot(*d)) == pytest.approx(m.settings.drift_bound_m)
    assert d[0] / d[1] == pytest.approx((0.48 + 0.004) / -0.36, rel=0.02)
    m.shaft.history[-1] = (50.6, np.array([3.6, 0.64]))  # but not when they disagree
    assert not np.any(_drift_seen_at_the_shaft(m))
    m.shaft.history = []
    assert not np.any(_drift_seen_at_the_shaft(m))


def test_the_person_clicks_again_when_the_mission_comes_back_for_a_target():
    link = _FakeLink(accept_after=0)  # every click accepted
    op = _operator(link, seed=2)
    t = 0.0
    while op.accepted is None and t < 10:
        op.step(t, True)
        t += 0.05
    assert op.accepted is not None and len(link.requests) == 1
    for _ in range(10):  # still shown waiting for a moment after the reply: no second click
        op.step(t, True)
        t += 0.05
    assert len(link.requests) == 1
    for _ in range(100):  # approach, then no opening under the goal: the mission waits again
        op.step(t, False)
        t += 0.05
    while len(link.requests) < 2 and t < 30:
        op.step(t, True)
        t += 0.05
    assert len(link.requests) == 2 and op.asked_again == 1 and op.accepted is not None
    # the clicks count on: asked again and again, they give up once asked after the fifth
    for _ in range(6):
        for _ in range(20):
            op.step(t, False)
            t += 0.05
        for _ in range(80):
            op.step(t, True)
            t += 0.05
    assert len(link.requests) == 5 and op.gave_up and op.asked_again == 5
