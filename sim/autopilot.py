"""A MAVLink vehicle that behaves on the wire like PX4 v1.16 SITL (multicopter), flying a :class:`Quadrotor`.

It sends MAVLink 2 (dialect ``common``) over UDP, by default to ``udpout:127.0.0.1:14540`` where PX4
SITL's offboard API link sends, and answers whoever talks back on that socket. What it reproduces of
PX4, because the onboard bridge must cope with it on a real PX4:

* HEARTBEAT at 1 Hz: ``MAV_TYPE_QUADROTOR``, ``MAV_AUTOPILOT_PX4``, ``base_mode`` with
  ``CUSTOM_MODE_ENABLED`` (and ``SAFETY_ARMED`` when armed), PX4's ``custom_mode`` (main mode in bits
  16–23, sub-mode in bits 24–31; see :func:`px4_custom_mode`).
* COMMAND_LONG (and COMMAND_INT) with COMMAND_ACK: arm/disarm (refused while the estimator has no
  position yet, in OFFBOARD without a setpoint stream, in modes that prevent arming), DO_SET_MODE
  (OFFBOARD only while setpoints have streamed at > 2 Hz for ``offboard_stream_min_s``; an accepted mode
  change is acknowledged twice), NAV_TAKEOFF, NAV_LAND, REQUEST_MESSAGE, SET_MESSAGE_INTERVAL.
* STATUSTEXT (why a command was refused, failsafes) only after a GCS-type heartbeat was seen, in
  chunks of at most 50 characters (``id``/``chunk_seq`` set when there are several).
* Parameters: PARAM_REQUEST_READ / PARAM_REQUEST_LIST / PARAM_SET → PARAM_VALUE; integers are
  encoded *bytewise* in the float field, as PX4 does (``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE``).
* SET_POSITION_TARGET_LOCAL_NED (``MAV_FRAME_LOCAL_NED``; position and/or velocity per axis, yaw or yaw
  rate) in OFFBOARD; the offboard-loss failsafe after ``COM_OF_LOSS_T`` without setpoints, with the
  action of ``COM_OBL_RC_ACT``: this vehicle has no RC, so the manual modes (0 Position, 1 Altitude,
  2 Manual) fall back to descending (Land), 3 Return, 4 Land, 5 Hold, 6 Terminate and 7 Disarm cut
  the motors. The failsafe clears when setpoints stream again, on disarm or on a mode change.
* Disarm when not taking off within ``COM_DISARM_PRFLT`` (10 s) of arming; disarm ``COM_DISARM_LAND``
  (2 s) after landing.
* Telemetry: LOCAL_POSITION_NED (once the estimator is valid), ATTITUDE_QUATERNION, EXTENDED_SYS_STATE,
  BATTERY_STATUS, SYS_STATUS. Positions are the vehicle's *estimate* (with its drift), not the truth.
  HIL_STATE_QUATERNION of the true state (what PX4's SIH sends) only with ``send_hil_state``.

``map`` (ENU, body FLU) ↔ PX4 local NED (body FRD) is converted here and only here
(:func:`ned_enu`, :func:`yaw_ned_enu`, :func:`quat_enu_flu_to_ned_frd`).

All timing comes from the ``now_s`` given to :meth:`SimAutopilot.update`, so the simulator's fast
mode drives it with simulated time.
"""

from __future__ import annotations

import logging
import math
import os
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sewerdrone.geometry import matrix_to_quat_wxyz, quat_wxyz_to_matrix
from sim.vehicle import Quadrotor

log = logging.getLogger(__name__)

__all__ = [
    "AutopilotParams",
    "AutopilotStatus",
    "PX4_MAIN",
    "PX4_SUB_AUTO",
    "SimAutopilot",
    "decode_px4_custom_mode",
    "mavlink_module",
    "ned_enu",
    "px4_custom_mode",
    "px4_mode_name",
    "quat_enu_flu_to_ned_frd",
    "quat_ned_frd_to_enu_flu",
    "yaw_ned_enu",
]

# ---------------------------------------------------------------------------------------------
# PX4 custom modes (px4_custom_mode.h)
# ---------------------------------------------------------------------------------------------

#: PX4 main modes (``custom_mode`` bits 16–23).
PX4_MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
#: PX4 AUTO sub-modes (``custom_mode`` bits 24–31).
PX4_SUB_AUTO = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6, "FOLLOW_TARGET": 8, "PRECLAND": 9}

MANUAL, ALTCTL, POSCTL, AUTO, OFFBOARD = 1, 2, 3, 4, 6
SUB_TAKEOFF, SUB_LOITER, SUB_RTL, SUB_LAND = 2, 3, 5, 6

_MODE_NAMES = {
    (MANUAL, 0): "MANUAL",
    (ALTCTL, 0): "ALTCTL",
    (POSCTL, 0): "POSCTL",
    (AUTO, SUB_TAKEOFF): "AUTO.TAKEOFF",
    (AUTO, SUB_LOITER): "AUTO.LOITER",
    (AUTO, SUB_RTL): "AUTO.RTL",
    (AUTO, SUB_LAND): "AUTO.LAND",
    (OFFBOARD, 0): "OFFBOARD",
}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4's HEARTBEAT ``custom_mode``: ``main_mode << 16 | sub_mode << 24``."""
    return (int(main_mode) & 0xFF) << 16 | (int(sub_mode) & 0xFF) << 24


def decode_px4_custom_mode(custom_mode: int) -> tuple[int, int]:
    """``(main_mode, sub_mode)`` of a PX4 HEARTBEAT ``custom_mode``."""
    c = int(custom_mode)
    return (c >> 16) & 0xFF, (c >> 24) & 0xFF


def px4_mode_name(main_mode: int, sub_mode: int = 0) -> str:
    """A readable name (``"OFFBOARD"``, ``"AUTO.LAND"``) of a PX4 mode."""
    return _MODE_NAMES.get((main_mode, sub_mode if main_mode == AUTO else 0), f"MODE({main_mode}.{sub_mode})")


# ---------------------------------------------------------------------------------------------
# ENU/FLU ↔ NED/FRD: the one place of the simulator where frames are converted
# ---------------------------------------------------------------------------------------------

_R_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_R_FLU_FRD = np.diag([1.0, -1.0, -1.0])


def ned_enu(v) -> np.ndarray:
    """Convert a vector between ENU and NED (the map is its own inverse): ``(x, y, z) → (y, x, -z)``."""
    a = np.asarray(v, dtype=float).reshape(3)
    return np.array([a[1], a[0], -a[2]])


def yaw_ned_enu(yaw_rad: float) -> float:
    """Convert a heading between ENU (from +x/east, counter-clockwise) and NED (from north, clockwise);
    its own inverse."""
    return math.atan2(math.cos(yaw_rad), math.sin(yaw_rad))  # = wrap(π/2 − yaw)


