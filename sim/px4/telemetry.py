"""The PX4 stand-in's telemetry: the messages it streams and those it sends on request.

Streams, at rates SET_MESSAGE_INTERVAL can change (a negative interval stops one, 0 restores its
default): HEARTBEAT (``MAV_TYPE_QUADROTOR``, ``MAV_AUTOPILOT_PX4``, ``base_mode`` with
``CUSTOM_MODE_ENABLED`` and ``SAFETY_ARMED`` when armed, PX4's ``custom_mode``), LOCAL_POSITION_NED
(once the estimator is valid), ATTITUDE_QUATERNION, EXTENDED_SYS_STATE, BATTERY_STATUS, SYS_STATUS.
Positions and attitude are the vehicle's *estimate* (with its drift), not the truth; with
``send_hil_state`` also HIL_STATE_QUATERNION of the true state at 50 Hz (what PX4's SIH sends: position
as lat/lon/alt around home). REQUEST_MESSAGE sends any of them once, and AUTOPILOT_VERSION
(PX4 v1.16.0, MAVLink 2, bytewise parameters, SET_POSITION_TARGET_LOCAL_NED, COMMAND_INT).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Callable

import numpy as np

from sim.px4.clock import Clock
from sim.px4.conventions import ALTCTL, AUTO, MANUAL, OFFBOARD, POSCTL, SUB_LAND, SUB_TAKEOFF, ned_enu, px4_custom_mode, quat_enu_flu_to_ned_frd

if TYPE_CHECKING:
    from sim.px4.commander import Commander
    from sim.px4.estimator import Estimator
    from sim.px4.land_detector import LandDetector
    from sim.px4.link import MavlinkEndpoint
    from sim.px4.settings import AutopilotParams
    from sim.vehicle import Quadrotor

__all__ = ["STREAMS_DEFAULT_HZ", "STREAM_IDS", "Telemetry"]

_EARTH_R_M = 6378137.0
_AUTOPILOT_VERSION_ID = 148

#: Default rates (Hz) of the streamed messages.
STREAMS_DEFAULT_HZ = {
    "HEARTBEAT": 1.0,
    "LOCAL_POSITION_NED": 50.0,
    "ATTITUDE_QUATERNION": 50.0,
    "EXTENDED_SYS_STATE": 5.0,
    "BATTERY_STATUS": 1.0,
    "SYS_STATUS": 1.0,
}
#: MAVLink message ids of the messages it can stream or send on request.
STREAM_IDS = {
    "HEARTBEAT": 0,
    "SYS_STATUS": 1,
    "LOCAL_POSITION_NED": 32,
    "ATTITUDE_QUATERNION": 31,
    "BATTERY_STATUS": 147,
    "EXTENDED_SYS_STATE": 245,
    "HIL_STATE_QUATERNION": 115,
}


class Telemetry:
    """The stream schedule and the composition of each message from the other parts' state."""

    def __init__(self, *, vehicle: Quadrotor, clock: Clock, link: MavlinkEndpoint, commander: Commander, estimator: Estimator,
                 land: LandDetector, settings: AutopilotParams) -> None:
        self._vehicle = vehicle
        self._clock = clock
        self._link = link
        self._commander = commander
        self._estimator = estimator
        self._land = land
        self._settings = settings
        self._period: dict[str, float] = {}
        streams = {**STREAMS_DEFAULT_HZ, **settings.stream_hz}
        if settings.send_hil_state:
            streams["HIL_STATE_QUATERNION"] = 50.0
        for name, hz in streams.items():
            self._period[name] = 0.0 if hz <= 0 else 1.0 / hz
        self._due: dict[str, float] = {name: 0.0 for name in self._period}
        self._senders: dict[str, Callable[[], None]] = {
            "HEARTBEAT": self._heartbeat,
            "LOCAL_POSITION_NED": self._local_position,
            "ATTITUDE_QUATERNION": self._attitude,
            "EXTENDED_SYS_STATE": self._extended_sys_state,
            "BATTERY_STATUS": self._battery_status,
            "HIL_STATE_QUATERNION": self._hil_state,
            "SYS_STATUS": self._sys_status,
        }

    def send_due(self) -> None:
        """Every stream whose time has come."""
        now = self._clock.now_s
        for name, period in self._period.items():
            if period <= 0:
                continue
            if now >= self._due[name]:
                self._senders[name]()
                # keep the cadence; after a long pause, restart from now
                due = self._due[name] + period
                self._due[name] = due if due > now else now + period

    def on_command(self, command: int, p: list[float], src: tuple[int, int]) -> bool:
        """REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES, SET_MESSAGE_INTERVAL; False: not telemetry's."""
        link, ml = self._link, self._link.ml
        if command == ml.MAV_CMD_REQUEST_MESSAGE:
            ok = self._send_on_request(int(p[0]))
            link.ack(command, ml.MAV_RESULT_ACCEPTED if ok else ml.MAV_RESULT_DENIED, src)
        elif command == ml.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            link.ack(command, ml.MAV_RESULT_ACCEPTED, src)
            self._autopilot_version()
        elif command == ml.MAV_CMD_SET_MESSAGE_INTERVAL:
            link.ack(command, ml.MAV_RESULT_ACCEPTED if self._set_interval(int(p[0]), p[1]) else ml.MAV_RESULT_DENIED, src)
        else:
            return False
        return True

    # ------------------------------------------------------------------------------- on request

    def _stream_name(self, msg_id: int) -> str | None:
        """The message of ``msg_id`` this vehicle can send; HIL_STATE_QUATERNION only with ``send_hil_state``
        (only a vehicle with a simulator inside, SIH, has a true state to send)."""
        for name, mid in STREAM_IDS.items():
            if name == "HIL_STATE_QUATERNION" and not self._settings.send_hil_state:
                continue
            if mid == msg_id:
                return name
        return None

    def _send_on_request(self, msg_id: int) -> bool:
        if msg_id == _AUTOPILOT_VERSION_ID:
            self._autopilot_version()
            return True
        name = self._stream_name(msg_id)
        if name is None:
            return False
        self._senders[name]()
        return True

    def _set_interval(self, msg_id: int, interval_us: float) -> bool:
        name = self._stream_name(msg_id)
        if name is None:
            return False
        if interval_us < 0:
            self._period[name] = 0.0
        elif interval_us == 0:
            self._period[name] = 1.0 / STREAMS_DEFAULT_HZ.get(name, 50.0)
        else:
            self._period[name] = max(0.002, interval_us / 1e6)
        self._due[name] = self._clock.now_s
        return True

    def _autopilot_version(self) -> None:
        ml = self._link.ml
        caps = (
            ml.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | ml.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            | ml.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | ml.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        )
        version = (1 << 24) | (16 << 16) | (0 << 8) | 255  # 1.16.0 release
        self._link.send("autopilot_version_send", caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0)

    # ------------------------------------------------------------------------------- messages

    def _base_mode(self) -> int:
        ml = self._link.ml
        main, _ = self._commander.mode
        b = ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self._commander.armed:
            b |= ml.MAV_MODE_FLAG_SAFETY_ARMED
        if main in (MANUAL, ALTCTL, POSCTL):
            b |= ml.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | ml.MAV_MODE_FLAG_STABILIZE_ENABLED
            if main == POSCTL:
                b |= ml.MAV_MODE_FLAG_GUIDED_ENABLED
        elif main in (AUTO, OFFBOARD):
            b |= ml.MAV_MODE_FLAG_AUTO_ENABLED | ml.MAV_MODE_FLAG_GUIDED_ENABLED | ml.MAV_MODE_FLAG_STABILIZE_ENABLED
        return b

    def _heartbeat(self) -> None:
        ml, c = self._link.ml, self._commander
        if c.failsafe_mode is not None and c.armed:
            state = ml.MAV_STATE_CRITICAL
        else:
            state = ml.MAV_STATE_ACTIVE if c.armed else ml.MAV_STATE_STANDBY
        self._link.send("heartbeat_send", ml.MAV_TYPE_QUADROTOR, ml.MAV_AUTOPILOT_PX4, self._base_mode(), px4_custom_mode(*c.mode), state)

    def _local_position(self) -> None:
        if not self._estimator.valid():
            return
        est = self._vehicle.reported_state()
        p = ned_enu(est.position_m)
        vel = ned_enu(est.velocity_m_s)
        self._link.send("local_position_ned_send", self._clock.boot_ms(), *p.tolist(), *vel.tolist())  # float64 → float

    def _attitude(self) -> None:
        v = self._vehicle
        est = v.reported_state()
        q = quat_enu_flu_to_ned_frd(est.orientation_wxyz)
        wz = v.true_state.angular_velocity_rad_s[2]
        # body rates in FRD: yaw rate about body z down = −(ENU yaw rate)
        self._link.send("attitude_quaternion_send", self._clock.boot_ms(), *q.tolist(), 0.0, 0.0, float(-wz), [0.0, 0.0, 0.0, 0.0])

    def _extended_sys_state(self) -> None:
        ml, mode = self._link.ml, self._commander.mode
        if self._land.landed:
            state = ml.MAV_LANDED_STATE_ON_GROUND
        elif mode == (AUTO, SUB_TAKEOFF):
            state = ml.MAV_LANDED_STATE_TAKEOFF
        elif mode == (AUTO, SUB_LAND):
            state = ml.MAV_LANDED_STATE_LANDING
        else:
            state = ml.MAV_LANDED_STATE_IN_AIR
        self._link.send("extended_sys_state_send", ml.MAV_VTOL_STATE_UNDEFINED, state)

    def _battery_status(self) -> None:
        ml, v = self._link.ml, self._vehicle
        P = v.params
        volts = v.battery_voltage_v()
        cell_mv = int(volts / P.battery_cells * 1000)
        voltages = [cell_mv] * P.battery_cells + [65535] * (10 - P.battery_cells)
        self._link.send(
            "battery_status_send",
            0,
            ml.MAV_BATTERY_FUNCTION_ALL,
            ml.MAV_BATTERY_TYPE_LIPO,
            32767,  # temperature unknown (INT16_MAX)
            voltages,
            int(v.battery_current_a() * 100),
            int(v.true_state.battery_consumed_mah),
            -1,
            int(round(v.battery_fraction * 100)),
        )

    def _hil_state(self) -> None:
        s, home = self._vehicle.true_state, self._settings
        q = quat_enu_flu_to_ned_frd(s.orientation_wxyz)
        east, north, up = s.position_m
        lat0 = home.home_lat_deg
        lat = lat0 + math.degrees(north / _EARTH_R_M)
        lon = home.home_lon_deg + math.degrees(east / (_EARTH_R_M * math.cos(math.radians(lat0))))
        vel = ned_enu(s.velocity_m_s)
        acc = ned_enu(np.array(s.acceleration_m_s2) + np.array([0.0, 0.0, 9.80665]))  # specific force, NED
        self._link.send(
            "hil_state_quaternion_send",
            int(self._clock.now_s * 1e6),
            [float(c) for c in q],
            0.0,
            0.0,
            float(-s.angular_velocity_rad_s[2]),
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            int(round((home.home_amsl_m + up) * 1000)),
            *(int(round(c * 100)) for c in vel),
            0,
            0,
            *(int(round(-c / 9.80665 * 1000)) for c in acc),
        )

    def _sys_status(self) -> None:
        v = self._vehicle
        sensors = 0b1111  # gyro, accel, mag, baro
        self._link.send(
            "sys_status_send",
            sensors,
            sensors,
            sensors,
            250,
            int(v.battery_voltage_v() * 1000),
            int(v.battery_current_a() * 100),
            int(round(v.battery_fraction * 100)),
            0,
            0,
            0,
            0,
            0,
            0,
        )
