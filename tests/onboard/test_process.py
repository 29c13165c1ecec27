"""The onboard process end to end: real Zenoh on free loopback ports, real MAVLink over UDP to the
simulator's PX4-like vehicle, and the ``sewerdrone onboard`` command line (settings, SIGTERM)."""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from onboard import cli
from onboard.process import OnboardProcess, OnboardSettings
from onboard.mission import MissionSettings
from sewerdrone.errors import SettingsError
from sewerdrone.link import ZenohLink, wait_for
from sewerdrone.messages import Command, CommandName, Keys, MissionStateName as S, key
from sewerdrone.settings import LinkSettings


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    cli.configure(p)
    return p.parse_args(list(argv))


# ---------------------------------------------------------------------------------------------
# Command line → settings
# ---------------------------------------------------------------------------------------------


def test_settings_from_the_command_line():
    link, s = cli.build_settings(parse("--mavlink", "udpin:127.0.0.1:14600", "--drone-id", "d7", "--goal", "3,-1.5", "--auto", "--auto-descend", "--algorithm", "contour"))
    assert link.drone_id == "d7"
    assert s.mavlink_url == "udpin:127.0.0.1:14600"
    assert s.mission.fixed_goal_xy == (3.0, -1.5)
    assert s.auto and s.mission.auto_descend and s.algorithm == "contour"


def test_world_offset_sets_the_bridge_offset_and_the_street():
    _, s = cli.build_settings(parse("--world-offset-z", "8"))
    assert s.bridge.map_z_offset_m == 8.0 and s.mission.street_z_m == 0.0
    with pytest.raises(SettingsError, match="map_z_offset_m"):
        cli.build_settings(parse("--world-offset-z", "-3"))


def test_bad_goal_names_the_option():
    with pytest.raises(ValueError, match="--goal"):
        cli.build_settings(parse("--goal", "3"))


def test_config_file_unknown_setting_is_named(tmp_path):
    f = tmp_path / "onboard.toml"
    f.write_text("[mission]\ntakeoff_altitude_m = 2.5\nspeed = 3\n")
    with pytest.raises(SettingsError, match="mission.speed"):
        cli.build_settings(parse("--config", str(f)))
    f.write_text("[mission]\ntakeoff_altitude_m = 2.5\n[bridge]\nsetpoint_rate_hz = 30.0\n")
    _, s = cli.build_settings(parse("--config", str(f)))
    assert s.mission.takeoff_altitude_m == 2.5 and s.bridge.setpoint_rate_hz == 30.0


def test_bad_mavlink_url_is_a_settings_error():
    with pytest.raises(SettingsError, match="mavlink_url"):
        OnboardSettings(mavlink_url="nonsense")


def test_opencv_runs_on_the_threads_the_settings_give():
    import cv2

    from sewerdrone.link import InMemoryLink
    from sewerdrone.settings import LinkSettings

    for bad in (-1, 1.5, True, 1000):
        with pytest.raises(SettingsError, match="opencv_threads"):
            OnboardSettings(opencv_threads=bad)
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(0)
        link = InMemoryLink()
        OnboardProcess(LinkSettings(drone_id="t"), OnboardSettings(detection=False, descent=False), link=link)
        assert cv2.getNumThreads() == 1
        OnboardProcess(LinkSettings(drone_id="t"), OnboardSettings(detection=False, descent=False, opencv_threads=2), link=link)
        assert cv2.getNumThreads() == 2
        link.close()
    finally:
        cv2.setNumThreads(before)


# ---------------------------------------------------------------------------------------------
# A full mission over real UDP MAVLink and real Zenoh
# ---------------------------------------------------------------------------------------------