def quat_enu_flu_to_ned_frd(wxyz) -> np.ndarray:
    """Attitude of body FLU in ENU → attitude of body FRD in NED (``wxyz``), as PX4 reports it."""
    R = _R_NED_ENU @ quat_wxyz_to_matrix(wxyz) @ _R_FLU_FRD
    return matrix_to_quat_wxyz(R)


def quat_ned_frd_to_enu_flu(wxyz) -> np.ndarray:
    """Attitude of body FRD in NED (PX4) → attitude of body FLU in ENU (``map``), ``wxyz``."""
    R = _R_NED_ENU @ quat_wxyz_to_matrix(wxyz) @ _R_FLU_FRD
    return matrix_to_quat_wxyz(R)


def mavlink_module() -> Any:
    """pymavlink's ``mavutil`` set up for MAVLink 2 with the ``common`` dialect."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    mavutil.set_dialect("common")
    return mavutil


# ---------------------------------------------------------------------------------------------
# Settings and status
# ---------------------------------------------------------------------------------------------

_EARTH_R_M = 6378137.0
_REAL32 = 9
_INT32 = 6

#: PX4 parameters this vehicle knows: name → (default, MAV_PARAM_TYPE).
DEFAULT_PX4_PARAMS: dict[str, tuple[float, int]] = {
    "COM_OF_LOSS_T": (1.0, _REAL32),
    "COM_OBL_RC_ACT": (0, _INT32),
    "COM_DISARM_LAND": (2.0, _REAL32),
    "COM_DISARM_PRFLT": (10.0, _REAL32),
    "MIS_TAKEOFF_ALT": (2.5, _REAL32),
    "MPC_LAND_SPEED": (0.7, _REAL32),
    "NAV_DLL_ACT": (0, _INT32),
    "COM_RC_IN_MODE": (4, _INT32),
    # the horizontal position controller (mc_pos_control); initialised from the vehicle's gains
    "MPC_XY_P": (0.95, _REAL32),
    "MPC_XY_VEL_P_ACC": (1.8, _REAL32),
    "MPC_XY_VEL_I_ACC": (0.4, _REAL32),
    "MPC_XY_VEL_D_ACC": (0.2, _REAL32),
    # EKF2's aiding sources (PX4 v1.16 defaults: GPS and baro on, external vision off)
    "EKF2_EV_CTRL": (0, _INT32),
    "EKF2_HGT_REF": (1, _INT32),
    "EKF2_GPS_CTRL": (7, _INT32),
    "EKF2_BARO_CTRL": (1, _INT32),
    "EKF2_RNG_CTRL": (1, _INT32),
    "EKF2_MAG_TYPE": (0, _INT32),
    "EKF2_EV_NOISE_MD": (0, _INT32),
    "EKF2_EV_DELAY": (0.0, _REAL32),
    "EKF2_EVP_NOISE": (0.1, _REAL32),
    "EKF2_EVV_NOISE": (0.1, _REAL32),
    "EKF2_EVA_NOISE": (0.1, _REAL32),
}
#: MPC_XY_* parameter → the Quadrotor.set_xy_gains keyword and VehicleParams field it drives
_XY_GAIN_PARAMS = {
    "MPC_XY_P": ("pos_p", "pos_gain_xy"),
    "MPC_XY_VEL_P_ACC": ("vel_p", "vel_gain_xy"),
    "MPC_XY_VEL_I_ACC": ("vel_i", "vel_int_xy"),
    "MPC_XY_VEL_D_ACC": ("vel_d", "vel_deriv_xy"),
}
#: PX4 v1.16's documented ranges (src/modules/*/..._params.c @min/@max); the MPC_XY_* ones are in
#: mc_pos_control/multicopter_position_control_gain_params.c
_PARAM_RANGES = {
    "COM_OF_LOSS_T": (0.0, 60.0),
    "COM_OBL_RC_ACT": (0, 7),
    "COM_DISARM_LAND": (-1.0, 20.0),
    "COM_DISARM_PRFLT": (-1.0, 20.0),
    "MIS_TAKEOFF_ALT": (0.0, 100.0),
    "MPC_LAND_SPEED": (0.2, 3.0),
    "NAV_DLL_ACT": (0, 6),
    "COM_RC_IN_MODE": (0, 4),
    "MPC_XY_P": (0.0, 2.0),
    "MPC_XY_VEL_P_ACC": (1.2, 5.0),
    "MPC_XY_VEL_I_ACC": (0.0, 60.0),
    "MPC_XY_VEL_D_ACC": (0.1, 2.0),
    "EKF2_EV_CTRL": (0, 15),
    "EKF2_HGT_REF": (0, 3),
    "EKF2_GPS_CTRL": (0, 15),
    "EKF2_BARO_CTRL": (0, 1),
    "EKF2_RNG_CTRL": (0, 2),
    "EKF2_MAG_TYPE": (0, 6),
    "EKF2_EV_NOISE_MD": (0, 1),
    "EKF2_EV_DELAY": (0.0, 300.0),
    "EKF2_EVP_NOISE": (0.01, 10.0),
    "EKF2_EVV_NOISE": (0.01, 10.0),
    "EKF2_EVA_NOISE": (0.05, 10.0),
}
#: How fast the stand-in's estimator pulls its estimate onto fused external-vision positions (s); a
#: reset (a new ODOMETRY ``reset_counter``) moves it at once. A sample whose innovation exceeds
#: ``_EV_GATE_SD`` standard deviations (the larger of EKF2_EVP_NOISE and the reported one, as EKF2 with
#: EKF2_EV_NOISE_MD 0 and EKF2_EVP_GATE 5) is rejected: a late sample (a starved link) is not fused as now.
_EV_TAU_S = 0.2
_EV_GATE_SD = 5.0
#: External vision counts as lost after this long without ODOMETRY (PX4: EKF2's EV timeout).
_EV_TIMEOUT_S = 0.5

_STREAMS_DEFAULT_HZ = {
    "HEARTBEAT": 1.0,
    "LOCAL_POSITION_NED": 50.0,
    "ATTITUDE_QUATERNION": 50.0,
    "EXTENDED_SYS_STATE": 5.0,
    "BATTERY_STATUS": 1.0,
    "SYS_STATUS": 1.0,
}
_STREAM_IDS = {
    "HEARTBEAT": 0,
    "SYS_STATUS": 1,
    "LOCAL_POSITION_NED": 32,
    "ATTITUDE_QUATERNION": 31,
    "BATTERY_STATUS": 147,
    "EXTENDED_SYS_STATE": 245,
    "HIL_STATE_QUATERNION": 115,
}


@dataclass(frozen=True)
class AutopilotParams:
    """Behaviour of the simulated autopilot that PX4 does not expose as parameters.

    ``send_hil_state``: also send HIL_STATE_QUATERNION of the *true* state at 50 Hz, as PX4's SIH does
