"""Every failsafe of the mission (docs/failsafes.md): unit level over the in-memory link with the
kinematic fake bridge of test_mission (fast), and a few in the real simulator (slow)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from onboard.mission import MissionSettings
from sewerdrone import messages
from sewerdrone.messages import Header, Keys, LogLevel, MissionStateName as S, key

from tests.onboard.test_mission import DT, DRONE, AxisPlans, FakeBridge, FakeDetection, make


def _reasons(h, state: S) -> list[str]:
    return [m.reason for m in h.states if m.state == state]


def _logged(h, text: str) -> bool:
    return any(text in e.message for e in h.logs)


class ShaftPlans(AxisPlans):
    """AxisPlans plus ShaftEstimates: the shaft's axis at ``axis_true`` + the autopilot's ``drift``,
    the ladder at +90°; ``invalid`` makes every plan and fit fail as all-invalid depth frames do."""

    def __init__(self, bridge, axis=(1.0, 0.0)) -> None:
        super().__init__(bridge)
        self.axis = np.array(axis, dtype=float)
        self.drift = np.zeros(2)
        self.invalid = False
        self._shaft_stamp = 0

    def latest_plan(self):
        plan = super().latest_plan()
        if self.invalid:
            return dataclasses.replace(plan, ok=False, reason="no valid depth pixels", waypoints_m=())
        return plan

    def latest_shaft(self):
        if not self.frozen:
            self._shaft_stamp += 1
        a = self.axis + self.drift
        pos = self.bridge.pos
        ok = not self.invalid
        return messages.ShaftEstimate(Header(self._shaft_stamp), ok, "" if ok else "no valid depth pixels",
                                      tuple(a), tuple(a - pos[:2]), 0.3, 0.9, ladder_bearing_rad=math.pi / 2)


def _shaft_harness(**settings):
    ctl_mod = pytest.importorskip("onboard.descent.controller")


    b = FakeBridge()
    plans = ShaftPlans(b)
    base = dict(auto_descend=True, fixed_goal_xy=(1.0, 0.0), align_dwell_s=0.1, bottom_dwell_s=1.0,
                tof_stale_s=0.5, tof_stale_abort_s=1.5)
    base.update(settings)
    h = make(MissionSettings(**base), bridge=b, descent=plans, controller=ctl_mod.DescentController())
    return h, plans


def _down_to(h, z: float, max_s: float = 60.0) -> None:
    for _ in range(int(max_s / DT)):
        if h.bridge.pos[2] <= z or h.mission.state != S.DESCEND:
            return
        h.tick()


# ---------------------------------------------------------------------------------------------
# Ground-station link (liveliness)
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("where", [S.SEARCH, S.APPROACH])
def test_gs_lost_outside_the_shaft_holds_then_returns_and_lands(where):
    h = make(MissionSettings(gs_loss_abort_s=2.0, align_dwell_s=5.0), detection=FakeDetection(goal=(3.0, 0.0, 0.0)))
    tok = h.op.declare_token(key(DRONE, Keys.ALIVE + "/groundstation"))
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    if where == S.APPROACH:
        h.target()
        h.tick(10)
        assert h.mission.state == S.APPROACH
    tok.close()
    h.tick()
    assert h.mission.state == S.HOLD and "ground station link lost" in h.mission.reason
    h.tick(int(2.5 / DT))
    assert S.ABORT in h.visited() and "lost for 2 s" in _reasons(h, S.ABORT)[0]
    h.run_until(S.LANDED)
    assert h.visited()[-4:] == [S.ABORT, S.RETURN, S.LAND, S.LANDED]
    assert abs(h.bridge.pos[0]) < 0.2  # back home


def test_gs_lost_in_the_descent_climbs_out_at_once_and_lands_home():
    h, plans = _shaft_harness()
    tok = h.op.declare_token(key(DRONE, Keys.ALIVE + "/groundstation"))
    h.cmd("takeoff")
    h.run_until(S.DESCEND)
    _down_to(h, -1.0)
    tok.close()
    h.tick()
    assert h.mission.state == S.ABORT and "ground station link lost inside the shaft" in h.mission.reason
    h.run_until(S.RETURN, max_s=40)
    h.run_until(S.LANDED)


def test_gs_back_is_logged_and_hold_waits_for_resume():
    h = make(MissionSettings(gs_loss_abort_s=20.0))
    tok = h.op.declare_token(key(DRONE, Keys.ALIVE + "/groundstation"))
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    tok.close()
    h.tick()
    h.op.declare_token(key(DRONE, Keys.ALIVE + "/groundstation"))
    h.tick(5)
    assert h.mission.state == S.HOLD and _logged(h, "ground station link back")
    assert h.cmd("resume").accepted and h.mission.state == S.SEARCH


# ---------------------------------------------------------------------------------------------
# MAVLink heartbeat
# ---------------------------------------------------------------------------------------------


def test_heartbeat_lost_in_the_shaft_then_back_climbs_out():
    h, plans = _shaft_harness()
    h.cmd("takeoff")
    h.run_until(S.DESCEND)
    _down_to(h, -1.0)
    h.bridge.connected = False
    h.tick()
    assert h.mission.state == S.FAILSAFE and "heartbeat lost" in h.mission.reason
    z = h.bridge.pos[2]
    h.tick(20)
    assert h.bridge.pos[2] == pytest.approx(z, abs=0.05)  # hovering: hover setpoints keep streaming
    h.bridge.connected = True
    h.tick()
    assert h.mission.state == S.ABORT and "heartbeat back during the descent" in h.mission.reason
    h.run_until(S.LANDED)


# ---------------------------------------------------------------------------------------------
# Depth frames
# ---------------------------------------------------------------------------------------------


def test_tof_all_invalid_in_the_descent_holds_then_climbs_out():
    h, plans = _shaft_harness()
    h.cmd("takeoff")
    h.run_until(S.DESCEND)
    _down_to(h, -1.0)
    plans.invalid = True  # frames keep coming, every pixel invalid
    h.run_until(S.HOLD, max_s=2.0)
    assert "no usable descent plan" in h.mission.reason and "no valid depth pixels" in h.mission.reason
    h.run_until(S.ABORT, max_s=3.0)
    assert "no usable depth frames" in h.mission.reason
    h.run_until(S.LANDED)


def test_tof_back_before_the_abort_resumes_the_descent():
    h, plans = _shaft_harness(tof_stale_abort_s=3.0)
    h.cmd("takeoff")
    h.run_until(S.DESCEND)
    _down_to(h, -0.5)
    plans.frozen = True
    h.run_until(S.HOLD, max_s=2.0)
    assert "stale" in h.mission.reason
    plans.frozen = False
    h.tick(3)
    assert h.mission.state == S.DESCEND and "depth frames back" in h.mission.reason


def test_tof_stops_at_the_bottom_climbs_out():
    h, plans = _shaft_harness(auto_ascend=False)
    h.cmd("takeoff")
    h.run_until(S.AT_BOTTOM, max_s=80)
    plans.frozen = True
    h.run_until(S.ASCEND, max_s=3.0)
    assert "no usable depth frames" in h.mission.reason
    h.run_until(S.LANDED)


def test_tof_stops_in_the_ascent_climbs_blind_along_the_drift_corrected_path():
    h, plans = _shaft_harness()
    h.cmd("takeoff")
    h.run_until(S.ASCEND, max_s=90)
    h.tick(int(2.0 / DT))
    plans.frozen = True  # no more depth frames on the way up
    xy = []
    while h.mission.state == S.ASCEND:
        h.tick()
        xy.append(h.bridge.pos[:2].copy())
        assert len(xy) < 2000
    assert h.mission.state == S.RETURN
    assert np.abs(np.array(xy) - [1.0, -0.05]).max() < 0.08  # stayed on the shaft's free centre


# ---------------------------------------------------------------------------------------------
# Tracking camera and the detection node
# ---------------------------------------------------------------------------------------------


def _tracking(h, black: bool) -> None:
    rng = np.random.default_rng(0)
    arr = np.zeros((48, 64), np.uint8) if black else rng.integers(0, 255, (48, 64), dtype=np.uint8)
    h.op.publish(key(DRONE, Keys.TRACKING_IMAGE), messages.image_from_array(arr, stamp_ns=messages.now_ns(), camera="tracking", frame_id="tracking_optical"))


@pytest.mark.parametrize("where", [S.SEARCH, S.APPROACH])
def test_tracking_blackout_holds_and_resumes_when_back(where):
    h = make(MissionSettings(tracking_stale_s=0.5, tracking_loss_abort_s=5.0, align_dwell_s=5.0), detection=FakeDetection(goal=(3.0, 0.0, 0.0)))
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    if where == S.APPROACH:
        h.target()
    for _ in range(5):
        _tracking(h, black=False)
        h.tick()
    assert h.mission.state == where
    for _ in range(20):
        _tracking(h, black=True)
        h.tick()
    assert h.mission.state == S.HOLD and "blacked out" in h.mission.reason
    for _ in range(3):
        _tracking(h, black=False)
        h.tick()
    assert h.mission.state == where and "tracking camera back" in h.mission.reason


def test_tracking_blackout_that_lasts_returns_and_lands():
    h = make(MissionSettings(tracking_stale_s=0.5, tracking_loss_abort_s=2.0), detection=FakeDetection())
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    _tracking(h, black=False)
    h.tick()
    for _ in range(int(3.0 / DT)):
        _tracking(h, black=True)
        h.tick()
        if S.ABORT in h.visited():
            break
    assert "tracking camera" in _reasons(h, S.ABORT)[0]
    h.run_until(S.LANDED)


def test_detection_node_crash_holds_and_restart_resumes():
    h = make(MissionSettings(detection_stale_s=0.5, tracking_loss_abort_s=10.0), detection=FakeDetection())
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    det = messages.Detections(Header(messages.now_ns()), "aamed", (), ())
    h.op.publish(key(DRONE, Keys.DETECTIONS), det)
    h.tick()
    h.tick(int(1.0 / DT))  # the node died: no Detections
    assert h.mission.state == S.HOLD and "no detections" in h.mission.reason
    h.op.publish(key(DRONE, Keys.DETECTIONS), det)  # restarted
    h.tick()
    assert h.mission.state == S.SEARCH


# ---------------------------------------------------------------------------------------------
# Battery, geofence, drift
# ---------------------------------------------------------------------------------------------


def test_battery_reserve_grows_with_depth_and_distance():
    h, plans = _shaft_harness()
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    at_home, _ = h.mission.battery_reserve_pct()
    h.run_until(S.DESCEND)
    _down_to(h, -2.0)
    deep, why = h.mission.battery_reserve_pct()
    assert deep > at_home + 1.0 and "2.0 m deep" in why
    h.bridge.battery_pct = deep - 0.5  # enough at home, not down here
    assert h.bridge.battery_pct > at_home
    h.tick()
    assert h.mission.state == S.ABORT and "needed" in h.mission.reason
    h.run_until(S.LANDED)


@pytest.mark.parametrize(
    "change, text",
    [({"geofence_radius_m": 2.0}, "from the take-off point"), ({"takeoff_altitude_m": 1.5, "max_altitude_m": 1.8}, "above the street")],
)
def test_geofence_outside_returns_and_lands(change, text):
    h = make(MissionSettings(align_dwell_s=5.0), detection=FakeDetection(goal=(3.0, 0.0, 0.0)))
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    h.target()
    h.tick(int(3.0 / DT))
    h.mission.settings = dataclasses.replace(h.mission.settings, **change)
    h.tick()
    assert S.ABORT in h.visited() and text in _reasons(h, S.ABORT)[0]
    h.run_until(S.LANDED)


def test_geofence_depth_climbs_out():
    h, plans = _shaft_harness(max_depth_m=1.0)
    h.cmd("takeoff")
    h.run_until(S.ABORT, max_s=60)
    assert "below the street" in h.mission.reason
    assert h.bridge.pos[2] > -1.2
    h.run_until(S.LANDED)


def test_drift_running_away_against_the_shaft_climbs_out():
    h, plans = _shaft_harness()
    h.cmd("takeoff")
    h.run_until(S.DESCEND)
    _down_to(h, -1.0)
    for _ in range(int(3.0 / DT)):
        plans.drift += np.array([0.2 * DT, 0.0])  # the estimate runs away at 0.2 m/s
        h.tick()
        if h.mission.state != S.DESCEND:
            break
    assert h.mission.state == S.ABORT and "drift" in h.mission.reason
    h.run_until(S.LANDED)


def test_slow_drift_within_the_bound_does_not_abort():
    h, plans = _shaft_harness()
    h.cmd("takeoff")
    h.run_until(S.DESCEND)
    for _ in range(int(6.0 / DT)):
        plans.drift += np.array([0.01 * DT, 0.0])
        h.tick()
    assert h.mission.state == S.DESCEND


# ---------------------------------------------------------------------------------------------
# Operator ABORT in every state
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("state", [S.TAKEOFF, S.SEARCH, S.APPROACH, S.ALIGN, S.DESCEND, S.AT_BOTTOM, S.ASCEND, S.RETURN, S.HOLD])
def test_operator_abort_in_each_state_ends_landed(state):
    h, plans = _shaft_harness(auto_descend=False, bottom_dwell_s=3.0, align_dwell_s=0.5)
    h.cmd("takeoff")
    if state == S.HOLD:
        h.run_until(S.SEARCH)
        h.cmd("hold")
    elif state in (S.APPROACH, S.ALIGN, S.DESCEND, S.AT_BOTTOM, S.ASCEND, S.RETURN):
        h.run_until(S.APPROACH if state == S.APPROACH else S.ALIGN)
        if state != S.APPROACH and state != S.ALIGN:
            h.cmd("start_descent")
        h.run_until(state, max_s=90)
        if state == S.DESCEND:
            _down_to(h, -1.0)
    else:
        h.run_until(state)
    assert h.mission.state == state
    ack = h.cmd("abort")
    assert ack.accepted and ack.state == S.ABORT, ack.reason
    h.run_until(S.LANDED, max_s=120)
    assert h.mission.state == S.LANDED


@pytest.mark.parametrize("state", [S.IDLE, S.LANDED])
def test_operator_abort_on_the_ground_is_rejected_with_a_reason(state):
    h = make()
    if state == S.LANDED:
        h.cmd("takeoff")
        h.run_until(S.SEARCH)
        h.cmd("land")
        h.run_until(S.LANDED)
    ack = h.cmd("abort")
    assert not ack.accepted and "in the air" in ack.reason


def test_every_failsafe_reaction_is_logged_with_its_reason():
    h = make(MissionSettings(gs_loss_abort_s=1.0))
    tok = h.op.declare_token(key(DRONE, Keys.ALIVE + "/groundstation"))
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    tok.close()
    h.tick(int(1.5 / DT))
    warn = [e for e in h.logs if e.level == LogLevel.WARNING and e.event == "transition"]
    assert any("HOLD: ground station link lost" in e.message for e in warn)
    assert any("ABORT: ground station link lost for 1 s" in e.message for e in warn)


# ---------------------------------------------------------------------------------------------
# evaluation.faults: the contract, and each injection on stand-ins
# ---------------------------------------------------------------------------------------------


def test_every_fault_has_the_contract():
    from evaluation.faults import FAULTS

    assert {"gs_lost_descend", "heartbeat_lost", "tof_stop", "tof_invalid", "tracking_blackout_search",
            "descent_node_restart", "battery_low", "geofence_distance", "geofence_depth", "drift_ramp",
            "abort_at_bottom", "abort_takeoff"} <= set(FAULTS)
    for name, make_fault in FAULTS.items():
        f = make_fault()
        assert f.name == name
        assert f.trigger_state is None or isinstance(f.trigger_state, S)
        assert f.trigger_time_s >= 0 and f.duration_s >= 0
        assert callable(f.start) and callable(f.stop)
        assert make_fault() is not f  # a fresh object each time


class _Cam:
    def render(self, T):
        return np.ones((4, 5), np.float32)


class _Stub:
    pass


def _stub_harness():
    from sim.runner import SimCameras

    h = _Stub()
    h.runner = _Stub()
    h.runner.cameras = SimCameras(tracking_info=None, tof_info=None, tracking=_Cam(), tof=_Cam())
    h.runner.autopilot = _Stub()
    h.runner.autopilot.update = None
    return h


def test_camera_faults_wrap_and_restore_the_renderers():
    from evaluation.faults import FAULTS

    h = _stub_harness()
    orig = h.runner.cameras.tof
    for name, check in (("tof_stop", lambda a: a is None), ("tof_invalid", lambda a: np.isnan(a).all()),
                        ("tracking_blackout_search", lambda a: not a.any())):
        f = FAULTS[name]()
        f.start(h)
        cam = h.runner.cameras.tof if name.startswith("tof") else h.runner.cameras.tracking
        assert check(cam.render(np.eye(4))), name
        f.stop(h)
        assert h.runner.cameras.tof is orig and h.runner.cameras.tracking.render(np.eye(4)).all()


def test_heartbeat_fault_silences_the_autopilot_and_restores_it():
    from sim.autopilot import SimAutopilot
    from evaluation.faults import FAULTS

    calls = []

    class AP(SimAutopilot):
        def __init__(self):
            pass

        def update(self, now_s):
            calls.append(now_s)

    h = _stub_harness()
    h.runner.autopilot = AP()
    f = FAULTS["heartbeat_lost"]()
    f.start(h)
    h.runner.autopilot.update(1.0)
    assert calls == []
    f.stop(h)
    h.runner.autopilot.update(2.0)
    assert calls == [2.0]


def test_gs_fault_closes_and_redeclares_the_token():
    from evaluation.faults import FAULTS

    h = make()
    h.gs_token = h.op.declare_token(key(DRONE, Keys.ALIVE + "/groundstation"))
    h.declare_gs_token = lambda: setattr(h, "gs_token", h.op.declare_token(key(DRONE, Keys.ALIVE + "/groundstation")))
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    f = FAULTS["gs_lost_search"]()
    f.start(h)
    h.tick()
    assert h.mission.state == S.HOLD and "ground station" in h.mission.reason
    f.stop(h)
    h.tick()
    assert h.gs_token is not None and _logged(h, "ground station link back")


def test_battery_and_geofence_faults_trip_the_mission():
    from evaluation.faults import FAULTS

    h = make(MissionSettings(align_dwell_s=5.0), detection=FakeDetection(goal=(3.0, 0.0, 0.0)))
    h.onboard = _Stub()
    h.onboard.mission, h.onboard.bridge = h.mission, h.bridge
    h.cmd("takeoff")
    h.run_until(S.SEARCH)
    h.target()
    h.tick(int(3.0 / DT))
    FAULTS["geofence_distance"]().start(h)
    h.tick()
    assert S.ABORT in h.visited() and "geofence" in _reasons(h, S.ABORT)[0]


# ---------------------------------------------------------------------------------------------
# In the real simulator (wall clock): world, vehicle, PX4-like autopilot over UDP MAVLink, ToF camera,
# the real descent node and controller, the mission; faults from evaluation.faults
# ---------------------------------------------------------------------------------------------


class SimHarness:
    """What evaluation.faults expects of a harness (``runner``, ``onboard``, ``gs_token``, ``declare_gs_token``,
    ``link``, ``now_s``), running in real time on one in-memory bus."""

    def __init__(self, *, diameter_m: float = 0.7, depth_m: float = 3.0, seed: int = 2, **mission) -> None:
        import socket
        import threading

        from onboard.process import OnboardProcess, OnboardSettings
        from sewerdrone.link import InMemoryLink
        from sewerdrone.settings import LinkSettings
        from sim.runner import SimRunner, SimSettings
        from sim.scenario import parse_scenario

        world = parse_scenario({"seed": 1, "shafts": [{
            "name": "s1", "center_xy_m": [2.0, 0.0], "depth_m": depth_m, "diameter_m": diameter_m,
            "ladder": {"bearing_deg": 90, "width_m": 0.14, "depth_m": 0.10}}]}, source="test")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.link = InMemoryLink()
        self.drone_id = "fs"
        self.runner = SimRunner(world, self.link, self.drone_id, settings=SimSettings(
            mavlink_url=f"udpout:127.0.0.1:{port}", tracking_rate_hz=0.0, estimator_init_s=1.0, seed=seed))
        ms = dict(fixed_goal_xy=(2.0, 0.0), auto_descend=True, align_dwell_s=0.5, bottom_dwell_s=1.0,
                  cruise_speed_m_s=1.0, tof_stale_s=2.0, tof_stale_abort_s=4.0)
        ms.update(mission)
        self.onboard = OnboardProcess(LinkSettings(drone_id=self.drone_id), OnboardSettings(
            mavlink_url=f"udpin:127.0.0.1:{port}", auto=True, detection=False, descent=True,
            mission=MissionSettings(**ms)), link=self.link.peer())
        self._gs_link = self.link.peer()
        self.gs_token = None
        self.states: list = []
        self._gs_link.subscribe(key(self.drone_id, Keys.MISSION_STATE), lambda k, m: self.states.append(m))
        self._threads = [
            threading.Thread(target=self.runner.run, kwargs={"realtime": True}, daemon=True),
            threading.Thread(target=self.onboard.run, daemon=True),
        ]

    @property
    def now_s(self) -> float:
        return self.runner.sim_time_s

    def declare_gs_token(self) -> None:
        self.gs_token = self._gs_link.declare_token(key(self.drone_id, Keys.ALIVE + "/groundstation"))

    def fly(self, fault, *, timeout_s: float = 150.0) -> None:
        """Fly the mission with ``fault`` injected until LANDED (or a HOLD in the open) or the timeout."""
        import time

        self._threads[0].start()
        self.onboard.start()
        self.declare_gs_token()
        self._threads[1].start()
        m = self.onboard.mission
        t_end = time.monotonic() + timeout_s
        entered = started = stopped = None
        while time.monotonic() < t_end and m.state != S.LANDED:
            now = time.monotonic()
            if entered is None and (fault.trigger_state is None or m.state == fault.trigger_state):
                entered = now
            if entered is not None and started is None and now - entered >= fault.trigger_time_s:
                fault.start(self)
                started = now
            if started is not None and stopped is None and now - started >= fault.duration_s:
                fault.stop(self)
                stopped = now
            time.sleep(0.02)
        assert started is not None, f"{fault.name}: never triggered; in {m.state.value}: {m.reason}"

    def close(self) -> None:
        self.onboard.stop_event.set()
        self._threads[1].join(5) if self._threads[1].is_alive() else None
        self.onboard.close()
        self.runner.stop()
        self._threads[0].join(5) if self._threads[0].is_alive() else None
        self.runner.close()

    def visited(self) -> list[S]:
        out: list[S] = []
        for msg in self.states:
            if not out or out[-1] != msg.state:
                out.append(msg.state)
        return out

    def story(self) -> list[str]:
        return [f"{m.state.value}: {m.reason}" for i, m in enumerate(self.states) if i == 0 or self.states[i - 1].state != m.state]

    def contacts(self) -> list:
        return [c for c in self.runner.collisions if not c.surface.startswith(("ground", "floor"))]


_SIM_CASES = {"tof_stop": {}, "gs_lost_descend": {}, "abort_at_bottom": {"bottom_dwell_s": 30.0}}


@pytest.fixture(scope="module")
def sim_runs():
    """The three simulator missions, flown at the same time (each in real time, on its own bus and
    UDP port): the module's wall time is one mission's."""
    pytest.importorskip("sim.runner")
    pytest.importorskip("onboard.descent.node")
    import threading

    from evaluation.faults import FAULTS

    runs, errors = {}, {}

    def fly(name: str, mission: dict) -> None:
        h = SimHarness(depth_m=2.5, **mission)
        runs[name] = h
        try:
            h.fly(FAULTS[name]())
        except BaseException as exc:  # reported by the test that needs this run
            errors[name] = exc
        finally:
            h.close()

    threads = [threading.Thread(target=fly, args=(n, m), daemon=True) for n, m in _SIM_CASES.items()]
    for t in threads:
        t.start()
    for t in threads:
        t.join(200)
    return runs, errors


def _sim_fault(sim_runs, name: str) -> "SimHarness":
    runs, errors = sim_runs
    if name in errors:
        raise errors[name]
    return runs[name]


@pytest.mark.slow
def test_sim_tof_blackout_in_the_shaft_climbs_out_without_contact(sim_runs):
    h = _sim_fault(sim_runs, "tof_stop")
    story = h.story()
    assert h.onboard.mission.state == S.LANDED, story
    seen = h.visited()
    assert S.HOLD in seen and S.ABORT in seen and seen.index(S.HOLD) < seen.index(S.ABORT), story
    assert any("no usable depth frames" in r for r in story), story
    assert not h.contacts(), h.contacts()


@pytest.mark.slow
def test_sim_gs_link_lost_in_the_descent_climbs_out_and_lands_without_contact(sim_runs):
    h = _sim_fault(sim_runs, "gs_lost_descend")
    story = h.story()
    assert h.onboard.mission.state == S.LANDED, story
    assert any("ground station link lost inside the shaft" in r for r in story), story
    assert S.AT_BOTTOM not in h.visited(), story
    assert not h.contacts(), h.contacts()


@pytest.mark.slow
def test_sim_abort_at_the_bottom_climbs_out_without_contact(sim_runs):
    h = _sim_fault(sim_runs, "abort_at_bottom")
    story = h.story()
    assert h.onboard.mission.state == S.LANDED, story
    seen = h.visited()
    assert seen[seen.index(S.AT_BOTTOM):][:2] == [S.AT_BOTTOM, S.ABORT], story
    assert not h.contacts(), h.contacts()


# ---------------------------------------------------------------------------------------------
# The monitor alone: a pure function from inputs to a reaction with its cause
# ---------------------------------------------------------------------------------------------


def _inputs(**kw):
    from onboard.mission.failsafe import FailsafeInputs

    base = dict(now_s=100.0, state=S.DESCEND, held_state=S.ALIGN, connected=True, heartbeat_age_s=0.1,
                position_m=(2.0, 0.0, -1.0), battery_pct=80.0, battery_need_pct=20.0, battery_need_why="test",
                home_m=(0.0, 0.0, 0.0), street_z_m=0.0, in_shaft=True, inside=True, goal_xy_m=(2.0, 0.0),
                drift_hist=(), use_descent_node=True, depth_stale_since_s=None, depth_fresh=False, depth_age_s=0.0,
                entered_s=90.0, gs_seen=True, gs_alive=True, tracking_seen=False, tracking_ok_s=0.0, tracking_bad="",
                detection_running=False, detections_seen_s=None)
    base.update(kw)
    return FailsafeInputs(**base)


def test_the_monitor_names_the_cause_of_each_reaction():
    from onboard.mission.failsafe import Cause, FailsafeMemory, Reaction, check_failsafes

    s, mem = MissionSettings(), FailsafeMemory()
    quiet = check_failsafes(_inputs(), mem, s)
    assert not quiet and quiet.cause == Cause.NONE
    v = check_failsafes(_inputs(battery_pct=15.0), mem, s)
    assert (v.reaction, v.cause) == (Reaction.ABORT, Cause.BATTERY_RESERVE) and "battery at 15 %" in v.reason
    v = check_failsafes(_inputs(connected=False, heartbeat_age_s=3.2), mem, s)
    assert (v.reaction, v.cause) == (Reaction.FAILSAFE, Cause.HEARTBEAT_LOST) and "3.2 s" in v.reason
    v = check_failsafes(_inputs(state=S.FAILSAFE), mem, s)
    assert (v.reaction, v.cause) == (Reaction.ABORT, Cause.HEARTBEAT_BACK)  # in the shaft: climb out
    v = check_failsafes(_inputs(gs_alive=False), mem, s)
    assert (v.reaction, v.cause) == (Reaction.ABORT, Cause.GROUND_STATION_LOST) and v.memory.gs_lost_since_s == 100.0
    far = tuple((100.0 - 0.05 * i, (2.6, 0.0)) for i in range(3))
    v = check_failsafes(_inputs(drift_hist=far), mem, s)
    assert (v.reaction, v.cause) == (Reaction.ABORT, Cause.DRIFT_BOUND)
    # at the rim one fit in a few is 10-15 cm off (field seed 1050): the windows' medians, not their means
    rim = tuple((100.0 - t, (2.0 + dx, 0.0)) for t, dx in ((2.0, 0.35), (1.9, 0.0), (1.8, 0.35), (1.7, 0.01), (1.6, 0.0),
                                                             (0.4, 0.0), (0.3, -0.01), (0.2, 0.02), (0.0, 0.0)))
    assert np.hypot(np.mean([0.35, 0.0, 0.35, 0.01, 0.0]) - np.mean([0.0, -0.01, 0.02, 0.0]), 0) / 1.5 > s.drift_rate_bound_m_s  # a mean would
    v = check_failsafes(_inputs(drift_hist=rim), mem, s)
    assert v.cause != Cause.DRIFT_RATE, v.reason
    moving = tuple((100.0 - t, (2.0 + 0.2 * (2.0 - t), 0.0)) for t in (2.0, 1.8, 1.6, 0.4, 0.2, 0.0))
    v = check_failsafes(_inputs(drift_hist=moving), mem, s)
    assert v.cause == Cause.DRIFT_RATE and "0.21 m/s against the shaft" in v.reason
    # the rate reads only sightings with the body below the rim: a run of rim fits above it aborts nothing,
    # the same motion once below it does; the bound still reads every sighting
    v = check_failsafes(_inputs(drift_hist=moving, drift_rate_from_s=math.inf), mem, s)
    assert v.cause == Cause.NONE, v.reason
    v = check_failsafes(_inputs(drift_hist=moving, drift_rate_from_s=100.0 - 2.0), mem, s)
    assert v.cause == Cause.DRIFT_RATE
    v = check_failsafes(_inputs(drift_hist=moving, drift_rate_from_s=100.0 - 1.0), mem, s)  # no old window yet
    assert v.cause == Cause.NONE, v.reason
    v = check_failsafes(_inputs(drift_hist=far, drift_rate_from_s=math.inf), mem, s)
    assert v.cause == Cause.DRIFT_BOUND
    v = check_failsafes(_inputs(state=S.AT_BOTTOM, drift_hist=moving), mem, s)
    assert v.reaction == Reaction.ASCEND
    v = check_failsafes(_inputs(state=S.AT_BOTTOM, depth_age_s=5.0), mem, s)
    assert (v.reaction, v.cause) == (Reaction.ASCEND, Cause.DEPTH_STALE)
    v = check_failsafes(_inputs(position_m=(40.0, 0.0, 2.0), state=S.SEARCH, in_shaft=False, inside=False), mem, s)
    assert (v.reaction, v.cause) == (Reaction.ABORT, Cause.GEOFENCE) and v.memory.fence_tripped
    again = check_failsafes(_inputs(position_m=(40.0, 0.0, 2.0), state=S.SEARCH, in_shaft=False, inside=False), v.memory, s)
    assert again.cause != Cause.GEOFENCE  # once


def test_the_monitor_resumes_a_tracking_hold_and_aborts_it_when_it_lasts():
    from onboard.mission.failsafe import Cause, FailsafeMemory, Reaction, check_failsafes

    s = MissionSettings(tracking_stale_s=1.0, tracking_loss_abort_s=5.0)
    kw = dict(state=S.SEARCH, in_shaft=False, inside=False, tracking_seen=True, tracking_bad="tracking camera blacked out")
    v = check_failsafes(_inputs(tracking_ok_s=98.0, **kw), FailsafeMemory(), s)
    assert (v.reaction, v.cause) == (Reaction.HOLD, Cause.TRACKING_LOST) and "blacked out" in v.reason
    kw["state"], kw["held_state"] = S.HOLD, S.SEARCH
    back = check_failsafes(_inputs(now_s=101.0, tracking_ok_s=101.0, **kw), v.memory, s)
    assert (back.reaction, back.cause) == (Reaction.RESUME, Cause.TRACKING_BACK)
    late = check_failsafes(_inputs(now_s=106.0, tracking_ok_s=98.0, **kw), v.memory, s)
    assert (late.reaction, late.cause) == (Reaction.ABORT, Cause.TRACKING_LOST)


def test_the_mission_names_the_cause_that_turned_it():
    h = make(MissionSettings(auto_descend=True, fixed_goal_xy=(1.0, 0.0), align_dwell_s=0.1))
    h.cmd("takeoff")
    h.run_until(S.APPROACH)
    assert h.mission.outcome_reason == h.mission.reason  # nothing turned it yet
    h.bridge.battery_pct = 12.0
    h.run_until(S.LANDED, max_s=120.0)
    assert h.mission.outcome_reason.startswith("battery_reserve: battery at 12 %, below the"), h.mission.outcome_reason
    assert h.mission.incidents[0].to == "ABORT"