class AcceleratedSim:
    """The simulator's vehicle and PX4-like autopilot, ``factor`` × faster than the wall clock."""

    def __init__(self, port: int, factor: float = 2.0) -> None:
        from sim.autopilot import AutopilotParams, SimAutopilot
        from sim.vehicle import Quadrotor

        self.vehicle = Quadrotor(seed=5)
        self.ap = SimAutopilot(self.vehicle, f"udpout:127.0.0.1:{port}", settings=AutopilotParams(estimator_init_s=1.0))
        self.factor = factor
        self.min_z = 1e9
        self.stop = threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self) -> None:
        t0 = last = time.monotonic()
        while not self.stop.is_set():
            now = time.monotonic()
            dt = (now - last) * self.factor
            if dt > 0:
                self.vehicle.step(min(dt, 0.05), ground_z_m=self._ground(), in_shaft=False)
                self.ap.update((now - t0) * self.factor)
                self.min_z = min(self.min_z, self.vehicle.true_state.position_m[2])
            last = now
            time.sleep(0.004)

    def _ground(self) -> float:
        # an open shaft of 0.6 m diameter under (1.5, 0.5), 4 m deep; the street elsewhere
        x, y, _ = self.vehicle.true_state.position_m
        return -4.0 if (x - 1.5) ** 2 + (y - 0.5) ** 2 < 0.3**2 else 0.0

    def close(self) -> None:
        self.stop.set()
        self.t.join(2)
        self.ap.close()


def test_full_mission_over_udp_mavlink_and_zenoh():
    pytest.importorskip("sim.autopilot")
    ep = f"tcp/127.0.0.1:{free_port()}"
    mav_port = free_port(socket.SOCK_DGRAM)
    link_settings = LinkSettings(drone_id="e2e", listen=(ep,), connect=(ep,))
    mission = MissionSettings(
        fixed_goal_xy=(1.5, 0.5),
        auto_descend=True,
        align_dwell_s=0.5,
        bottom_dwell_s=0.5,
        fallback_depth_m=2.0,
        cruise_speed_m_s=1.2,
        climb_speed_m_s=1.0,
        descent_speed_m_s=0.8,
    )
    settings = OnboardSettings(mavlink_url=f"udpin:127.0.0.1:{mav_port}", auto=True, detection=False, descent=False, mission=mission)
    sim = AcceleratedSim(mav_port)
    op = ZenohLink(LinkSettings(drone_id="e2e", listen=(), connect=(ep,)))
    states = []
    vstates = []
    h1 = op.subscribe(key("e2e", Keys.MISSION_STATE), lambda k, m: states.append(m))
    h2 = op.subscribe(key("e2e", Keys.VEHICLE_STATE), lambda k, m: vstates.append(m))
    proc = OnboardProcess(link_settings, settings)
    runner = threading.Thread(target=proc.run, daemon=True)
    try:
        proc.start()
        runner.start()
        landed = wait_for(lambda: proc.mission.state == S.LANDED, 60.0)
        assert landed, f"in {proc.mission.state.value}: {proc.mission.reason}"
        # an operator command over Zenoh after the mission: rejected with a reason
        ack = op.request(key("e2e", Keys.COMMAND), Command("c1", "bob", CommandName.START_DESCENT), timeout_s=2.0)
        assert not ack.accepted and ack.reason
    finally:
        proc.stop_event.set()
        runner.join(5)
        proc.close()
        h1.close()
        h2.close()
        op.close()
        sim.close()
    seen = []
    for m in states:
        if not seen or seen[-1] != m.state:
            seen.append(m.state)
    expected = [S.ARMING, S.TAKEOFF, S.SEARCH, S.APPROACH, S.ALIGN, S.DESCEND, S.AT_BOTTOM, S.ASCEND, S.RETURN, S.LAND, S.LANDED]
    assert [s for s in seen if s in expected] == expected
    assert sim.min_z < -1.5  # it really went down the shaft (true position)
    assert any(v.mode == "OFFBOARD" and v.armed for v in vstates)
    assert not sim.ap.armed  # PX4-like auto-disarm after landing


