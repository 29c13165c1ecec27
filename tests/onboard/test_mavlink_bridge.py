"""The MAVLink bridge: frame conversions, PX4 mode decoding, and the bridge over real UDP against
(a) a tiny scripted pymavlink peer (chunked STATUSTEXT, doubled acks, bytewise parameters) and
(b) the simulator's PX4-like vehicle (``sim.autopilot.SimAutopilot``) when it is installed."""

from __future__ import annotations

import math
import socket
import struct
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings as hsettings, strategies as st

from onboard import mavlink_bridge as mb
from sewerdrone.errors import SettingsError
from sewerdrone.geometry import matrix_to_quat_wxyz, quat_wxyz_to_matrix, rot_z, yaw_from_quat_wxyz
from sewerdrone.errors import CommandDenied, VehicleTimeout
from sewerdrone.link import wait_for

finite = st.floats(-1e4, 1e4, allow_nan=False)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---------------------------------------------------------------------------------------------
# Frames (pure)
# ---------------------------------------------------------------------------------------------


@given(st.tuples(finite, finite, finite))
def test_enu_ned_round_trip(v):
    assert mb.ned_to_enu(mb.enu_to_ned(v)) == pytest.approx(v)
    assert mb.enu_to_ned(mb.ned_to_enu(v)) == pytest.approx(v)


def test_enu_ned_axes():
    # north 1, east 2, down 3  →  east 2, north 1, up −3
    assert mb.ned_to_enu((1.0, 2.0, 3.0)) == (2.0, 1.0, -3.0)
    assert mb.enu_to_ned((2.0, 1.0, -3.0)) == (1.0, 2.0, 3.0)


@given(st.floats(-10, 10, allow_nan=False))
def test_yaw_round_trip(yaw):
    back = mb.yaw_ned_to_enu(mb.yaw_enu_to_ned(yaw))
    assert math.cos(back - yaw) == pytest.approx(1.0)


@pytest.mark.parametrize(
    "yaw_enu, yaw_ned",
    [(0.0, math.pi / 2), (math.pi / 2, 0.0), (math.pi, -math.pi / 2), (-math.pi / 2, math.pi)],
)
def test_yaw_axes(yaw_enu, yaw_ned):
    # facing east is NED heading 90°, facing north is 0°
    assert math.cos(mb.yaw_enu_to_ned(yaw_enu) - yaw_ned) == pytest.approx(1.0)


@given(st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4).filter(lambda q: sum(c * c for c in q) > 0.1))
@hsettings(max_examples=60)
def test_quaternion_round_trip(q):
    back = mb.quat_enu_flu_to_ned_frd(mb.quat_ned_frd_to_enu_flu(q))
    R0 = quat_wxyz_to_matrix(q)
    R1 = quat_wxyz_to_matrix(back)
    np.testing.assert_allclose(R1, R0, atol=1e-9)


@pytest.mark.parametrize("yaw_ned", [0.0, 0.3, math.pi / 2, 2.5, -1.0])
def test_quaternion_heading_matches_yaw_conversion(yaw_ned):
    q_ned = matrix_to_quat_wxyz(rot_z(yaw_ned))  # a level FRD body with heading yaw_ned in NED
    q_enu = mb.quat_ned_frd_to_enu_flu(q_ned)
    R = quat_wxyz_to_matrix(q_enu)
    assert R[2, 2] == pytest.approx(1.0)  # level: FLU z stays up
    assert math.cos(yaw_from_quat_wxyz(q_enu) - mb.yaw_ned_to_enu(yaw_ned)) == pytest.approx(1.0)


def test_identity_attitude_is_north_facing():
    # PX4 identity = nose north; in map that is heading +π/2 (facing +y)
    q = mb.quat_ned_frd_to_enu_flu((1.0, 0.0, 0.0, 0.0))
    assert yaw_from_quat_wxyz(q) == pytest.approx(math.pi / 2)


@pytest.mark.parametrize(
    "main, sub, name",
    [(6, 0, "OFFBOARD"), (4, 6, "AUTO.LAND"), (4, 3, "AUTO.LOITER"), (4, 2, "AUTO.TAKEOFF"), (3, 0, "POSCTL"), (2, 0, "ALTCTL"), (1, 0, "MANUAL")],
)
def test_px4_mode_names(main, sub, name):
    assert mb.px4_mode_name(mb.px4_custom_mode(main, sub)) == name
    assert mb.px4_mode_name(main << 16 | sub << 24) == name


def test_unknown_mode_is_named():
    assert mb.px4_mode_name(99 << 16).startswith("UNKNOWN")


