"""The sim autopilot over real UDP MAVLink, checked with a plain pymavlink client as PX4 SITL would be."""

from __future__ import annotations

import math
import socket
import struct
import time

import numpy as np
import pytest

from sim.autopilot import (
    AUTO,
    OFFBOARD,
    POSCTL,
    SUB_LAND,
    SUB_LOITER,
    AutopilotParams,
    SimAutopilot,
    decode_px4_custom_mode,
    mavlink_module,
    ned_enu,
    px4_custom_mode,
    quat_enu_flu_to_ned_frd,
    quat_ned_frd_to_enu_flu,
    yaw_ned_enu,
)
from sim.vehicle import Quadrotor

mavutil = mavlink_module()
ml = mavutil.mavlink
DT = 0.01


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class Harness:
    """Sim vehicle + autopilot stepped in simulated time, and a pymavlink GCS client on real UDP."""

    def __init__(self, *, gcs_type: int = ml.MAV_TYPE_GCS, params: dict | None = None, seed: int = 0) -> None:
        port = free_udp_port()
        self.client = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190, dialect="common")
        self.vehicle = Quadrotor(seed=seed)
        self.ap = SimAutopilot(self.vehicle, f"udpout:127.0.0.1:{port}", params=params, settings=AutopilotParams(estimator_init_s=2.0))
        self.t = 0.0
        self.gcs_type = gcs_type
        self.msgs: list = []
        self.streaming: tuple | None = None  # (x, y, z ENU, yaw ENU) position setpoint streamed at 20 Hz
        self._next_sp = 0.0
        self._next_hb = 0.0

    def close(self) -> None:
        self.ap.close()
        self.client.close()

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.t += DT
            self.vehicle.step(DT)
            self.ap.update(self.t)
            if self.t >= self._next_hb and self.peer_known():
                self._next_hb = self.t + 1.0
                self.client.mav.heartbeat_send(self.gcs_type, ml.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            if self.streaming is not None and self.t >= self._next_sp and self.peer_known():
                self._next_sp = self.t + 0.05
                self.send_position(*self.streaming)
            self.drain()

    def drain(self) -> None:
        while True:
            m = self.client.recv_match(blocking=False)
            if m is None:
                return
            if m.get_type() != "BAD_DATA":
                self.msgs.append(m)

    def peer_known(self) -> bool:
        return bool(self.client.clients)

    def run_until(self, pred, max_sim_s: float) -> bool:
        end = self.t + max_sim_s
        while self.t < end:
            self.step()
            if pred():
                return True
            time.sleep(0)  # let the loopback datagrams land
        return pred()

    def take(self, mtype: str) -> list:
        out = [m for m in self.msgs if m.get_type() == mtype]
        self.msgs = [m for m in self.msgs if m.get_type() != mtype]
        return out

    def last(self, mtype: str):
        found = [m for m in self.msgs if m.get_type() == mtype]
        return found[-1] if found else None

    def command(self, cmd: int, *params: float) -> int:
        """Send COMMAND_LONG, step until its ack arrives, return the result."""
        p = list(params) + [0.0] * (7 - len(params))
        self.take("COMMAND_ACK")
        for attempt in range(3):  # as a bridge does: a datagram can be lost (or eaten by garbage before it)
            self.client.mav.command_long_send(1, 1, cmd, attempt, *p)
            ok = self.run_until(lambda: any(m.command == cmd for m in self.msgs if m.get_type() == "COMMAND_ACK"), 0.3)
            if ok:
                break
        assert ok, f"no COMMAND_ACK for command {cmd}"
        acks = [m for m in self.take("COMMAND_ACK") if m.command == cmd]
        return acks[0].result

    def set_mode(self, main: int, sub: int = 0) -> int:
        return self.command(ml.MAV_CMD_DO_SET_MODE, ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def arm(self) -> int:
        return self.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def send_position(self, x: float, y: float, z: float, yaw: float = 0.0) -> None:
        """A position + yaw setpoint given in ENU, converted to NED for the wire."""
        n = ned_enu((x, y, z))
        mask = 0b0000_1001_1111_1000  # ignore velocity, acceleration, yaw rate
        self.client.mav.set_position_target_local_ned_send(
            0, 1, 1, ml.MAV_FRAME_LOCAL_NED, mask, n[0], n[1], n[2], 0, 0, 0, 0, 0, 0, yaw_ned_enu(yaw), 0
        )

    def heartbeat_mode(self) -> tuple[int, int]:
        hb = self.last("HEARTBEAT")
        assert hb is not None, "no heartbeat received"
        return decode_px4_custom_mode(hb.custom_mode)

    def wait_heartbeat_mode(self, mode: tuple[int, int], max_sim_s: float = 3.0) -> bool:
        return self.run_until(lambda: self.last("HEARTBEAT") is not None and self.heartbeat_mode() == mode, max_sim_s)

    def position_enu(self) -> np.ndarray:
        m = self.last("LOCAL_POSITION_NED")
        assert m is not None, "no LOCAL_POSITION_NED received"
        return ned_enu((m.x, m.y, m.z))

    def ready_and_streaming(self, target=(0.0, 0.0, 2.0, 0.0)) -> None:
        """Wait for the estimator, stream setpoints for 1.5 s, switch to OFFBOARD, arm."""
        assert self.run_until(lambda: self.last("LOCAL_POSITION_NED") is not None, 5.0)
        self.streaming = target
        self.step(150)
        assert self.set_mode(OFFBOARD) == ml.MAV_RESULT_ACCEPTED
        assert self.arm() == ml.MAV_RESULT_ACCEPTED


@pytest.fixture
def h():
    harness = Harness()
    yield harness
    harness.close()


# ---------------------------------------------------------------------------------------------
# pure conversions
# ---------------------------------------------------------------------------------------------


def test_custom_mode_bits_round_trip():
    assert px4_custom_mode(6) == 6 << 16 == 393216
    assert px4_custom_mode(4, 6) == (4 << 16) | (6 << 24)
    for main, sub in [(1, 0), (3, 0), (4, 2), (4, 3), (4, 6), (6, 0)]:
        assert decode_px4_custom_mode(px4_custom_mode(main, sub)) == (main, sub)


def test_frame_conversions_are_involutions_and_consistent():
    v = np.array([1.0, 2.0, 3.0])
    assert np.allclose(ned_enu(v), [2.0, 1.0, -3.0])
    assert np.allclose(ned_enu(ned_enu(v)), v)
    for yaw in np.linspace(-3, 3, 13):
        assert math.isclose(math.cos(yaw_ned_enu(yaw_ned_enu(yaw))), math.cos(yaw), abs_tol=1e-12)
    # facing east in ENU (yaw 0) is heading 90° in NED
    assert math.isclose(yaw_ned_enu(0.0), math.pi / 2)
    # level, facing north (ENU yaw π/2) ↔ identity attitude in NED/FRD
    q_enu = np.array([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    assert np.allclose(np.abs(quat_enu_flu_to_ned_frd(q_enu)), [1, 0, 0, 0], atol=1e-12)
    q = np.array([0.9, 0.1, -0.2, 0.3])
    q /= np.linalg.norm(q)
    back = quat_ned_frd_to_enu_flu(quat_enu_flu_to_ned_frd(q))
    assert np.allclose(back, q if q[0] >= 0 else -q, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# over UDP
# ---------------------------------------------------------------------------------------------


def test_heartbeat_as_px4(h):
    assert h.run_until(lambda: h.last("HEARTBEAT") is not None, 2.0)
    hb = h.last("HEARTBEAT")
    assert hb.type == ml.MAV_TYPE_QUADROTOR
    assert hb.autopilot == ml.MAV_AUTOPILOT_PX4
    assert hb.base_mode & ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED
    assert decode_px4_custom_mode(hb.custom_mode) == (POSCTL, 0)
    assert hb.get_srcSystem() == 1
    assert hb.get_msgbuf()[0] == 0xFD, "MAVLink 2 framing expected"
    # 1 Hz
    h.take("HEARTBEAT")
    h.step(300)
    assert 2 <= len(h.take("HEARTBEAT")) <= 4


def test_telemetry_streams(h):
    h.step(300)  # 3 s: estimator valid after 2 s
    counts = {t: len(h.take(t)) for t in ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "EXTENDED_SYS_STATE", "BATTERY_STATUS", "SYS_STATUS")}
    h.step(100)
    one_s = {t: len(h.take(t)) for t in counts}
    assert 30 <= one_s["LOCAL_POSITION_NED"] <= 51
    assert 45 <= one_s["ATTITUDE_QUATERNION"] <= 51
    assert one_s["EXTENDED_SYS_STATE"] >= 1
    assert 1 <= one_s["BATTERY_STATUS"] <= 2
    assert 1 <= one_s["SYS_STATUS"] <= 2
    h.step(5)
    ext = h.last("EXTENDED_SYS_STATE")
    assert ext.landed_state == ml.MAV_LANDED_STATE_ON_GROUND
    bat = h.last("BATTERY_STATUS")
    assert 95 <= bat.battery_remaining <= 100
    assert 16000 < sum(v for v in bat.voltages if v != 65535) < 17000


def test_no_local_position_before_estimator_is_valid(h):
    h.step(100)  # 1 s < estimator_init_s
    assert h.take("LOCAL_POSITION_NED") == []
    h.step(150)
    assert h.take("LOCAL_POSITION_NED")


def test_arm_refused_when_not_ready_with_statustext_after_gcs_heartbeat():
    # an onboard-controller heartbeat is not a GCS: PX4 sends no STATUSTEXT then
    h = Harness(gcs_type=ml.MAV_TYPE_ONBOARD_CONTROLLER)
    try:
        h.step(20)
        assert h.arm() in (ml.MAV_RESULT_DENIED, ml.MAV_RESULT_TEMPORARILY_REJECTED)
        h.step(10)
        assert h.take("STATUSTEXT") == []
    finally:
        h.close()
    h = Harness()
    try:
        assert h.run_until(lambda: h.ap.status().gcs_seen, 2.5)
        assert not h.ap.status().estimator_valid
        assert h.arm() in (ml.MAV_RESULT_DENIED, ml.MAV_RESULT_TEMPORARILY_REJECTED)
        h.step(5)
        texts = h.take("STATUSTEXT")
        assert texts, "a refused arm must say why once a GCS heartbeat was seen"
        assert all(len(t.text) <= 50 for t in texts)
        full = "".join(t.text for t in sorted(texts, key=lambda t: t.chunk_seq))
        assert "Arming denied" in full and "position" in full
        if len(texts) > 1:
            assert len({t.id for t in texts}) == 1 and texts[0].id != 0
        assert not h.ap.armed
        hb_armed = h.last("HEARTBEAT").base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED
        assert not hb_armed
    finally:
        h.close()


def test_offboard_refused_without_setpoints_accepted_with_a_stream(h):
    assert h.run_until(lambda: h.last("LOCAL_POSITION_NED") is not None, 5.0)
    assert h.set_mode(OFFBOARD) == ml.MAV_RESULT_TEMPORARILY_REJECTED
    h.step(150)
    assert h.heartbeat_mode() == (POSCTL, 0)
    # a single setpoint is not a stream
    h.send_position(0, 0, 2)
    h.step(2)
    assert h.set_mode(OFFBOARD) == ml.MAV_RESULT_TEMPORARILY_REJECTED
    # arming in OFFBOARD is refused too while there is no stream: checked via a stream that stopped
    h.streaming = (0.0, 0.0, 2.0, 0.0)
    h.step(150)
    h.take("COMMAND_ACK")
    h.client.mav.command_long_send(1, 1, ml.MAV_CMD_DO_SET_MODE, 0, ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, OFFBOARD, 0, 0, 0, 0, 0)
    h.step(20)
    acks = [a for a in h.take("COMMAND_ACK") if a.command == ml.MAV_CMD_DO_SET_MODE]
    assert acks and all(a.result == ml.MAV_RESULT_ACCEPTED for a in acks)
    assert len(acks) == 2, "PX4 may acknowledge a mode change twice; the sim does, so bridges cope"
    assert h.wait_heartbeat_mode((OFFBOARD, 0))
    h.streaming = None
    h.step(100)
    assert h.arm() == ml.MAV_RESULT_TEMPORARILY_REJECTED
    assert not h.ap.armed


def test_takeoff_to_2m_via_position_setpoints(h):
    h.ready_and_streaming((0.0, 0.0, 2.0, 0.0))
    assert h.run_until(lambda: h.last("HEARTBEAT").base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED, 1.5)
    assert h.run_until(lambda: abs(h.position_enu()[2] - 2.0) < 0.05, 10.0)
    h.step(300)
    p = h.position_enu()
    assert abs(p[2] - 2.0) < 0.05 and math.hypot(p[0], p[1]) < 0.1
    assert h.last("EXTENDED_SYS_STATE").landed_state == ml.MAV_LANDED_STATE_IN_AIR
    # the true altitude differs from the reported one only by the drift
    true_z = h.vehicle.true_state.position_m[2]
    assert abs(true_z - 2.0) < 0.2
    # fly to a goal 2 m east with a heading: velocity stays within the limit
    h.streaming = (2.0, 0.0, 2.0, math.pi / 2)
    vmax = 0.0
    for _ in range(600):
        h.step()
        m = h.last("LOCAL_POSITION_NED")
        vmax = max(vmax, math.hypot(m.vx, m.vy))
    assert np.allclose(h.position_enu(), [2.0, 0.0, 2.0], atol=0.1)
    assert vmax <= h.vehicle.params.xy_vel_max_m_s + 0.1
    att = h.last("ATTITUDE_QUATERNION")
    q_enu = quat_ned_frd_to_enu_flu((att.q1, att.q2, att.q3, att.q4))
    yaw = math.atan2(2 * (q_enu[0] * q_enu[3] + q_enu[1] * q_enu[2]), 1 - 2 * (q_enu[2] ** 2 + q_enu[3] ** 2))
    assert abs(yaw - math.pi / 2) < 0.1


def _fly_then_stop_setpoints(h: Harness) -> float:
    h.ready_and_streaming((0.0, 0.0, 3.0, 0.0))
    assert h.run_until(lambda: abs(h.position_enu()[2] - 3.0) < 0.05, 12.0)
    h.step(100)
    h.streaming = None
    return h.t


def test_offboard_loss_failsafe_descends_by_default(h):
    t_stop = _fly_then_stop_setpoints(h)
    assert h.run_until(lambda: h.ap.status().failsafe, 2.0)
    assert 0.95 <= h.t - t_stop <= 1.2, "COM_OF_LOSS_T = 1 s"
    assert h.wait_heartbeat_mode((AUTO, SUB_LAND))
    z0 = h.position_enu()[2]
    h.step(200)
    assert h.position_enu()[2] < z0 - 0.8, "the default fallback descends"
    # it lands and disarms itself
    assert h.run_until(lambda: not h.ap.armed, 15.0)
    assert h.vehicle.on_ground
    assert h.run_until(lambda: not h.last("HEARTBEAT").base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED, 1.5)


def test_offboard_loss_holds_when_com_obl_rc_act_says_so(h):
    assert h.run_until(lambda: h.last("HEARTBEAT") is not None, 2.0)
    # read COM_OF_LOSS_T and COM_OBL_RC_ACT as a bridge would, then set the fallback to Hold (5)
    h.client.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
    assert h.run_until(lambda: any(m.param_id == "COM_OF_LOSS_T" for m in h.msgs if m.get_type() == "PARAM_VALUE"), 1.0)
    pv = [m for m in h.take("PARAM_VALUE") if m.param_id == "COM_OF_LOSS_T"][0]
    assert pv.param_type == ml.MAV_PARAM_TYPE_REAL32 and math.isclose(pv.param_value, 1.0)
    h.client.mav.param_request_read_send(1, 1, b"COM_OBL_RC_ACT", -1)
    assert h.run_until(lambda: any(m.param_id == "COM_OBL_RC_ACT" for m in h.msgs if m.get_type() == "PARAM_VALUE"), 1.0)
    pv = [m for m in h.take("PARAM_VALUE") if m.param_id == "COM_OBL_RC_ACT"][0]
    assert pv.param_type == ml.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 0, "INT32 parameters are bytewise-encoded"
    hold = struct.unpack("<f", struct.pack("<i", 5))[0]
    h.client.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", hold, ml.MAV_PARAM_TYPE_INT32)
    assert h.run_until(lambda: h.last("PARAM_VALUE") is not None, 1.0)
    assert h.ap.param("COM_OBL_RC_ACT") == 5
    t_stop = _fly_then_stop_setpoints(h)
    assert h.run_until(lambda: h.ap.status().failsafe, 2.0)
    assert 0.95 <= h.t - t_stop <= 1.2
    assert h.wait_heartbeat_mode((AUTO, SUB_LOITER))
    z0 = h.position_enu()[2]
    h.step(500)
    assert abs(h.position_enu()[2] - z0) < 0.1, "Hold keeps the altitude"
    assert h.ap.armed
    # setpoints again: PX4 returns to OFFBOARD
    h.streaming = (0.0, 0.0, 3.0, 0.0)
    assert h.wait_heartbeat_mode((OFFBOARD, 0), 3.0)


def test_param_set_with_a_plain_float_is_refused_for_an_int_param(h):
    assert h.run_until(lambda: h.last("HEARTBEAT") is not None, 2.0)
    h.client.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", 5.0, ml.MAV_PARAM_TYPE_INT32)
    assert h.run_until(lambda: h.last("PARAM_VALUE") is not None, 1.0)
    assert h.ap.param("COM_OBL_RC_ACT") == 0


def test_land_and_auto_disarm(h):
    h.ready_and_streaming((0.0, 0.0, 2.0, 0.0))
    assert h.run_until(lambda: abs(h.position_enu()[2] - 2.0) < 0.05, 10.0)
    assert h.command(ml.MAV_CMD_NAV_LAND) == ml.MAV_RESULT_ACCEPTED
    assert h.wait_heartbeat_mode((AUTO, SUB_LAND))
    assert h.run_until(lambda: h.last("EXTENDED_SYS_STATE").landed_state == ml.MAV_LANDED_STATE_LANDING, 1.0)
    assert h.run_until(lambda: h.vehicle.on_ground, 10.0)
    t_ground = h.t
    assert h.run_until(lambda: not h.ap.armed, 5.0)
    assert 2.0 <= h.t - t_ground <= 3.0, "PX4 disarms 2 s after landing"
    assert h.run_until(lambda: h.last("EXTENDED_SYS_STATE").landed_state == ml.MAV_LANDED_STATE_ON_GROUND, 1.0)
    # arming is refused in Land mode
    assert h.arm() == ml.MAV_RESULT_DENIED


def test_disarm_when_no_takeoff_within_10s(h):
    assert h.run_until(lambda: h.last("LOCAL_POSITION_NED") is not None, 5.0)
    p = h.position_enu()
    h.streaming = (float(p[0]), float(p[1]), float(p[2]), 0.0)  # a setpoint on the ground
    h.step(150)
    assert h.set_mode(OFFBOARD) == ml.MAV_RESULT_ACCEPTED
    assert h.arm() == ml.MAV_RESULT_ACCEPTED
    t_arm = h.t
    assert h.run_until(lambda: not h.ap.armed, 12.0)
    assert 9.9 <= h.t - t_arm <= 10.5


def test_takeoff_command_and_hold_mode(h):
    assert h.run_until(lambda: h.last("LOCAL_POSITION_NED") is not None, 5.0)
    assert h.command(ml.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"), float("nan")) == ml.MAV_RESULT_DENIED
    assert h.arm() == ml.MAV_RESULT_ACCEPTED  # in POSCTL, as SITL without RC
    assert h.command(ml.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"), 1.5) == ml.MAV_RESULT_ACCEPTED
    assert h.run_until(lambda: h.ap.mode == (AUTO, SUB_LOITER), 10.0)
    h.step(200)
    assert abs(h.position_enu()[2] - 1.5) < 0.1


def test_unknown_command_is_unsupported_and_garbage_is_ignored(h):
    assert h.run_until(lambda: h.last("HEARTBEAT") is not None, 2.0)
    assert h.command(ml.MAV_CMD_DO_SET_SERVO, 1, 1500) == ml.MAV_RESULT_UNSUPPORTED
    # raw garbage on the socket must not hurt
    h.client.write(b"\xfd\x09garbage-not-mavlink" * 3)
    h.step(10)
    assert h.command(ml.MAV_CMD_REQUEST_MESSAGE, 148) == ml.MAV_RESULT_ACCEPTED
    assert h.run_until(lambda: h.last("AUTOPILOT_VERSION") is not None, 1.0)
    assert h.last("AUTOPILOT_VERSION").capabilities & ml.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE


def test_constructor_validates():
    with pytest.raises(ValueError, match="params"):
        SimAutopilot(Quadrotor(), "udpout:127.0.0.1:9", params={"NOPE": 1})
    with pytest.raises(ValueError, match="COM_OBL_RC_ACT"):
        SimAutopilot(Quadrotor(), "udpout:127.0.0.1:9", params={"COM_OBL_RC_ACT": 42})
    with pytest.raises(ValueError, match="vehicle"):
        SimAutopilot(object(), "udpout:127.0.0.1:9")  # type: ignore[arg-type]


def _param_value(h: Harness, name: str):
    assert h.run_until(lambda: any(m.param_id == name for m in h.msgs if m.get_type() == "PARAM_VALUE"), 1.0), f"no PARAM_VALUE for {name}"
    return [m for m in h.take("PARAM_VALUE") if m.param_id == name][-1]


def test_xy_gain_params_read_the_vehicles_gains_and_param_set_applies_them(h):
    assert h.run_until(lambda: h.last("HEARTBEAT") is not None, 2.0)
    for name, field in (("MPC_XY_P", "pos_gain_xy"), ("MPC_XY_VEL_P_ACC", "vel_gain_xy"),
                        ("MPC_XY_VEL_I_ACC", "vel_int_xy"), ("MPC_XY_VEL_D_ACC", "vel_deriv_xy")):
        h.client.mav.param_request_read_send(1, 1, name.encode(), -1)
        pv = _param_value(h, name)
        assert pv.param_type == ml.MAV_PARAM_TYPE_REAL32
        assert math.isclose(pv.param_value, getattr(h.vehicle.params, field), rel_tol=1e-6)
    h.client.mav.param_set_send(1, 1, b"MPC_XY_VEL_P_ACC", 4.0, ml.MAV_PARAM_TYPE_REAL32)
    pv = _param_value(h, "MPC_XY_VEL_P_ACC")
    assert math.isclose(pv.param_value, 4.0, rel_tol=1e-6)
    assert h.vehicle.params.vel_gain_xy == pytest.approx(4.0)
    h.client.mav.param_set_send(1, 1, b"MPC_XY_P", 1.8, ml.MAV_PARAM_TYPE_REAL32)
    assert math.isclose(_param_value(h, "MPC_XY_P").param_value, 1.8, rel_tol=1e-6)
    assert h.vehicle.params.pos_gain_xy == pytest.approx(1.8, rel=1e-6)
    assert h.vehicle.params.vel_gain_xy == pytest.approx(4.0), "one PARAM_SET leaves the other gains"


@pytest.mark.parametrize("name, value", [("MPC_XY_P", 2.5), ("MPC_XY_VEL_P_ACC", 1.0), ("MPC_XY_VEL_P_ACC", 5.5),
                                         ("MPC_XY_VEL_D_ACC", 0.0), ("MPC_XY_VEL_I_ACC", float("nan"))])
def test_xy_gain_param_set_outside_px4s_range_is_refused_with_the_old_value(h, name, value):
    assert h.run_until(lambda: h.last("HEARTBEAT") is not None, 2.0)
    before = h.ap.param(name)
    params_before = h.vehicle.params
    h.client.mav.param_set_send(1, 1, name.encode(), value, ml.MAV_PARAM_TYPE_REAL32)
    pv = _param_value(h, name)
    assert math.isclose(pv.param_value, before, rel_tol=1e-6), "PARAM_VALUE answers with the value kept"
    assert h.ap.param(name) == before and h.vehicle.params == params_before


def test_xy_gain_overrides_in_the_constructor_reach_the_vehicle():
    harness = Harness(params={"MPC_XY_P": 1.5, "MPC_XY_VEL_I_ACC": 1.0})
    try:
        assert harness.vehicle.params.pos_gain_xy == 1.5 and harness.vehicle.params.vel_int_xy == 1.0
        assert harness.ap.param("MPC_XY_VEL_P_ACC") == harness.vehicle.params.vel_gain_xy
    finally:
        harness.close()
    with pytest.raises(ValueError, match="MPC_XY_VEL_P_ACC"):
        SimAutopilot(Quadrotor(), "udpout:127.0.0.1:9", params={"MPC_XY_VEL_P_ACC": 9.0})


# ---------------------------------------------------------------------------------------------
# external vision (ODOMETRY) fused as EKF2 does, and setpoints with acceleration feed-forward
# ---------------------------------------------------------------------------------------------


def _send_odometry(h: Harness, pos_enu, reset: int = 0, frame: int = ml.MAV_FRAME_LOCAL_NED) -> None:
    n = ned_enu(pos_enu)
    nan = float("nan")
    h.client.mav.odometry_send(int(h.t * 1e6), frame, ml.MAV_FRAME_LOCAL_NED, *map(float, n), [1.0, 0.0, 0.0, 0.0],
                               0.0, 0.0, 0.0, nan, nan, nan, [nan] * 21, [nan] * 21, reset, ml.MAV_ESTIMATOR_TYPE_VIO, 100)


def _vio_stream(h: Harness, offset, seconds: float, reset: int = 0) -> None:
    """Stream the vehicle's own VIO pose + ``offset`` (ENU) at 50 Hz for ``seconds`` of sim time."""
    for _ in range(int(seconds / 0.02)):
        vio = np.asarray(h.vehicle.vio_state().position_m)
        _send_odometry(h, vio + np.asarray(offset, dtype=float), reset)
        h.run_until(lambda: False, 0.02)


def test_odometry_is_ignored_until_ekf2_ev_ctrl_asks_for_it(h):
    assert h.run_until(lambda: h.last("LOCAL_POSITION_NED") is not None, 5.0)
    _vio_stream(h, (0.3, 0.0, 0.0), 0.5)
    assert h.ap.external_vision["fused"] == 0
    assert h.vehicle.estimate_offset_m == pytest.approx((0.0, 0.0, 0.0))


def test_odometry_moves_the_estimate_onto_the_vision_and_a_reset_at_once():
    h = Harness(params={"EKF2_EV_CTRL": 15, "EKF2_GPS_CTRL": 0, "EKF2_HGT_REF": 3})
    try:
        assert h.run_until(lambda: h.last("LOCAL_POSITION_NED") is not None, 5.0)
        _vio_stream(h, (0.0, 0.0, 0.0), 0.3)  # the first sample anchors the estimate
        truth = np.asarray(h.vehicle.true_state.position_m)
        _vio_stream(h, (0.2, -0.1, 0.0), 1.5)
        assert h.ap.external_vision["fused"] > 60 and h.ap.external_vision["active"]
        assert h.vehicle.estimate_offset_m[:2] == pytest.approx((0.2, -0.1), abs=0.01)
        h.drain()
        est = h.position_enu()  # what PX4 reports: the vision's pose
        vio = np.asarray(h.vehicle.vio_state().position_m)
        assert est[:2] == pytest.approx(vio[:2] + (0.2, -0.1), abs=0.02)
        assert np.asarray(h.vehicle.true_state.position_m)[:2] == pytest.approx(truth[:2], abs=1e-6)  # the body did not move
        # a jump beyond the gate without a reset is rejected; with a new reset counter it is taken at once
        _vio_stream(h, (1.5, 0.0, 0.0), 0.1)
        assert h.ap.external_vision["rejected"] > 0 and h.vehicle.estimate_offset_m[0] == pytest.approx(0.2, abs=0.01)
        _send_odometry(h, np.asarray(h.vehicle.vio_state().position_m) + (1.5, 0.0, 0.0), reset=1)
        h.run_until(lambda: h.ap.external_vision["reset_counter"] == 1, 0.5)
        assert h.vehicle.estimate_offset_m[0] == pytest.approx(1.5, abs=0.02)
        h.run_until(lambda: False, 1.0)
        assert not h.ap.external_vision["active"]  # the stream stopped: EV timed out
    finally:
        h.close()


def test_odometry_in_another_frame_is_not_fused():
    h = Harness(params={"EKF2_EV_CTRL": 15})
    try:
        assert h.run_until(lambda: h.last("LOCAL_POSITION_NED") is not None, 5.0)
        for _ in range(10):
            _send_odometry(h, (0.5, 0.0, 0.1), frame=ml.MAV_FRAME_LOCAL_FRD)
            h.run_until(lambda: False, 0.02)
        assert h.ap.external_vision["fused"] == 0
    finally:
        h.close()


def test_acceleration_feed_forward_of_a_setpoint_reaches_the_controller(h):
    h.ready_and_streaming()
    h.run_until(lambda: h.position_enu()[2] > 1.9, 10.0)
    h.streaming = None
    n = ned_enu((0.0, 0.0, 2.0))
    a = ned_enu((1.0, 0.0, 0.0))
    v0 = np.asarray(h.vehicle.true_state.velocity_m_s)
    for _ in range(6):  # position held, +1 m/s² east as feed-forward: the vehicle accelerates east at first
        mask = ml.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE  # position, velocity (0) and acceleration used
        h.client.mav.set_position_target_local_ned_send(0, 1, 1, ml.MAV_FRAME_LOCAL_NED, mask, *map(float, n), 0.0, 0.0, 0.0,
                                                        *map(float, a), 0.0, 0.0)
        h.run_until(lambda: False, 0.05)
    assert h.vehicle.true_state.velocity_m_s[0] - v0[0] > 0.08
    assert h.ap._offboard.acc[0] == pytest.approx(1.0)