(position as lat/lon/alt around ``home_lat_deg``/``home_lon_deg``/``home_amsl_m``).
``estimator_init_s``: seconds after boot before the position estimate is valid (arming refused).
    ``offboard_stream_min_s`` / ``offboard_stream_max_gap_s``: OFFBOARD (and arming in OFFBOARD) need
    setpoints for at least this long with no gap above this (PX4: > 2 Hz for about a second).
    ``home_amsl_m``: the AMSL altitude of home, for NAV_TAKEOFF's param7.
    ``stream_hz``: telemetry rates by message name (overrides the defaults).
    """

    estimator_init_s: float = 3.0
    offboard_stream_min_s: float = 1.0
    offboard_stream_max_gap_s: float = 0.5
    land_detect_s: float = 0.3
    duplicate_mode_ack: bool = True
    duplicate_ack_delay_s: float = 0.05
    home_amsl_m: float = 0.0
    max_messages_per_update: int = 500
    stream_hz: dict[str, float] = field(default_factory=dict)
    send_hil_state: bool = False
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594

    def __post_init__(self) -> None:
        for name in ("estimator_init_s", "offboard_stream_min_s", "land_detect_s", "duplicate_ack_delay_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"AutopilotParams.{name} must be a finite number ≥ 0, got {v!r}")
        if not (0 < self.offboard_stream_max_gap_s <= 10):
            raise ValueError(f"AutopilotParams.offboard_stream_max_gap_s must be within (0, 10], got {self.offboard_stream_max_gap_s}")
        for k, v in self.stream_hz.items():
            if k not in _STREAMS_DEFAULT_HZ:
                raise ValueError(f"AutopilotParams.stream_hz: unknown stream {k!r}; allowed: {sorted(_STREAMS_DEFAULT_HZ)}")
            if not (isinstance(v, (int, float)) and 0 <= v <= 500):
                raise ValueError(f"AutopilotParams.stream_hz[{k!r}] must be within [0, 500] Hz, got {v!r}")


@dataclass(frozen=True)
class AutopilotStatus:
    """A snapshot of the autopilot's state (for the runner, tests and logs)."""

    time_s: float
    armed: bool
    main_mode: int
    sub_mode: int
    mode: str
    user_mode: str
    failsafe: bool
    failsafe_reason: str
    landed: bool
    estimator_valid: bool
    offboard_stream_ok: bool
    gcs_seen: bool
    peer_seen: bool
    messages_in: int
    messages_out: int


# ---------------------------------------------------------------------------------------------
# The vehicle
# ---------------------------------------------------------------------------------------------