def test_param_bytewise_decoding():
    bytewise = struct.unpack("<f", struct.pack("<i", 5))[0]
    assert mb.decode_param_value(bytewise, 6) == 5.0
    assert mb.decode_param_value(5.0, 6) == 5.0  # a peer that sends ints as floats
    assert mb.decode_param_value(1.5, 9) == 1.5


def test_settings_refuse_slow_setpoint_stream():
    from sewerdrone.errors import SettingsError

    with pytest.raises(SettingsError, match="setpoint_rate_hz"):
        mb.BridgeSettings(setpoint_rate_hz=5.0)


def test_bad_url_is_a_value_error():
    with pytest.raises(ValueError, match="url"):
        mb.MavlinkBridge("nonsense")


def test_connect_times_out_without_autopilot():
    port = free_udp_port()
    bridge = mb.MavlinkBridge(f"udpin:127.0.0.1:{port}")
    with pytest.raises(VehicleTimeout, match="heartbeat"):
        bridge.connect(timeout_s=0.3)
    bridge.close()


# ---------------------------------------------------------------------------------------------
# A scripted PX4-ish peer (only what the bridge's own behaviour needs; the real sim vehicle below)
# ---------------------------------------------------------------------------------------------


class FakePX4:
    """Heartbeats, LOCAL_POSITION_NED that jumps to the setpoint, arming refused until ``ready``,
    OFFBOARD acknowledged twice and only while setpoints stream, bytewise INT32 parameters."""

    def __init__(self, port: int) -> None:
        from pymavlink import mavutil

        self.m = mavutil
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1, dialect="common")
        self.ready = False
        self.armed = False
        self.custom_mode = mb.px4_custom_mode(4, 3)
        self.pos_ned = [0.0, 0.0, 0.0]
        self.last_setpoint = 0.0
        self.setpoints = 0
        self.last_sp = None
        self.params = {"COM_OF_LOSS_T": (1.0, 9), "COM_OBL_RC_ACT": (0, 6), "MPC_XY_P": (0.95, 9),
                       "MPC_XY_VEL_P_ACC": (1.8, 9), "MPC_XY_VEL_I_ACC": (0.4, 9), "MPC_XY_VEL_D_ACC": (0.2, 9),
                       # EKF2 with PX4 v1.16's defaults
                       "EKF2_EV_CTRL": (0, 6), "EKF2_HGT_REF": (1, 6), "EKF2_GPS_CTRL": (7, 6), "EKF2_BARO_CTRL": (1, 6),
                       "EKF2_RNG_CTRL": (1, 6), "EKF2_MAG_TYPE": (0, 6), "EKF2_EV_NOISE_MD": (0, 6), "EKF2_EV_DELAY": (0.0, 9),
                       "EKF2_EVP_NOISE": (0.1, 9), "EKF2_EVV_NOISE": (0.1, 9), "EKF2_EVA_NOISE": (0.1, 9),
                       "EKF2_GPS_DELAY": (110.0, 9), "EKF2_ASP_DELAY": (100.0, 9), "EKF2_OF_DELAY": (20.0, 9),
                       "EKF2_DELAY_MAX": (200.0, 9)}
        self.param_delay_s = 0.0  # answer PARAM_SETs this late (a PX4 busy writing its parameter file)
        self.odometry: list = []
        self.timesyncs: list = []
        self.param_sets: list[tuple[str, float]] = []
        self.refuse: set[str] = set()  # PARAM_SETs kept out (answered with the old value)
        self.heartbeats_from_gcs = 0
        self.stop = threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _param_raw(self, name):
        v, t = self.params[name]
        return struct.unpack("<f", struct.pack("<i", int(v)))[0] if t == 6 else float(v)

    def _run(self):
        mav = self.conn.mav
        next_hb = 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                base = 1 | (128 if self.armed else 0)
                mav.heartbeat_send(2, 12, base, self.custom_mode, 4)
                mav.local_position_ned_send(0, *self.pos_ned, 0.0, 0.0, 0.0)
                mav.attitude_quaternion_send(0, 1.0, 0.0, 0.0, 0.0, 0, 0, 0)
                mav.extended_sys_state_send(0, 1 if not self.armed else 2)
                next_hb = now + 0.05
            msg = self.conn.recv_match(blocking=True, timeout=0.02)
            if msg is None:
                continue
            t = msg.get_type()
            if t == "HEARTBEAT" and msg.type == 6:
                self.heartbeats_from_gcs += 1
            elif t == "SET_POSITION_TARGET_LOCAL_NED":
                self.last_setpoint = time.monotonic()
                self.setpoints += 1
                self.last_sp = msg
                if self.armed and not (msg.type_mask & 7):
                    self.pos_ned = [msg.x, msg.y, msg.z]
            elif t == "PARAM_REQUEST_READ":
                name = msg.param_id
                if name not in self.params:  # PX4 does not answer unknown parameters
                    continue
                mav.param_value_send(name.encode(), self._param_raw(name), self.params[name][1], len(self.params), 0)
            elif t == "ODOMETRY":
                self.odometry.append(msg)
            elif t == "TIMESYNC":
                self.timesyncs.append(msg)
            elif t == "PARAM_SET":
                name = msg.param_id
                if name not in self.params:
                    continue
                if self.param_delay_s:
                    time.sleep(self.param_delay_s)
                v = struct.unpack("<i", struct.pack("<f", msg.param_value))[0] if msg.param_type == 6 else msg.param_value
                self.param_sets.append((name, v))
                if name not in self.refuse:
                    self.params[name] = (v, self.params[name][1])
                mav.param_value_send(name.encode(), self._param_raw(name), self.params[name][1], len(self.params), 0)
            elif t == "COMMAND_LONG":
                self._command(msg)

    def _command(self, msg):
        mav = self.conn.mav
        if msg.command == 400:
            if msg.param1 == 1 and not self.ready:
                text = "Arming denied: Resolve system health failures first, the estimator has no position"
                for i in range(0, len(text), 50):
                    mav.statustext_send(3, text[i : i + 50].encode(), 7, i // 50)
                mav.command_ack_send(400, 1)
                return
            self.armed = msg.param1 == 1
            mav.command_ack_send(400, 0)
        elif msg.command == 176:
            streaming = time.monotonic() - self.last_setpoint < 0.5
            if not streaming:
                mav.command_ack_send(176, 2)
                return
            self.custom_mode = mb.px4_custom_mode(int(msg.param2), int(msg.param3))
            mav.command_ack_send(176, 0)
            mav.command_ack_send(176, 0)  # PX4 may acknowledge a mode change twice
        elif msg.command == 21:
            self.custom_mode = mb.px4_custom_mode(4, 6)
            mav.command_ack_send(21, 0)

    def close(self):
        self.stop.set()
        self.t.join(2)
        self.conn.close()


@pytest.fixture
def fake():
    port = free_udp_port()
    peer = FakePX4(port)
    bridge = mb.MavlinkBridge(f"udpin:127.0.0.1:{port}", settings=mb.BridgeSettings(command_timeout_s=0.5))
    try:
        bridge.connect(timeout_s=5.0)
        yield peer, bridge
    finally:
        bridge.close()
        peer.close()


def test_connect_reads_and_sets_offboard_loss_action(fake):
    peer, bridge = fake
    assert bridge.offboard_loss.timeout_s == pytest.approx(1.0)
    assert bridge.offboard_loss.action == mb.COM_OBL_RC_ACT_HOLD
    assert bridge.offboard_loss.changed_to_hold
    assert peer.params["COM_OBL_RC_ACT"][0] == 5  # bytewise decoded by the peer


def test_gcs_heartbeat_and_setpoint_stream_before_arming(fake):
    peer, bridge = fake
    assert wait_for(lambda: peer.heartbeats_from_gcs >= 1 and peer.setpoints >= 10, 3.0)
    assert not bridge.armed  # streaming happened with the vehicle disarmed


def test_arm_refused_with_reassembled_reason(fake):
    peer, bridge = fake
    with pytest.raises(CommandDenied) as ei:
        bridge.arm()
    assert ei.value.command == "arm"
    assert ei.value.result == "TEMPORARILY_REJECTED"
    assert ei.value.reason == "Arming denied: Resolve system health failures first, the estimator has no position"
    assert "estimator" in bridge.state().status_text


def test_offboard_refused_without_stream_then_accepted_with_doubled_ack(fake):
    peer, bridge = fake
    bridge.set_streaming(False)
    time.sleep(0.6)
    with pytest.raises(CommandDenied) as ei:
        bridge.set_offboard()
    assert ei.value.command == "set_offboard"
    bridge.set_streaming(True)
    time.sleep(0.2)
    bridge.set_offboard()
    assert bridge.mode() == "OFFBOARD"
    peer.ready = True
    bridge.arm()  # the second, late ack of the mode change must not be taken for this one
    assert bridge.armed


def test_position_setpoint_in_ned_and_state_in_enu(fake):
    peer, bridge = fake
    peer.ready = True
    bridge.set_offboard()
    bridge.arm()
    bridge.set_position_target((1.0, 2.0, 3.0), math.pi / 2)  # map: east 1, north 2, up 3, facing north
    assert wait_for(lambda: peer.last_sp is not None and peer.last_sp.x == pytest.approx(2.0), 2.0)
    sp = peer.last_sp
    assert (sp.x, sp.y, sp.z) == pytest.approx((2.0, 1.0, -3.0))
    assert sp.yaw == pytest.approx(0.0, abs=1e-6)
    assert wait_for(lambda: bridge.state().position_m == pytest.approx((1.0, 2.0, 3.0)), 2.0)
    s = bridge.state()
    assert s.armed and s.connected and s.mode == "OFFBOARD" and not s.landed


def test_max_speed_streams_a_jerk_limited_trajectory_with_feed_forward(fake):
    peer, bridge = fake
    peer.ready = True
    bridge.set_offboard()
    bridge.arm()
    bridge.set_position_target((0.0, 0.0, 2.0), 0.0, max_speed_m_s=0.5)
    seen, t_end = [], time.monotonic() + 1.5
    while time.monotonic() < t_end:
        sp = peer.last_sp
        if sp is not None and (not seen or seen[-1] is not sp):
            seen.append(sp)
        time.sleep(0.01)
    sp = seen[-1]
    up = -sp.z
    assert 0.0 < up < 1.5  # moving towards 2 m, not jumped there
    assert sp.vz == pytest.approx(-0.5, abs=0.02)  # velocity feed-forward (NED) at the speed limit by now
    assert not sp.type_mask & (64 | 128 | 256)  # acceleration feed-forward used
    lim = bridge.settings.trajectory
    assert all(-s.vz <= 0.5 + 1e-6 and abs(s.afz) <= lim.a_max_m_s2 + 1e-6 for s in seen)
    accs = [s.afz for s in seen]
    assert max(accs[:5], key=abs) != 0.0 and max(abs(a) for a in accs) > 0.3  # it accelerated, ramped
    # the acceleration changes at most j_max per step (25 Hz stream; a late step may be 0.2 s)
    assert all(abs(b - a) <= lim.j_max_m_s3 * 0.2 + 1e-6 for a, b in zip(accs, accs[1:]))


def test_velocity_setpoint(fake):
    peer, bridge = fake
    bridge.set_velocity_target((0.0, 0.0, -0.3), None)
    assert wait_for(lambda: peer.last_sp is not None and peer.last_sp.vz == pytest.approx(0.3), 2.0)
    assert peer.last_sp.type_mask & 7 == 7  # position ignored
    assert peer.last_sp.type_mask & 1024  # yaw ignored


def test_land_switches_mode(fake):
    peer, bridge = fake
    bridge.land()
    assert wait_for(lambda: bridge.mode() == "AUTO.LAND", 2.0)


def test_heartbeat_loss_is_reported(fake):
    peer, bridge = fake
    peer.close()
    assert wait_for(lambda: bridge.heartbeat_age_s() > 0.5, 2.0)
    assert bridge.state().heartbeat_age_s > 0.5


def test_command_without_ack_times_out(fake):
    peer, bridge = fake
    peer.close()
    with pytest.raises(VehicleTimeout, match="arm"):
        bridge.arm()


# ---------------------------------------------------------------------------------------------
# Against the simulator's PX4-like vehicle over real UDP
# ---------------------------------------------------------------------------------------------


class SimPump:
    """The simulator's vehicle + PX4-like autopilot, stepped in wall-clock time on a thread."""

    def __init__(self, port: int, *, estimator_init_s: float = 0.3, params: dict | None = None) -> None:
        from sim.autopilot import AutopilotParams, SimAutopilot
        from sim.vehicle import Quadrotor

        self.vehicle = Quadrotor(seed=3)
        self.ap = SimAutopilot(
            self.vehicle, f"udpout:127.0.0.1:{port}", params=params, settings=AutopilotParams(estimator_init_s=estimator_init_s)
        )
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self) -> None:
        t0 = time.monotonic()
        last = t0
        while not self.stop.is_set():
            now = time.monotonic()
            dt = now - last
            if dt > 0:
                with self.lock:
                    self.vehicle.step(min(dt, 0.05))
                    self.ap.update(now - t0)
            last = now
            time.sleep(0.005)

    def close(self) -> None:
        self.stop.set()
        self.t.join(2)
        self.ap.close()