def test_sigterm_shuts_the_onboard_process_down_cleanly():
    ep = f"tcp/127.0.0.1:{free_port()}"
    mav_port = free_port(socket.SOCK_DGRAM)
    cmd = [sys.executable, "-m", "sewerdrone.cli", "onboard", "--mavlink", f"udpin:127.0.0.1:{mav_port}", "--drone-id", "sig",
           "--zenoh-listen", ep, "--zenoh-connect", ep, "--no-detection", "--no-descent"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    op = None
    try:
        op = ZenohLink(LinkSettings(drone_id="sig", listen=(), connect=(ep,)))
        alive = []
        h = op.watch_liveliness(key("sig", Keys.ALIVE + "/onboard"), lambda k, a: alive.append(a))
        assert wait_for(lambda: True in alive, 20.0)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=15)
        assert proc.returncode == 0, out
        assert wait_for(lambda: False in alive, 5.0)  # the token went with the clean shutdown
        h.close()
    finally:
        if proc.poll() is None:
            proc.kill()
        if op is not None:
            op.close()


@pytest.mark.slow
def test_full_mission_with_the_simulator_and_the_real_descent_node():
    """SimRunner (world, vehicle, PX4-like autopilot, ToF camera, VIO) in wall-clock time → UDP MAVLink →
    OnboardProcess (bridge with ``tune_ekf2``, VIO forwarded as ODOMETRY, descent node + controller,
    mission) ↔ Zenoh ↔ an operator link. The autopilot flies on the fused odometry."""
    from onboard.mavlink_bridge import BridgeSettings

    runner_mod = pytest.importorskip("sim.runner")
    pytest.importorskip("onboard.descent.node")
    from sim.scenario import parse_scenario
    from sim.vehicle import VehicleParams

    world = parse_scenario(
        {"seed": 1, "shafts": [{"name": "s1", "center_xy_m": [1.5, 0.0], "depth_m": 2.5, "diameter_m": 0.8}]}, source="test"
    )
    ep = f"tcp/127.0.0.1:{free_port()}"
    mav_port = free_port(socket.SOCK_DGRAM)
    sim_link = ZenohLink(LinkSettings(drone_id="full", listen=(ep,), connect=(ep,)))
    op = ZenohLink(LinkSettings(drone_id="full", listen=(), connect=(ep,)))
    runner = runner_mod.SimRunner(
        world, sim_link, "full",
        settings=runner_mod.SimSettings(
            mavlink_url=f"udpout:127.0.0.1:{mav_port}", tracking_rate_hz=0.0, estimator_init_s=1.0, seed=2,
            # calmer air in the shaft than the default gusts (σ 0.6 m/s²), under which the descent
            # controller's 5 cm alignment gate holds the drone near the top: this test is about the
            # wiring, the descent's robustness is the descent tests' and the evaluation's business
            vehicle=VehicleParams(wind_sigma_shaft_m_s2=0.15),
        ),
    )
    mission = MissionSettings(
        fixed_goal_xy=(1.5, 0.0), auto_descend=True, align_dwell_s=0.5, bottom_dwell_s=0.5,
        cruise_speed_m_s=1.2, climb_speed_m_s=1.0,
        tof_stale_s=2.0, tof_stale_abort_s=5.0,  # tolerant of a loaded CI machine's late depth frames
    )
    settings = OnboardSettings(mavlink_url=f"udpin:127.0.0.1:{mav_port}", auto=True, detection=False, descent=True, mission=mission,
                               bridge=BridgeSettings(tune_ekf2=True))
    proc = OnboardProcess(LinkSettings(drone_id="full", listen=("tcp/127.0.0.1:0",), connect=(ep,)), settings)
    states, min_z = [], [1e9]
    h = op.subscribe(key("full", Keys.MISSION_STATE), lambda k, m: states.append(m))

    def on_step(r):
        min_z[0] = min(min_z[0], float(r.true_pose()[0][2]))

    sim_thread = threading.Thread(target=runner.run, kwargs={"realtime": True, "on_step": on_step}, daemon=True)
    tick_thread = threading.Thread(target=proc.run, daemon=True)
    try:
        sim_thread.start()
        proc.start()
        assert proc.descent is not None and proc.controller is not None  # the real ones
        tick_thread.start()
        t0, n0 = time.monotonic(), proc.vio.forwarded
        landed = wait_for(lambda: proc.mission.state == S.LANDED, 75.0)
        vio_rate = (proc.vio.forwarded - n0) / (time.monotonic() - t0)
        assert landed, f"in {proc.mission.state.value}: {proc.mission.reason}"
        ev = runner.autopilot.external_vision
        assert proc.bridge.ekf2.applied, proc.bridge.ekf2.summary()
        assert runner.autopilot.param("EKF2_EV_CTRL") == 15 and runner.autopilot.param("EKF2_GPS_CTRL") == 0
        assert ev["fused"] > 500 and ev["rejected"] <= 0.05 * ev["fused"], ev  # late samples on a loaded machine are gated out
        assert vio_rate >= 30.0, f"odometry forwarded at {vio_rate:.1f} Hz"
    finally:
        proc.stop_event.set()
        tick_thread.join(5)
        proc.close()
        restored = wait_for(lambda: runner.autopilot.param("EKF2_EV_CTRL") == 0 and runner.autopilot.param("EKF2_GPS_CTRL") == 7
                            and runner.autopilot.param("COM_OBL_RC_ACT") == 0, 3.0)
        runner.stop()
        sim_thread.join(5)
        runner.close()
        h.close()
        op.close()
        sim_link.close()
    seen = []
    for m in states:
        if not seen or seen[-1] != m.state:
            seen.append(m.state)
    expected = [S.TAKEOFF, S.SEARCH, S.APPROACH, S.ALIGN, S.DESCEND, S.AT_BOTTOM, S.ASCEND, S.RETURN, S.LAND, S.LANDED]
    story = [f"{m.state.value}: {m.reason}" for i, m in enumerate(states) if i == 0 or states[i - 1].state != m.state]
    assert [s for s in seen if s in expected] == expected, story
    assert restored, "EKF2 and COM_OBL_RC_ACT restored when the onboard process closed"
    assert min_z[0] < -1.2  # the true body went down the shaft to ~0.9 m above its floor (−2.5 m)
    assert not [c for c in runner.collisions if not c.surface.startswith(("ground", "floor"))], runner.collisions