class SimAutopilot:
    """PX4-like MAVLink endpoint for a :class:`~sim.vehicle.Quadrotor`.

    Parameters
    ----------
    vehicle : Quadrotor
        The vehicle it flies (it sets its arming and setpoints; it does not step it).
    url : str
        pymavlink connection string; ``udpout:HOST:PORT`` as PX4 SITL's offboard link.
    sysid, compid : int
        MAVLink system and component id (PX4: 1, 1).
    params : dict, optional
        PX4 parameter overrides (``{"COM_OBL_RC_ACT": 5}``).
    settings : AutopilotParams
        Behaviour that is not a PX4 parameter.
    """

    def __init__(
        self,
        vehicle: Quadrotor,
        url: str = "udpout:127.0.0.1:14540",
        *,
        sysid: int = 1,
        compid: int = 1,
        params: dict[str, float] | None = None,
        settings: AutopilotParams = AutopilotParams(),
    ) -> None:
        if not isinstance(vehicle, Quadrotor):
            raise ValueError(f"vehicle must be a Quadrotor, got {type(vehicle).__name__}")
        if not (1 <= int(sysid) <= 255):
            raise ValueError(f"sysid must be within [1, 255], got {sysid}")
        self.vehicle = vehicle
        self.url = url
        self.sysid = int(sysid)
        self.compid = int(compid)
        self.settings = settings
        self._params: dict[str, list] = {k: [v, t] for k, (v, t) in DEFAULT_PX4_PARAMS.items()}
        for k, (_, field_name) in _XY_GAIN_PARAMS.items():  # the vehicle's tuning is the stored value
            self._params[k][0] = float(getattr(vehicle.params, field_name))
        for k, v in (params or {}).items():
            if k not in self._params:
                raise ValueError(f"params: unknown PX4 parameter {k!r}; known: {sorted(self._params)}")
            self._check_param(k, v)
            self._params[k][0] = int(v) if self._params[k][1] == _INT32 else float(v)
        self._apply_xy_gains()
        self._mavutil = mavlink_module()
        self._ml = self._mavutil.mavlink
        try:
            self._conn = self._mavutil.mavlink_connection(
                url, source_system=self.sysid, source_component=self.compid, dialect="common"
            )
        except Exception as exc:  # pymavlink raises bare exceptions for bad URLs / sockets
            raise ValueError(f"url: cannot open MAVLink connection {url!r}: {exc}") from exc
        self._boot_s: float | None = None
        self._now = 0.0
        self._armed = False
        self._user_mode = (POSCTL, 0)
        self._failsafe_mode: tuple[int, int] | None = None
        self._failsafe_reason = ""
        self._effective_prev: tuple[int, int] | None = None
        self._hold_enu: np.ndarray | None = None
        self._hold_yaw: float | None = None
        self._takeoff_z_enu: float | None = None
        self._rtl_z_enu: float | None = None
        # offboard setpoint stream
        self._sp_pos = np.full(3, np.nan)
        self._sp_vel = np.full(3, np.nan)
        self._sp_acc = np.full(3, np.nan)
        self._sp_yaw: float | None = None
        self._sp_yaw_rate: float | None = None
        # external vision (ODOMETRY)
        self._ev_last_s: float | None = None
        self._ev_reset: int | None = None
        self._ev_count = 0
        self._ev_rejected = 0
        self._have_sp = False
        self._last_sp_s: float | None = None
        self._stream_start_s: float | None = None
        # arming / landing
        self._armed_at_s = 0.0
        self._flown_since_arm = False
        self._landed = True
        self._ground_since_s: float | None = 0.0
        # link
        self._gcs_seen = False
        self._peer_seen = False
        self._statustext_id = 0
        self._pending: list[tuple[float, tuple]] = []
        self._stream_period: dict[str, float] = {}
        streams = {**_STREAMS_DEFAULT_HZ, **settings.stream_hz}
        if settings.send_hil_state:
            streams["HIL_STATE_QUATERNION"] = 50.0
        for name, hz in streams.items():
            self._stream_period[name] = 0.0 if hz <= 0 else 1.0 / hz
        self._stream_due: dict[str, float] = {name: 0.0 for name in self._stream_period}
        self._warned: set[str] = set()
        self.messages_in = 0
        self.messages_out = 0
        self._closed = False

    # ------------------------------------------------------------------------------- public API

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def mode(self) -> tuple[int, int]:
        """The mode PX4 would report: ``(main_mode, sub_mode)`` (a failsafe's mode while it is active)."""
        return self._failsafe_mode or self._user_mode

    def param(self, name: str) -> float:
        """A PX4 parameter's value."""
        if name not in self._params:
            raise ValueError(f"name: unknown PX4 parameter {name!r}")
        return self._params[name][0]

    def status(self) -> AutopilotStatus:
        """A snapshot of the autopilot's state."""
        main, sub = self.mode
        return AutopilotStatus(
            time_s=self._now,
            armed=self._armed,
            main_mode=main,
            sub_mode=sub,
            mode=px4_mode_name(main, sub),
            user_mode=px4_mode_name(*self._user_mode),
            failsafe=self._failsafe_mode is not None,
            failsafe_reason=self._failsafe_reason,
            landed=self._landed,
            estimator_valid=self._estimator_valid(),
            offboard_stream_ok=self._stream_ok(),
            gcs_seen=self._gcs_seen,
            peer_seen=self._peer_seen,
            messages_in=self.messages_in,
            messages_out=self.messages_out,
        )

    def update(self, now_s: float) -> None:
        """Process all pending MAVLink input, run the mode logic and failsafes, send due telemetry.

        ``now_s`` is the simulation clock (seconds, any origin, non-decreasing).
        """
        if self._closed:
            return
        now_s = float(now_s)
        if self._boot_s is None:
            self._boot_s = now_s
        self._now = max(self._now, now_s)
        self._receive()
        self._logic()
        self._apply()
        self._send_due()

    def close(self) -> None:
        """Close the MAVLink socket; idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._conn.close()
        except Exception:
            log.debug("closing the MAVLink connection failed", exc_info=True)

    def __enter__(self) -> "SimAutopilot":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------------------- helpers

    def _t_boot_ms(self) -> int:
        return int(max(0.0, self._now - (self._boot_s or 0.0)) * 1000) & 0xFFFFFFFF

    def _estimator_valid(self) -> bool:
        return self._boot_s is not None and self._now - self._boot_s >= self.settings.estimator_init_s

    def _stream_ok(self) -> bool:
        s = self.settings
        if self._last_sp_s is None or self._stream_start_s is None:
            return False
        return (self._now - self._last_sp_s) <= s.offboard_stream_max_gap_s and (
            self._last_sp_s - self._stream_start_s
        ) >= s.offboard_stream_min_s

    def _offboard_lost(self) -> bool:
        return self._last_sp_s is None or (self._now - self._last_sp_s) > float(self._params["COM_OF_LOSS_T"][0])

    def _send(self, fn_name: str, *args: Any, **kwargs: Any) -> None:
        try:
            getattr(self._conn.mav, fn_name)(*args, **kwargs)
            self.messages_out += 1
        except OSError as exc:  # nobody listening yet, or the socket went away
            if "send" not in self._warned:
                self._warned.add("send")
                log.warning("MAVLink send failed (%s); will keep trying", exc)

    def _statustext(self, severity: int, text: str) -> None:
        """STATUSTEXT in ≤ 50-character chunks, only on a link that has seen a GCS heartbeat (as PX4)."""
        log.info("statustext: %s", text)
        if not self._gcs_seen:
            return
        raw = text.encode("utf-8", "replace")
        chunks = [raw[i : i + 50] for i in range(0, len(raw), 50)] or [b""]
        if len(chunks) > 1:
            self._statustext_id = self._statustext_id % 65535 + 1
            msg_id = self._statustext_id
        else:
            msg_id = 0
        for seq, chunk in enumerate(chunks):
            self._send("statustext_send", severity, chunk, msg_id, seq)
        # a chunked text whose last chunk is exactly 50 long needs a terminating empty chunk
        if len(chunks) > 1 and len(chunks[-1]) == 50:
            self._send("statustext_send", severity, b"", msg_id, len(chunks))

    def _ack(self, command: int, result: int, src: tuple[int, int], *, duplicate: bool = False) -> None:
        self._send("command_ack_send", command, result, 0, 0, src[0], src[1])
        if duplicate:
            self._pending.append((self._now + self.settings.duplicate_ack_delay_s, (command, result, 0, 0, src[0], src[1])))

    # ------------------------------------------------------------------------------- input

    def _receive(self) -> None:
        errors = 0
        for _ in range(self.settings.max_messages_per_update):
            try:
                msg = self._conn.recv_match(blocking=False)
            except OSError as exc:  # the socket is gone (closing) or broken: try again next update
                if not self._closed:
                    log.warning("MAVLink receive failed: %s", exc)
                break
            except Exception as exc:  # malformed input must never stop the vehicle
                errors += 1
                if errors == 1:
                    log.warning("MAVLink receive error: %s", exc)
                continue
            if msg is None:
                break
            try:
                self._handle(msg)
            except Exception:
                log.exception("handling %s failed", msg.get_type())

    def _for_us(self, msg: Any) -> bool:
        """Addressed to this system (or broadcast) and to the autopilot component (or all)."""
        return getattr(msg, "target_system", 0) in (0, self.sysid) and getattr(msg, "target_component", 0) in (0, self.compid)

    def _handle(self, msg: Any) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return
        self.messages_in += 1
        self._peer_seen = True
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if mtype == "HEARTBEAT":
            if msg.type == self._ml.MAV_TYPE_GCS:
                self._gcs_seen = True
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_us(msg):
                self._on_setpoint(msg)
        elif mtype == "COMMAND_LONG":
            if self._for_us(msg):
                self._on_command(msg.command, [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7], src)
        elif mtype == "COMMAND_INT":
            if self._for_us(msg):
                self._on_command(msg.command, [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z], src)
        elif mtype == "PARAM_REQUEST_READ":
            if self._for_us(msg):
                self._on_param_read(msg.param_id, msg.param_index)
        elif mtype == "PARAM_REQUEST_LIST":
            if self._for_us(msg):
                for i, name in enumerate(self._params):
                    self._send_param(name, i)
        elif mtype == "PARAM_SET":
            if self._for_us(msg):
                self._on_param_set(msg.param_id, msg.param_value)
        elif mtype == "ODOMETRY":
            self._on_odometry(msg)
        elif mtype == "TIMESYNC":
            if msg.tc1 == 0:
                self._send("timesync_send", int(self._now * 1e9), msg.ts1)

    # setpoints ---------------------------------------------------------------------------

    def _on_setpoint(self, msg: Any) -> None:
        ml = self._ml
        if msg.coordinate_frame != ml.MAV_FRAME_LOCAL_NED:
            if "frame" not in self._warned:
                self._warned.add("frame")
                log.warning("ignoring SET_POSITION_TARGET_LOCAL_NED in frame %d: only MAV_FRAME_LOCAL_NED (1) is supported", msg.coordinate_frame)
            return
        m = int(msg.type_mask)
        pos_ned = np.array([msg.x, msg.y, msg.z], dtype=float)
        vel_ned = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        acc_ned = np.array([msg.afx, msg.afy, msg.afz], dtype=float)
        for i in range(3):
            if m & (1 << i):
                pos_ned[i] = np.nan
            if m & (1 << (3 + i)):
                vel_ned[i] = np.nan
            if m & (1 << (6 + i)) or m & 512:  # 512: the afx..afz are forces, which PX4 does not support
                acc_ned[i] = np.nan
        if np.all(np.isnan(pos_ned)) and np.all(np.isnan(vel_ned)) and "accel" not in self._warned:
            self._warned.add("accel")
            log.warning("SET_POSITION_TARGET_LOCAL_NED with neither position nor velocity (type_mask %#x): holding", m)
        self._sp_pos = ned_enu(pos_ned)
        self._sp_vel = ned_enu(vel_ned)
        self._sp_acc = ned_enu(acc_ned)
        self._sp_yaw = None if (m & 1024) or not math.isfinite(msg.yaw) else yaw_ned_enu(msg.yaw)
        # NED yaw rate is clockwise-positive; ENU counter-clockwise
        self._sp_yaw_rate = None if (m & 2048) or not math.isfinite(msg.yaw_rate) else -float(msg.yaw_rate)
        self._have_sp = True
        gap = self.settings.offboard_stream_max_gap_s
        if self._last_sp_s is None or self._now - self._last_sp_s > gap:
            self._stream_start_s = self._now
        self._last_sp_s = self._now

    # external vision -----------------------------------------------------------------------

    def _on_odometry(self, msg: Any) -> None:
        """Fuse an ODOMETRY (external vision) as EKF2 does when ``EKF2_EV_CTRL`` asks for positions: the
        estimate follows the vision's position (horizontal: bit 0, vertical: bit 1); a new
        ``reset_counter`` moves it at once, otherwise it converges within ``_EV_TAU_S`` and a sample more
        than ``_EV_GATE_SD`` standard deviations off is rejected. Only MAV_FRAME_LOCAL_NED poses are fused (as here
        ``MAV_FRAME_LOCAL_FRD`` would need a heading alignment this stand-in does not model)."""
        ml = self._ml
        if int(msg.frame_id) != ml.MAV_FRAME_LOCAL_NED:
            if "odom_frame" not in self._warned:
                self._warned.add("odom_frame")
                log.warning("ODOMETRY in frame %d not fused: only MAV_FRAME_LOCAL_NED (1)", msg.frame_id)
            return
        ctrl = int(self._params["EKF2_EV_CTRL"][0])
        if not ctrl & 3:
            return
        pos = ned_enu(np.array([msg.x, msg.y, msg.z], dtype=float))
        if not np.all(np.isfinite(pos)):
            return
        v = self.vehicle
        vio = np.asarray(v.vio_state().position_m, dtype=float)
        target = pos - vio  # what the vision says the estimate should add to the VIO's drifted pose
        cur = np.asarray(v.estimate_offset_m, dtype=float)
        axes = np.array([ctrl & 1, ctrl & 1, ctrl & 2], dtype=bool)
        reset = self._ev_reset is not None and int(msg.reset_counter) != self._ev_reset
        self._ev_reset = int(msg.reset_counter)
        dt = 0.0 if self._ev_last_s is None else max(0.0, self._now - self._ev_last_s)
        self._ev_last_s = self._now
        self._ev_count += 1
        if reset or self._ev_count == 1:
            new = np.where(axes, target, cur)
        else:
            var = float(msg.pose_covariance[0]) if math.isfinite(float(msg.pose_covariance[0])) else 0.0
            sd = max(float(self._params["EKF2_EVP_NOISE"][0]), math.sqrt(max(var, 0.0)))
            if float(np.linalg.norm(np.where(axes, target - cur, 0.0))) > _EV_GATE_SD * sd:
                self._ev_rejected += 1
                return
            # a sample after a gap counts as one sample, not as the whole gap (it may be late: a starved link)
            k = min(1.0, min(dt, 0.05) / _EV_TAU_S) if dt > 0 else 0.0
            new = np.where(axes, cur + k * (target - cur), cur)
        v.set_estimate_offset(new)

    @property
    def external_vision(self) -> dict[str, Any]:
        """What the estimator makes of the ODOMETRY stream: fused count, rejected, last reset counter, and
        whether it is current (within ``_EV_TIMEOUT_S``)."""
        fresh = self._ev_last_s is not None and self._now - self._ev_last_s <= _EV_TIMEOUT_S
        return {"fused": self._ev_count, "rejected": self._ev_rejected, "reset_counter": self._ev_reset,
                "active": bool(fresh and int(self._params["EKF2_EV_CTRL"][0]) & 3)}

    # commands ----------------------------------------------------------------------------

    def _on_command(self, command: int, p: list[float], src: tuple[int, int]) -> None:
        ml = self._ml
        if command == ml.MAV_CMD_COMPONENT_ARM_DISARM:
            self._cmd_arm(p, src)
        elif command == ml.MAV_CMD_DO_SET_MODE:
            self._cmd_set_mode(p, src)
        elif command == ml.MAV_CMD_NAV_TAKEOFF:
            self._cmd_takeoff(p, src)
        elif command == ml.MAV_CMD_NAV_LAND:
            self._set_user_mode((AUTO, SUB_LAND))
            self._ack(command, ml.MAV_RESULT_ACCEPTED, src)
        elif command == ml.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            if not self._armed:
                self._ack(command, ml.MAV_RESULT_DENIED, src)
            else:
                self._set_user_mode((AUTO, SUB_RTL))
                self._ack(command, ml.MAV_RESULT_ACCEPTED, src)
        elif command == ml.MAV_CMD_REQUEST_MESSAGE:
            ok = self._send_on_request(int(p[0]))
            self._ack(command, ml.MAV_RESULT_ACCEPTED if ok else ml.MAV_RESULT_DENIED, src)
        elif command == ml.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(command, ml.MAV_RESULT_ACCEPTED, src)
            self._send_autopilot_version()
        elif command == ml.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._ack(command, ml.MAV_RESULT_ACCEPTED if self._set_interval(int(p[0]), p[1]) else ml.MAV_RESULT_DENIED, src)
        else:
            self._ack(command, ml.MAV_RESULT_UNSUPPORTED, src)

    def _cmd_arm(self, p: list[float], src: tuple[int, int]) -> None:
        ml = self._ml
        cmd = ml.MAV_CMD_COMPONENT_ARM_DISARM
        force = int(round(p[1])) == 21196
        if p[0] >= 0.5:
            if self._armed:
                self._ack(cmd, ml.MAV_RESULT_ACCEPTED, src)
                return
            denial = None if force else self._arm_denial()
            if denial is not None:
                result, text = denial
                self._ack(cmd, result, src)
                self._statustext(ml.MAV_SEVERITY_CRITICAL, text)
                return
            self._arm()
            self._ack(cmd, ml.MAV_RESULT_ACCEPTED, src)
        else:
            if not self._armed:
                self._ack(cmd, ml.MAV_RESULT_ACCEPTED, src)
                return
            if not self._landed and not force:
                self._ack(cmd, ml.MAV_RESULT_DENIED, src)
                self._statustext(ml.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
                return
            self._disarm("disarmed by command")
            self._ack(cmd, ml.MAV_RESULT_ACCEPTED, src)

    def _arm_denial(self) -> tuple[int, str] | None:
        ml = self._ml
        if not self._estimator_valid():
            return ml.MAV_RESULT_TEMPORARILY_REJECTED, "Arming denied: estimator not ready, no valid local position estimate"
        main, sub = self.mode
        if main == AUTO and sub in (SUB_LAND, SUB_RTL):
            return ml.MAV_RESULT_DENIED, f"Arming denied: {px4_mode_name(main, sub)} mode prevents arming"
        if main == OFFBOARD and not self._stream_ok():
            return ml.MAV_RESULT_TEMPORARILY_REJECTED, "Arming denied: offboard mode without a setpoint stream (offboard control signal lost)"
        if self.vehicle.battery_fraction < 0.10:
            return ml.MAV_RESULT_DENIED, "Arming denied: battery level too low"
        return None

    def _mode_denial(self, mode: tuple[int, int]) -> tuple[int, str] | None:
        ml = self._ml
        main, sub = mode
        if (main, sub) not in _MODE_NAMES:
            return ml.MAV_RESULT_DENIED, f"Switching to mode {main}.{sub} is not supported"
        if main != MANUAL and not self._estimator_valid():
            return ml.MAV_RESULT_TEMPORARILY_REJECTED, f"Switching to {px4_mode_name(main, sub)} denied: no position estimate"
        if main == OFFBOARD and not self._stream_ok():
            return ml.MAV_RESULT_TEMPORARILY_REJECTED, "Switching to Offboard is currently not possible: no setpoint stream"
        if mode == (AUTO, SUB_TAKEOFF) and not self._armed:
            return ml.MAV_RESULT_TEMPORARILY_REJECTED, "Takeoff denied: vehicle not armed"
        return None

    def _cmd_set_mode(self, p: list[float], src: tuple[int, int]) -> None:
        ml = self._ml
        cmd = ml.MAV_CMD_DO_SET_MODE
        base = int(p[0]) if math.isfinite(p[0]) else 0
        if not base & ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._ack(cmd, ml.MAV_RESULT_DENIED, src)
            self._statustext(ml.MAV_SEVERITY_WARNING, "Mode change denied: only PX4 custom modes are supported")
            return
        main = int(p[1]) if math.isfinite(p[1]) else 0
        sub = int(p[2]) if math.isfinite(p[2]) else 0
        mode = (main, sub if main == AUTO else 0)
        if mode == (AUTO, SUB_TAKEOFF):
            denial = self._mode_denial(mode)
            if denial is None:
                self._start_takeoff(float(self._params["MIS_TAKEOFF_ALT"][0]))
        else:
            denial = self._mode_denial(mode)
        if denial is not None:
            self._ack(cmd, denial[0], src)
            self._statustext(ml.MAV_SEVERITY_CRITICAL, denial[1])
            return
        if mode != (AUTO, SUB_TAKEOFF):
            self._set_user_mode(mode)
        self._ack(cmd, ml.MAV_RESULT_ACCEPTED, src, duplicate=self.settings.duplicate_mode_ack)

    def _cmd_takeoff(self, p: list[float], src: tuple[int, int]) -> None:
        ml = self._ml
        cmd = ml.MAV_CMD_NAV_TAKEOFF
        if not self._estimator_valid():
            self._ack(cmd, ml.MAV_RESULT_TEMPORARILY_REJECTED, src)
            self._statustext(ml.MAV_SEVERITY_CRITICAL, "Takeoff denied: no position estimate")
            return
        if not self._armed:
            self._ack(cmd, ml.MAV_RESULT_DENIED, src)
            self._statustext(ml.MAV_SEVERITY_CRITICAL, "Takeoff denied: vehicle not armed")
            return
        alt = float(self._params["MIS_TAKEOFF_ALT"][0])
        if math.isfinite(p[6]):
            alt = max(0.5, p[6] - self.settings.home_amsl_m)
        self._start_takeoff(alt)
        self._ack(cmd, ml.MAV_RESULT_ACCEPTED, src)

    def _start_takeoff(self, alt_above_home_m: float) -> None:
        # home is the map origin (street level at the take-off point); never descend to take off
        est = self.vehicle.reported_state()
        self._takeoff_z_enu = max(float(alt_above_home_m), est.position_m[2])
        self._set_user_mode((AUTO, SUB_TAKEOFF))

    def _set_user_mode(self, mode: tuple[int, int]) -> None:
        if mode != self._user_mode or self._failsafe_mode is not None:
            log.info("mode %s → %s", px4_mode_name(*self.mode), px4_mode_name(*mode))
        self._user_mode = mode
        self._failsafe_mode = None
        self._failsafe_reason = ""

    # parameters --------------------------------------------------------------------------

    @staticmethod
    def _param_name(raw: Any) -> str:
        if isinstance(raw, bytes):
            raw = raw.decode("ascii", "replace")
        return str(raw).split("\x00", 1)[0]

    def _encode_param(self, name: str) -> float:
        value, ptype = self._params[name]
        if ptype == _INT32:  # bytewise, as PX4
            return struct.unpack("<f", struct.pack("<i", int(value)))[0]
        return float(value)

    def _send_param(self, name: str, index: int) -> None:
        self._send("param_value_send", name.encode(), self._encode_param(name), self._params[name][1], len(self._params), index)

    def _on_param_read(self, raw_id: Any, index: int) -> None:
        names = list(self._params)
        if index is not None and index >= 0:
            if index < len(names):
                self._send_param(names[index], index)
            return
        name = self._param_name(raw_id)
        if name in self._params:
            self._send_param(name, names.index(name))
        else:
            log.info("PARAM_REQUEST_READ for unknown parameter %r (PX4 does not answer)", name)

    def _check_param(self, name: str, value: float) -> None:
        lo, hi = _PARAM_RANGES[name]
        if not (isinstance(value, (int, float)) and math.isfinite(value) and lo <= value <= hi):
            raise ValueError(f"params[{name!r}] must be within [{lo}, {hi}], got {value!r}")

    def _on_param_set(self, raw_id: Any, raw_value: float) -> None:
        name = self._param_name(raw_id)
        if name not in self._params:
            log.info("PARAM_SET for unknown parameter %r ignored", name)
            return
        ptype = self._params[name][1]
        if ptype == _INT32:
            value: float = struct.unpack("<i", struct.pack("<f", float(raw_value)))[0]
        else:
            value = float(raw_value)
        try:
            self._check_param(name, value)
        except ValueError:
            hint = " (PX4 encodes integer parameters bytewise in the float field)" if ptype == _INT32 else ""
            log.warning("PARAM_SET %s = %r refused: outside its range%s", name, value, hint)
        else:
            # PX4 stores REAL32 parameters as float32: the value read back is the float32 one
            self._params[name][0] = int(value) if ptype == _INT32 else struct.unpack("<f", struct.pack("<f", value))[0]
            log.info("parameter %s set to %r", name, self._params[name][0])
            if name in _XY_GAIN_PARAMS:
                self._apply_xy_gains()
        self._send_param(name, list(self._params).index(name))

    def _apply_xy_gains(self) -> None:
        """mc_pos_control's parameter update: the MPC_XY_* gains go to the vehicle's controller."""
        self.vehicle.set_xy_gains(**{kw: float(self._params[name][0]) for name, (kw, _) in _XY_GAIN_PARAMS.items()})

    # on-request messages ----------------------------------------------------------------

    def _send_on_request(self, msg_id: int) -> bool:
        if msg_id == 148:
            self._send_autopilot_version()
            return True
        for name, mid in _STREAM_IDS.items():
            if name == "HIL_STATE_QUATERNION" and not self.settings.send_hil_state:
                continue
            if mid == msg_id:
                self._send_stream(name)
                return True
        return False

    def _set_interval(self, msg_id: int, interval_us: float) -> bool:
        for name, mid in _STREAM_IDS.items():
            if name == "HIL_STATE_QUATERNION" and not self.settings.send_hil_state:
                continue  # only a vehicle with a simulator inside (SIH) has a true state to send
            if mid == msg_id:
                if interval_us < 0:
                    self._stream_period[name] = 0.0
                elif interval_us == 0:
                    self._stream_period[name] = 1.0 / _STREAMS_DEFAULT_HZ.get(name, 50.0)
                else:
                    self._stream_period[name] = max(0.002, interval_us / 1e6)
                self._stream_due[name] = self._now
                return True
        return False

    def _send_autopilot_version(self) -> None:
        ml = self._ml
        caps = (
            ml.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | ml.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            | ml.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | ml.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        )
        version = (1 << 24) | (16 << 16) | (0 << 8) | 255  # 1.16.0 release
        self._send("autopilot_version_send", caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0)

    # ------------------------------------------------------------------------------- logic

    def _arm(self) -> None:
        self._armed = True
        self._armed_at_s = self._now
        self._flown_since_arm = False
        self.vehicle.set_armed(True)
        self._capture_hold()
        log.info("armed in %s", px4_mode_name(*self.mode))

    def _disarm(self, reason: str) -> None:
        self._armed = False
        self.vehicle.set_armed(False)
        if self._failsafe_mode is not None:
            self._failsafe_mode = None
            self._failsafe_reason = ""
        if self._user_mode == (AUTO, SUB_TAKEOFF):
            self._user_mode = (AUTO, SUB_LOITER)
        log.info("disarmed: %s", reason)

    def _capture_hold(self) -> None:
        est = self.vehicle.reported_state()
        self._hold_enu = np.array(est.position_m)
        self._hold_yaw = est.yaw_rad

    def _logic(self) -> None:
        ml = self._ml
        now = self._now
        v = self.vehicle
        # land detector (on the true contact, with a short confirmation time)
        if v.on_ground:
            if self._ground_since_s is None:
                self._ground_since_s = now
            self._landed = now - self._ground_since_s >= self.settings.land_detect_s
        else:
            self._ground_since_s = None
            self._landed = False
            if self._armed:
                self._flown_since_arm = True
        if self._armed:
            if self._landed and not self._flown_since_arm:
                limit = float(self._params["COM_DISARM_PRFLT"][0])
                if limit > 0 and now - self._armed_at_s >= limit:
                    self._disarm("no takeoff within COM_DISARM_PRFLT")
                    self._statustext(ml.MAV_SEVERITY_INFO, "Disarmed by auto preflight disarming")
            elif self._landed and self._flown_since_arm and self._ground_since_s is not None:
                limit = float(self._params["COM_DISARM_LAND"][0])
                if limit >= 0 and now - (self._ground_since_s + self.settings.land_detect_s) >= limit:
                    self._disarm("landed (COM_DISARM_LAND)")
                    self._statustext(ml.MAV_SEVERITY_INFO, "Disarmed by landing")
        # offboard loss failsafe (only while armed in OFFBOARD)
        if self._armed and self._user_mode == (OFFBOARD, 0):
            if self._failsafe_mode is None and self._offboard_lost():
                act = int(self._params["COM_OBL_RC_ACT"][0])
                if act == 5:
                    self._failsafe_mode, what = (AUTO, SUB_LOITER), "holding"
                elif act == 3:
                    self._failsafe_mode, what = (AUTO, SUB_RTL), "returning"
                elif act in (6, 7):
                    self._failsafe_mode, what = None, "disarming"
                else:  # 0–2 need RC, which this vehicle lacks: PX4 falls back to descending; 4 = Land
                    self._failsafe_mode, what = (AUTO, SUB_LAND), "landing"
                self._failsafe_reason = "offboard control signal lost"
                self._statustext(ml.MAV_SEVERITY_WARNING, f"Failsafe activated: no offboard signal, {what}")
                log.warning("offboard loss failsafe (COM_OBL_RC_ACT=%d): %s", act, what)
                if act in (6, 7):
                    self._disarm("offboard loss failsafe (COM_OBL_RC_ACT=%d)" % act)
            elif self._failsafe_mode is not None and self._stream_ok():
                log.info("offboard signal regained: back to OFFBOARD")
                self._failsafe_mode = None
                self._failsafe_reason = ""
        # takeoff completion → hold (as PX4's AUTO.TAKEOFF → AUTO.LOITER)
        if self.mode == (AUTO, SUB_TAKEOFF) and self._takeoff_z_enu is not None:
            if v.reported_state().position_m[2] >= self._takeoff_z_enu - 0.1:
                # hold at the take-off target, not where the climb was when it counted as done
                self._user_mode = self._effective_prev = (AUTO, SUB_LOITER)
                if self._hold_enu is not None:
                    self._hold_enu = np.array([self._hold_enu[0], self._hold_enu[1], self._takeoff_z_enu])

    def _apply(self) -> None:
        v = self.vehicle
        mode = self.mode
        if mode != self._effective_prev:
            self._capture_hold()
            if mode == (AUTO, SUB_RTL):
                self._rtl_z_enu = max(self._hold_enu[2], float(self._params["MIS_TAKEOFF_ALT"][0]))
            self._effective_prev = mode
        if not self._armed:
            if v.armed:
                v.set_armed(False)
            return
        hold = self._hold_enu if self._hold_enu is not None else np.array(v.reported_state().position_m)
        if mode == (OFFBOARD, 0):
            if not self._have_sp:
                v.set_setpoint(position_m=hold, yaw_rad=self._hold_yaw)
                return
            yaw = self._sp_yaw
            if yaw is None and self._sp_yaw_rate is not None:
                est = v.reported_state()
                yaw = est.yaw_rad + self._sp_yaw_rate * v.params.yaw_tau_s
            v.set_setpoint(position_m=self._sp_pos, velocity_m_s=self._sp_vel, yaw_rad=yaw, acceleration_m_s2=self._sp_acc)
        elif mode == (AUTO, SUB_TAKEOFF):
            z = self._takeoff_z_enu if self._takeoff_z_enu is not None else hold[2] + 2.5
            v.set_setpoint(position_m=(hold[0], hold[1], z), yaw_rad=self._hold_yaw)
        elif mode == (AUTO, SUB_LAND):
            speed = float(self._params["MPC_LAND_SPEED"][0])
            v.set_setpoint(position_m=(hold[0], hold[1], np.nan), velocity_m_s=(np.nan, np.nan, -speed), yaw_rad=self._hold_yaw)
        elif mode == (AUTO, SUB_RTL):
            est = np.array(v.reported_state().position_m)
            z = self._rtl_z_enu if self._rtl_z_enu is not None else est[2]
            if est[2] < z - 0.3 and math.hypot(est[0], est[1]) > 0.5:
                v.set_setpoint(position_m=(hold[0], hold[1], z), yaw_rad=self._hold_yaw)
            elif math.hypot(est[0], est[1]) > 0.3:
                v.set_setpoint(position_m=(0.0, 0.0, z), yaw_rad=self._hold_yaw)
            else:
                speed = float(self._params["MPC_LAND_SPEED"][0])
                v.set_setpoint(position_m=(0.0, 0.0, np.nan), velocity_m_s=(np.nan, np.nan, -speed), yaw_rad=self._hold_yaw)
        else:  # POSCTL/ALTCTL/MANUAL without sticks, AUTO.LOITER: hold where the mode began
            v.set_setpoint(position_m=hold, yaw_rad=self._hold_yaw)

    # ------------------------------------------------------------------------------- telemetry

    def _send_due(self) -> None:
        for tm in [p for p in self._pending if p[0] <= self._now]:
            self._send("command_ack_send", *tm[1])
        self._pending = [p for p in self._pending if p[0] > self._now]
        for name, period in self._stream_period.items():
            if period <= 0:
                continue
            if self._now >= self._stream_due[name]:
                self._send_stream(name)
                # keep the cadence; after a long pause, restart from now
                due = self._stream_due[name] + period
                self._stream_due[name] = due if due > self._now else self._now + period

    def _base_mode(self) -> int:
        ml = self._ml
        main, _ = self.mode
        b = ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self._armed:
            b |= ml.MAV_MODE_FLAG_SAFETY_ARMED
        if main in (MANUAL, ALTCTL, POSCTL):
            b |= ml.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | ml.MAV_MODE_FLAG_STABILIZE_ENABLED
            if main == POSCTL:
                b |= ml.MAV_MODE_FLAG_GUIDED_ENABLED
        elif main in (AUTO, OFFBOARD):
            b |= ml.MAV_MODE_FLAG_AUTO_ENABLED | ml.MAV_MODE_FLAG_GUIDED_ENABLED | ml.MAV_MODE_FLAG_STABILIZE_ENABLED
        return b

    def _send_stream(self, name: str) -> None:
        ml = self._ml
        v = self.vehicle
        if name == "HEARTBEAT":
            if self._failsafe_mode is not None and self._armed:
                state = ml.MAV_STATE_CRITICAL
            else:
                state = ml.MAV_STATE_ACTIVE if self._armed else ml.MAV_STATE_STANDBY
            self._send(
                "heartbeat_send",
                ml.MAV_TYPE_QUADROTOR,
                ml.MAV_AUTOPILOT_PX4,
                self._base_mode(),
                px4_custom_mode(*self.mode),
                state,
            )
        elif name == "LOCAL_POSITION_NED":
            if not self._estimator_valid():
                return
            est = v.reported_state()
            p = ned_enu(est.position_m)
            vel = ned_enu(est.velocity_m_s)
            self._send("local_position_ned_send", self._t_boot_ms(), *map(float, p), *map(float, vel))
        elif name == "ATTITUDE_QUATERNION":
            est = v.reported_state()
            q = quat_enu_flu_to_ned_frd(est.orientation_wxyz)
            wz = v.true_state.angular_velocity_rad_s[2]
            # body rates in FRD: yaw rate about body z down = −(ENU yaw rate)
            self._send("attitude_quaternion_send", self._t_boot_ms(), *map(float, q), 0.0, 0.0, float(-wz), [0.0, 0.0, 0.0, 0.0])
        elif name == "EXTENDED_SYS_STATE":
            if self._landed:
                state = ml.MAV_LANDED_STATE_ON_GROUND
            elif self.mode == (AUTO, SUB_TAKEOFF):
                state = ml.MAV_LANDED_STATE_TAKEOFF
            elif self.mode == (AUTO, SUB_LAND):
                state = ml.MAV_LANDED_STATE_LANDING
            else:
                state = ml.MAV_LANDED_STATE_IN_AIR
            self._send("extended_sys_state_send", ml.MAV_VTOL_STATE_UNDEFINED, state)
        elif name == "BATTERY_STATUS":
            P = v.params
            volts = v.battery_voltage_v()
            cell_mv = int(volts / P.battery_cells * 1000)
            voltages = [cell_mv] * P.battery_cells + [65535] * (10 - P.battery_cells)
            self._send(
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
        elif name == "HIL_STATE_QUATERNION":
            s = v.true_state
            q = quat_enu_flu_to_ned_frd(s.orientation_wxyz)
            east, north, up = s.position_m
            lat0 = self.settings.home_lat_deg
            lat = lat0 + math.degrees(north / _EARTH_R_M)
            lon = self.settings.home_lon_deg + math.degrees(east / (_EARTH_R_M * math.cos(math.radians(lat0))))
            vel = ned_enu(s.velocity_m_s)
            acc = ned_enu(np.array(s.acceleration_m_s2) + np.array([0.0, 0.0, 9.80665]))  # specific force, NED
            self._send(
                "hil_state_quaternion_send",
                int(self._now * 1e6),
                [float(c) for c in q],
                0.0,
                0.0,
                float(-s.angular_velocity_rad_s[2]),
                int(round(lat * 1e7)),
                int(round(lon * 1e7)),
                int(round((self.settings.home_amsl_m + up) * 1000)),
                *(int(round(c * 100)) for c in vel),
                0,
                0,
                *(int(round(-c / 9.80665 * 1000)) for c in acc),
            )
        elif name == "SYS_STATUS":
            sensors = 0b1111  # gyro, accel, mag, baro
            self._send(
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