@pytest.fixture
def sim_bridge():
    pytest.importorskip("sim.autopilot")
    port = free_udp_port()
    bridge = mb.MavlinkBridge(f"udpin:127.0.0.1:{port}")
    pump = SimPump(port)
    try:
        bridge.connect(timeout_s=5.0)
        yield pump, bridge
    finally:
        bridge.close()
        pump.close()


def _offboard_when_stream_counts(bridge: mb.MavlinkBridge, timeout_s: float = 4.0) -> None:
    """PX4 wants ~1 s of setpoints before OFFBOARD: retry while it says 'temporarily rejected'."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            bridge.set_offboard()
            return
        except CommandDenied as exc:
            if exc.result != "TEMPORARILY_REJECTED" or time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def test_sim_arm_refused_when_not_ready_names_the_reason():
    pytest.importorskip("sim.autopilot")
    port = free_udp_port()
    bridge = mb.MavlinkBridge(f"udpin:127.0.0.1:{port}")
    pump = SimPump(port, estimator_init_s=60.0)
    try:
        bridge.connect(timeout_s=5.0)
        with pytest.raises(CommandDenied) as ei:
            bridge.arm()
        assert ei.value.command == "arm"
        assert "estimator" in ei.value.reason  # the STATUSTEXT PX4 sends on a GCS link
        assert not bridge.armed
    finally:
        bridge.close()
        pump.close()


def test_sim_offboard_loss_action_set_to_hold(sim_bridge):
    pump, bridge = sim_bridge
    assert bridge.offboard_loss.timeout_s == pytest.approx(1.0)
    assert bridge.offboard_loss.action == mb.COM_OBL_RC_ACT_HOLD
    assert pump.ap.param("COM_OBL_RC_ACT") == 5


def test_sim_offboard_refused_without_setpoint_stream(sim_bridge):
    pump, bridge = sim_bridge
    bridge.set_streaming(False)
    time.sleep(0.8)
    with pytest.raises(CommandDenied) as ei:
        bridge.set_offboard()
    assert "setpoint" in ei.value.reason
    bridge.set_streaming(True)
    _offboard_when_stream_counts(bridge)
    assert bridge.mode() == "OFFBOARD"


def test_sim_takeoff_goto_land(sim_bridge):
    pump, bridge = sim_bridge
    _offboard_when_stream_counts(bridge)
    bridge.arm()
    s0 = bridge.state()
    assert s0.armed and s0.mode == "OFFBOARD"
    home = np.array(s0.position_m)
    bridge.set_position_target(home + (0, 0, 2.0), 0.0, max_speed_m_s=1.0)
    assert wait_for(lambda: abs(bridge.state().position_m[2] - (home[2] + 2.0)) < 0.1, 10.0)
    assert not bridge.state().landed
    goal = home + (1.0, -0.5, 2.0)
    bridge.set_position_target(goal, 0.0, max_speed_m_s=1.0)
    assert wait_for(lambda: np.linalg.norm(np.array(bridge.state().position_m) - goal) < 0.1, 10.0)
    # ENU: +x east in map is +y east in the vehicle's NED
    assert pump.vehicle.reported_state().position_m[0] == pytest.approx(goal[0], abs=0.15)
    bridge.land()
    assert wait_for(lambda: bridge.mode() == "AUTO.LAND", 2.0)
    assert wait_for(lambda: bridge.state().landed, 10.0)
    assert wait_for(lambda: not bridge.armed, 5.0)  # PX4 disarms itself after landing


def test_sim_setpoint_loss_fails_over_to_hold(sim_bridge):
    pump, bridge = sim_bridge
    _offboard_when_stream_counts(bridge)
    bridge.arm()
    home = np.array(bridge.state().position_m)
    bridge.set_position_target(home + (0, 0, 1.5), None, max_speed_m_s=1.5)
    assert wait_for(lambda: bridge.state().position_m[2] > home[2] + 1.3, 10.0)
    bridge.set_streaming(False)
    assert wait_for(lambda: bridge.mode() == "AUTO.LOITER", 3.0)  # hold, not the default descent
    texts = [t.text for t in bridge.pop_status_texts()]
    assert any("offboard" in t.lower() for t in texts)
    z = bridge.state().position_m[2]
    time.sleep(0.5)
    assert bridge.state().position_m[2] == pytest.approx(z, abs=0.15)


class _Text:
    """A STATUSTEXT as pymavlink decodes it."""

    def __init__(self, text: str, ident: int, seq: int, severity: int = 4) -> None:
        self.text, self.id, self.chunk_seq, self.severity = text, ident, seq, severity

    def get_srcComponent(self) -> int:
        return 1


@pytest.mark.parametrize("length", [10, 50, 99, 100, 151])
def test_statustext_reassembly_of_chunks(length):
    bridge = mb.MavlinkBridge("udpin:127.0.0.1:1")
    text = "".join(chr(ord("a") + i % 26) for i in range(length))
    chunks = [text[i : i + 50] for i in range(0, len(text), 50)]
    if len(chunks) > 1 and len(chunks[-1]) == 50:
        chunks.append("")  # MAVLink: a text that fills its last chunk ends with an empty one
    ident = 0 if len(chunks) == 1 else 42
    for seq, c in enumerate(chunks):
        bridge._statustext(_Text(c, ident, seq), 1, time.monotonic())
    assert [t.text for t in bridge.pop_status_texts()] == [text]
    assert bridge.pop_status_texts() == []


def test_interleaved_statustexts_from_two_ids():
    bridge = mb.MavlinkBridge("udpin:127.0.0.1:1")
    a, b = "A" * 50 + "tail-a", "B" * 50 + "tail-b"
    now = time.monotonic()
    bridge._statustext(_Text(a[:50], 1, 0), 1, now)
    bridge._statustext(_Text(b[:50], 2, 0), 1, now)
    bridge._statustext(_Text(b[50:], 2, 1), 1, now)
    bridge._statustext(_Text(a[50:], 1, 1), 1, now)
    assert [t.text for t in bridge.pop_status_texts()] == [b, a]


def test_map_z_offset_for_a_virtual_street_above_an_external_px4():
    port = free_udp_port()
    peer = FakePX4(port)
    bridge = mb.MavlinkBridge(f"udpin:127.0.0.1:{port}", settings=mb.BridgeSettings(map_z_offset_m=8.0))
    try:
        bridge.connect(timeout_s=5.0)
        assert wait_for(lambda: bridge.state().position_m[2] == pytest.approx(-8.0), 2.0)  # PX4's ground
        peer.ready = True
        bridge.set_offboard()
        bridge.arm()
        bridge.set_position_target((0.0, 0.0, 2.0), None)  # 2 m above the virtual street
        assert wait_for(lambda: peer.last_sp is not None and peer.last_sp.z == pytest.approx(-10.0), 2.0)
        assert bridge.current_setpoint_map() == ("position", pytest.approx((0.0, 0.0, 2.0)))
    finally:
        bridge.close()
        peer.close()


# ---------------------------------------------------------------------------------------------
# the horizontal position-loop gains (MPC_XY_*)
# ---------------------------------------------------------------------------------------------

_TUNED = {"MPC_XY_P": 1.8, "MPC_XY_VEL_P_ACC": 4.0, "MPC_XY_VEL_I_ACC": 2.0, "MPC_XY_VEL_D_ACC": 0.2}
_PX4_DEFAULTS = {"MPC_XY_P": 0.95, "MPC_XY_VEL_P_ACC": 1.8, "MPC_XY_VEL_I_ACC": 0.4, "MPC_XY_VEL_D_ACC": 0.2}


def test_connect_sets_the_xy_gains_reads_them_back_and_close_restores_them():
    port = free_udp_port()
    peer = FakePX4(port)
    bridge = mb.MavlinkBridge(f"udpin:127.0.0.1:{port}", settings=mb.BridgeSettings(command_timeout_s=0.5))
    try:
        bridge.connect(timeout_s=5.0)
        g = bridge.xy_gains
        assert g.applied, g.summary()
        assert g.requested == _TUNED
        assert g.previous == pytest.approx(_PX4_DEFAULTS)
        assert g.read_back == pytest.approx(_TUNED)
        for name, v in _TUNED.items():
            assert peer.params[name][0] == pytest.approx(v)
        # MPC_XY_VEL_D_ACC already had the wanted value: not written
        assert {n for n, _ in peer.param_sets} == {"MPC_XY_P", "MPC_XY_VEL_P_ACC", "MPC_XY_VEL_I_ACC", "COM_OBL_RC_ACT"}
        assert "MPC_XY_P 0.95 → 1.8" in g.summary().replace("0.949999988079071", "0.95").replace("1.7999999523162842", "1.8")
        peer.param_sets.clear()
    finally:
        bridge.close()
    try:
        assert wait_for(lambda: len(peer.param_sets) >= 3, 2.0), peer.param_sets
        for name, v in _PX4_DEFAULTS.items():
            assert peer.params[name][0] == pytest.approx(v), f"{name} restored on close"
        assert wait_for(lambda: peer.params["COM_OBL_RC_ACT"][0] == 0, 2.0), "the offboard-loss action restored on close"
    finally:
        peer.close()


def test_the_bridge_is_ready_only_once_its_parameters_are_set():
    port = free_udp_port()
    peer = FakePX4(port)
    peer.param_delay_s = 0.15  # every PARAM_SET takes a while: connect() is still setting gains
    bridge = mb.MavlinkBridge(f"udpin:127.0.0.1:{port}", settings=mb.BridgeSettings(command_timeout_s=0.5))
    done = threading.Event()
    seen_ready_early = []

    def watch():
        while not done.is_set():
            if bridge.connected or bridge.state().connected:
                seen_ready_early.append(sorted(n for n, _ in peer.param_sets))
                return
            time.sleep(0.005)

    w = threading.Thread(target=watch, daemon=True)
    try:
        w.start()
        bridge.connect(timeout_s=5.0)  # the watcher asks all along, while connect() sets the parameters
        done.set()
        w.join(1.0)
        assert not seen_ready_early, f"reported connected while still setting parameters: {seen_ready_early}"
        assert bridge.connected and bridge.state().connected
    finally:
        done.set()
        bridge.close()
        peer.close()


def test_tune_ekf2_sets_the_vision_set_up_reads_it_back_and_restores_it():
    port = free_udp_port()
    peer = FakePX4(port)
    bridge = mb.MavlinkBridge(f"udpin:127.0.0.1:{port}", settings=mb.BridgeSettings(tune_ekf2=True, ekf2_ev_delay_ms=20.0))
    try:
        bridge.connect(timeout_s=5.0)
        e = bridge.ekf2
        assert e.applied, e.summary()
        assert peer.params["EKF2_EV_CTRL"][0] == 15 and peer.params["EKF2_HGT_REF"][0] == 3
        assert peer.params["EKF2_GPS_CTRL"][0] == 0 and peer.params["EKF2_MAG_TYPE"][0] == 5
        assert peer.params["EKF2_EV_DELAY"][0] == pytest.approx(20.0) and peer.params["EKF2_EVP_NOISE"][0] == pytest.approx(0.02)
        # the fusion horizon: no GPS or airspeed delay holds it at 200 ms; the VIO's latency sets it
        assert peer.params["EKF2_GPS_DELAY"][0] == 0.0 and peer.params["EKF2_DELAY_MAX"][0] == pytest.approx(60.0)
        assert e.previous["EKF2_GPS_CTRL"] == 7 and e.previous["EKF2_EV_CTRL"] == 0
        # EKF2_EV_NOISE_MD already 0: not written
        assert "EKF2_EV_NOISE_MD" not in {n for n, _ in peer.param_sets}
    finally:
        bridge.close()
    try:
        assert wait_for(lambda: peer.params["EKF2_EV_CTRL"][0] == 0 and peer.params["EKF2_GPS_CTRL"][0] == 7
                        and peer.params["EKF2_HGT_REF"][0] == 1 and peer.params["EKF2_EVP_NOISE"][0] == pytest.approx(0.1)
                        and peer.params["EKF2_DELAY_MAX"][0] == pytest.approx(200.0), 2.0), peer.params
    finally:
        peer.close()


def test_ekf2_left_alone_without_tune_ekf2_but_what_it_found_is_kept():
    port = free_udp_port()
    peer = FakePX4(port)
    bridge = mb.MavlinkBridge(f"udpin:127.0.0.1:{port}")
    try:
        bridge.connect(timeout_s=5.0)
        assert not bridge.ekf2.requested and "tune_ekf2 off" in bridge.ekf2.summary()
        assert bridge.ekf2.previous["EKF2_GPS_CTRL"] == 7
        assert not any(n.startswith("EKF2_") for n, _ in peer.param_sets)
    finally:
        bridge.close()
        peer.close()


def test_odometry_goes_out_in_ned_with_covariance_reset_counter_and_correction(fake):
    from sewerdrone import messages as m

    peer, bridge = fake
    odom = m.VisualOdometry(m.Header(1_700_000_000_000_000_000, "odom"), (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), (0.5, -0.2, 0.1),
                            (0.0, 0.0, 0.3), (0.01, 0.04, 0.09), (0.001, 0.002, 0.003), 0.0004, 4, 80)
    bridge.send_odometry(odom, reset_counter=5, offset_map_m=(0.1, -0.1, 0.0))
    assert wait_for(lambda: peer.odometry, 2.0)
    o = peer.odometry[-1]
    assert (o.frame_id, o.child_frame_id, o.estimator_type) == (1, 1, 3)  # LOCAL_NED pose and velocity, VIO
    assert (o.x, o.y, o.z) == pytest.approx((1.9, 1.1, -3.0))  # map (1.1, 1.9, 3) → NED
    assert (o.vx, o.vy, o.vz) == pytest.approx((-0.2, 0.5, -0.1))
    assert o.yawspeed == pytest.approx(-0.3)  # FLU CCW → FRD CW
    assert (o.pose_covariance[0], o.pose_covariance[6], o.pose_covariance[11]) == pytest.approx((0.04, 0.01, 0.09))
    assert o.pose_covariance[20] == pytest.approx(0.0004)
    assert (o.reset_counter, o.quality) == (5, 80)
    assert o.time_usec == 1_700_000_000_000_000
    assert bridge.odometry_sent == 1
    with pytest.raises(ValueError, match="VisualOdometry"):
        bridge.send_odometry("not odometry")


def test_xy_gains_not_touched_when_tuning_is_off():
    port = free_udp_port()
    peer = FakePX4(port)
    bridge = mb.MavlinkBridge(f"udpin:127.0.0.1:{port}", settings=mb.BridgeSettings(tune_xy_gains=False))
    try:
        bridge.connect(timeout_s=5.0)
        assert not bridge.xy_gains.requested and "off" in bridge.xy_gains.summary()
        assert not any(n.startswith("MPC_") for n, _ in peer.param_sets)
    finally:
        bridge.close()
        peer.close()
    assert not any(n.startswith("MPC_") for n, _ in peer.param_sets), "nothing to restore"


def test_xy_gains_refused_by_the_autopilot_are_reported_not_applied():
    port = free_udp_port()
    peer = FakePX4(port)
    refused = "MPC_XY_VEL_P_ACC"
    peer.refuse.add(refused)
    bridge = mb.MavlinkBridge(f"udpin:127.0.0.1:{port}", settings=mb.BridgeSettings(param_timeout_s=0.3, param_retries=1))
    try:
        bridge.connect(timeout_s=5.0)
        g = bridge.xy_gains
        assert not g.applied
        assert g.read_back[refused] == pytest.approx(1.8) and g.read_back["MPC_XY_P"] == pytest.approx(1.8)
        assert g.summary().startswith("NOT all set")
    finally:
        bridge.close()
        peer.close()


@pytest.mark.parametrize("field, value", [("mpc_xy_p", 2.1), ("mpc_xy_vel_p_acc", 1.0), ("mpc_xy_vel_p_acc", 6.0),
                                          ("mpc_xy_vel_i_acc", -0.1), ("mpc_xy_vel_d_acc", 0.05), ("mpc_xy_p", float("nan"))])
def test_xy_gain_settings_outside_px4s_documented_ranges_are_refused(field, value):
    from sewerdrone.errors import SettingsError

    with pytest.raises(SettingsError, match=field):
        mb.BridgeSettings(**{field: value})
    with pytest.raises(SettingsError, match="tune_xy_gains"):
        mb.BridgeSettings(tune_xy_gains="yes")


def test_sim_autopilot_flies_with_the_gains_the_bridge_set(sim_bridge):
    pump, bridge = sim_bridge
    assert bridge.xy_gains.applied, bridge.xy_gains.summary()
    p = pump.vehicle.params
    assert (p.pos_gain_xy, p.vel_gain_xy, p.vel_int_xy, p.vel_deriv_xy) == pytest.approx(tuple(_TUNED.values()))


def test_px4s_time_sync_requests_are_answered_with_the_odometry_clock():
    port = free_udp_port()
    peer = FakePX4(port)
    bridge = mb.MavlinkBridge(f"udpin:127.0.0.1:{port}", settings=mb.BridgeSettings(answer_timesync=True))
    try:
        bridge.connect(timeout_s=5.0)
        before = time.time_ns()
        peer.conn.mav.timesync_send(0, 123456789)  # PX4 asks: tc1 = 0, ts1 = its own time (ns)
        assert wait_for(lambda: peer.timesyncs, 2.0)
        r = peer.timesyncs[-1]
        assert r.ts1 == 123456789 and before <= r.tc1 <= time.time_ns()  # our stamp clock (epoch ns, as the odometry's)
    finally:
        bridge.close()
        peer.close()


def test_a_fusion_horizon_shorter_than_the_vision_delay_is_refused():
    with pytest.raises(SettingsError, match="ekf2_delay_max_ms"):
        mb.BridgeSettings(ekf2_ev_delay_ms=80.0, ekf2_delay_max_ms=60.0)
    assert mb.BridgeSettings(ekf2_ev_delay_ms=50.0, ekf2_delay_max_ms=80.0).ekf2_params()["EKF2_DELAY_MAX"] == (80.0, False)


def test_without_time_sync_answers_px4_stamps_the_odometry_on_arrival():
    port = free_udp_port()
    peer = FakePX4(port)
    bridge = mb.MavlinkBridge(f"udpin:127.0.0.1:{port}")  # the default
    try:
        bridge.connect(timeout_s=5.0)
        for _ in range(5):
            peer.conn.mav.timesync_send(0, 123456789)
        time.sleep(0.5)
        assert peer.timesyncs == []  # never converges: PX4 keeps its arrival stamps (EKF2_EV_DELAY applies)
        assert peer.heartbeats_from_gcs > 0  # the link itself is up
    finally:
        bridge.close()
        peer.close()