def test_auto_take_off_is_retried_until_the_mission_accepts_it():
    """``--auto``: a take-off refused while the autopilot is not ready yet is asked again every second
    (a single refused attempt used to leave the mission in IDLE for good)."""
    import math
    from types import SimpleNamespace

    from sewerdrone.messages import MissionStateName

    class Mission:
        state = MissionStateName.IDLE
        answers = [False, False, True]
        calls: list[float] = []

        def tick(self, now_s):
            pass

        def command(self, name, **kw):
            assert name == CommandName.TAKEOFF
            self.calls.append(self.now)
            ok = self.answers.pop(0)
            if ok:
                self.state = MissionStateName.ARMING
            return SimpleNamespace(accepted=ok, reason="accepted" if ok else "autopilot not ready: estimator")

    proc = OnboardProcess.__new__(OnboardProcess)
    proc.settings = OnboardSettings(mavlink_url="udpin:127.0.0.1:1", auto=True)
    proc.mission = Mission()
    proc.bridge = SimpleNamespace(connected=True)
    proc.ticks = 0
    proc._auto_done, proc._auto_retry_s, proc._auto_last_reason = False, -math.inf, ""
    for i in range(60):  # 3 s at 20 Hz
        proc.mission.now = i * 0.05
        proc.step(i * 0.05)
    assert proc.mission.calls == pytest.approx([0.0, 1.0, 2.0])  # refused twice, once a second, then accepted
    assert proc._auto_done and proc.mission.state == MissionStateName.ARMING
