"""The onboard MAVLink bridge: the only place that talks to the autopilot (PX4 or the sim vehicle).

What a real PX4 (v1.16) expects, and what this bridge does about it:

* Setpoints must stream (> 2 Hz) *before* arming and switching to OFFBOARD, and never stop: after
  ``COM_OF_LOSS_T`` (1 s) without them PX4 fails over to ``COM_OBL_RC_ACT`` (by default it ends up
  descending). The bridge streams the current setpoint at ``settings.setpoint_rate_hz`` (≥ 20 Hz) from
  :meth:`MavlinkBridge.connect` on, reads both parameters on connect, and (``settings.set_loss_action_hold``)
  sets the fallback to *Hold*.
* PX4's default horizontal position loop (``MPC_XY_P`` 0.95, ``MPC_XY_VEL_P_ACC`` 1.8, ``_I_ACC`` 0.4,
  ``_D_ACC`` 0.2) is tuned for open air: in a shaft's gusts it wanders ±5 cm, a large part of a 600 mm
  shaft with a ladder. With ``settings.tune_xy_gains`` (on by default) the bridge sets the four on
  connect (PARAM_SET, each read back from its PARAM_VALUE; values within PX4 v1.16's documented ranges),
  reports what it read back (:attr:`MavlinkBridge.xy_gains`, the log) and, with
  ``settings.restore_xy_gains``, sets the previous values again on :meth:`MavlinkBridge.close` (PX4
  keeps parameters across reboots).
* OFFBOARD is ``MAV_CMD_DO_SET_MODE`` with param1 = 1 (custom mode), param2 = 6; the mode is read back from
  ``HEARTBEAT.custom_mode`` (main mode in bits 16–23, sub-mode in bits 24–31). A mode change may be
  acknowledged twice: stale acks are dropped.
* PX4 sends STATUSTEXT (why arming was denied) only on a link that has seen a GCS-type heartbeat, so the
  bridge sends one at 1 Hz; texts come in 50-character chunks and are reassembled here.

Frames: PX4's local frame is NED with FRD body axes; the project's ``map`` is ENU with FLU body axes. The
conversions live in this module only (:func:`ned_to_enu`, :func:`enu_to_ned`, :func:`yaw_ned_to_enu`,
:func:`yaw_enu_to_ned`, :func:`quat_ned_frd_to_enu_flu`, :func:`quat_enu_flu_to_ned_frd`); no pymavlink
message leaves this module.

Pointing it at PX4 SITL: PX4 SITL's offboard API link sends to UDP 14540 on localhost, so
``sewerdrone onboard --mavlink udpin:0.0.0.0:14540`` (the default) flies it; any pymavlink URL works
(``udpout:192.168.1.10:14540``, ``serial:/dev/ttyACM0:921600`` is written ``/dev/ttyACM0`` with the baud
in ``BridgeSettings.baud``).
"""

from __future__ import annotations

import copy
import logging
import math
import os
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from sewerdrone.geometry import matrix_to_quat_wxyz, quat_wxyz_to_matrix
from sewerdrone import messages
from sewerdrone.errors import CommandDenied, SettingsError, VehicleError, VehicleTimeout
from sewerdrone.settings import check_range
from onboard.trajectory import TrajectoryLimits, TrajectoryState, jerk_limited_step

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------------
# Frames: map ENU / FLU  <->  PX4 local NED / FRD (the one place where they are converted)
# ---------------------------------------------------------------------------------------------

#: Rotation taking NED coordinates to ENU coordinates (a symmetric permutation with a sign: its own inverse).
R_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: Rotation taking FLU body coordinates to FRD body coordinates (its own inverse).
R_FRD_FLU = np.diag([1.0, -1.0, -1.0])


def ned_to_enu(v_ned: Sequence[float]) -> tuple[float, float, float]:
    """A vector (position in m or velocity in m/s) from PX4's local NED to ``map`` ENU: (y, x, −z)."""
    n, e, d = (float(c) for c in v_ned)
    return (e, n, -d)


def enu_to_ned(v_enu: Sequence[float]) -> tuple[float, float, float]:
    """A vector from ``map`` ENU to PX4's local NED: (y, x, −z) (the same swap as :func:`ned_to_enu`)."""
    e, n, u = (float(c) for c in v_enu)
    return (n, e, -u)


def wrap_angle(angle_rad: float) -> float:
    """An angle wrapped to (−π, π]."""
    a = math.fmod(float(angle_rad) + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Heading counter-clockwise from East (ENU) to heading clockwise from North (NED): π/2 − yaw."""
    return wrap_angle(math.pi / 2.0 - float(yaw_enu_rad))


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """Heading clockwise from North (NED) to counter-clockwise from East (ENU): π/2 − yaw."""
    return wrap_angle(math.pi / 2.0 - float(yaw_ned_rad))


def quat_ned_frd_to_enu_flu(q_wxyz: Sequence[float]) -> tuple[float, float, float, float]:
    """Attitude of the FRD body in NED (PX4, ``wxyz``) → attitude of the FLU body in ENU (``wxyz``).

    ``R_enu_flu = R_ENU_NED · R_ned_frd · R_FRD_FLU``.
    """
    R = R_ENU_NED @ quat_wxyz_to_matrix(q_wxyz) @ R_FRD_FLU
    return tuple(float(c) for c in matrix_to_quat_wxyz(R))  # type: ignore[return-value]


def quat_enu_flu_to_ned_frd(q_wxyz: Sequence[float]) -> tuple[float, float, float, float]:
    """Attitude of the FLU body in ENU (``wxyz``) → attitude of the FRD body in NED (PX4, ``wxyz``)."""
    R = R_ENU_NED.T @ quat_wxyz_to_matrix(q_wxyz) @ R_FRD_FLU.T
    return tuple(float(c) for c in matrix_to_quat_wxyz(R))  # type: ignore[return-value]


# ---------------------------------------------------------------------------------------------
# PX4 flight modes (px4_custom_mode.h)
# ---------------------------------------------------------------------------------------------

PX4_MAIN_MODES = {
    1: "MANUAL",
    2: "ALTCTL",
    3: "POSCTL",
    4: "AUTO",
    5: "ACRO",
    6: "OFFBOARD",
    7: "STABILIZED",
    8: "RATTITUDE",
    9: "SIMPLE",
    10: "TERMINATION",
}
PX4_AUTO_SUB_MODES = {
    1: "READY",
    2: "TAKEOFF",
    3: "LOITER",
    4: "MISSION",
    5: "RTL",
    6: "LAND",
    8: "FOLLOW_TARGET",
    9: "PRECLAND",
    10: "VTOL_TAKEOFF",
}
PX4_MAIN_MODE_OFFBOARD = 6
PX4_MAIN_MODE_AUTO = 4
PX4_AUTO_SUB_MODE_LOITER = 3
#: COM_OBL_RC_ACT values (PX4 ≥ 1.14): 0 Position, 1 Altitude, 2 Manual, 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm.
COM_OBL_RC_ACT_HOLD = 5
COM_OBL_RC_ACT_NAMES = {0: "position", 1: "altitude", 2: "manual", 3: "return", 4: "land", 5: "hold", 6: "terminate", 7: "disarm"}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """``HEARTBEAT.custom_mode`` of a PX4 main/sub mode (main in bits 16–23, sub in bits 24–31)."""
    return ((int(main_mode) & 0xFF) << 16) | ((int(sub_mode) & 0xFF) << 24)


def px4_mode_name(custom_mode: int) -> str:
    """A PX4 mode's name from ``HEARTBEAT.custom_mode``: "OFFBOARD", "AUTO.LAND", "POSCTL", ...

    Unknown modes read ``"UNKNOWN(main.sub)"``.
    """
    cm = int(custom_mode)
    main = (cm >> 16) & 0xFF
    sub = (cm >> 24) & 0xFF
    name = PX4_MAIN_MODES.get(main)
    if name is None:
        return f"UNKNOWN({main}.{sub})"
    if main == PX4_MAIN_MODE_AUTO:
        sub_name = PX4_AUTO_SUB_MODES.get(sub, f"UNKNOWN{sub}")
        return f"AUTO.{sub_name}"
    return name


# ---------------------------------------------------------------------------------------------
# Settings and small records
# ---------------------------------------------------------------------------------------------


#: PX4 v1.16's documented ranges of the horizontal position-loop gains
#: (src/modules/mc_pos_control/multicopter_position_control_gain_params.c)
XY_GAIN_RANGES: dict[str, tuple[float, float]] = {
    "MPC_XY_P": (0.0, 2.0),
    "MPC_XY_VEL_P_ACC": (1.2, 5.0),
    "MPC_XY_VEL_I_ACC": (0.0, 60.0),
    "MPC_XY_VEL_D_ACC": (0.1, 2.0),
}

#: The EKF2 set-up for flying on the tracking camera's visual odometry (ODOMETRY, no GPS in a shaft):
#: name → (value, integer?). Vision for horizontal and vertical position, velocity and yaw
#: (EKF2_EV_CTRL 15) and as the height reference (EKF2_HGT_REF 3); GPS, baro, range finder and
#: magnetometer off (a shaft has no GPS, its air pressure and a down-looking range finder jump at the
#: rim, the steel of a shaft bends the field); the noise floors below what a VIO reports, so the
#: message's covariance counts (EKF2_EV_NOISE_MD 0). Measured against PX4 v1.16 SITL (SIH):
#: /work/shared/NOTES.md, "PX4 v1.16 SITL with SIH".
EKF2_VIO_PARAMS: dict[str, tuple[float, bool]] = {
    "EKF2_EV_CTRL": (15, True),
    "EKF2_HGT_REF": (3, True),
    "EKF2_GPS_CTRL": (0, True),
    "EKF2_BARO_CTRL": (0, True),
    "EKF2_RNG_CTRL": (0, True),
    "EKF2_MAG_TYPE": (5, True),
    "EKF2_EV_NOISE_MD": (0, True),
    "EKF2_EV_DELAY": (0.0, False),
    "EKF2_EVP_NOISE": (0.02, False),
    "EKF2_EVV_NOISE": (0.05, False),
    "EKF2_EVA_NOISE": (0.05, False),
}


@dataclass(frozen=True)
class BridgeSettings:
    """How the bridge talks to the autopilot.

    ``source_system``/``source_component`` default to MAVSDK's (245/190): PX4 treats the peer as a
    ground station, so it sends STATUSTEXT. ``setpoint_rate_hz`` must be ≥ 20. ``heartbeat_timeout_s``
    is when the autopilot counts as lost. ``set_loss_action_hold`` sets ``COM_OBL_RC_ACT`` to Hold on
    connect when it is anything else. ``map_z_offset_m``: ``map`` z = the autopilot's up − this (the
    simulator's ``world_offset_z_m`` when it renders a virtual street above an external PX4's ground).
    ``tune_xy_gains``: set PX4's horizontal position-loop gains ``mpc_xy_p`` (MPC_XY_P), ``mpc_xy_vel_p_acc``,
    ``mpc_xy_vel_i_acc``, ``mpc_xy_vel_d_acc`` on connect (each within PX4 v1.16's documented range,
    :data:`XY_GAIN_RANGES`): stiffer than PX4's defaults (0.95, 1.8, 0.4, 0.2) against the shaft's gusts;
    ``restore_xy_gains`` sets the values found on connect again on close. ``tune_ekf2``: set EKF2 up for
    external vision (:data:`EKF2_VIO_PARAMS`, with ``ekf2_ev_delay_ms`` for EKF2_EV_DELAY) on connect;
    ``restore_params`` sets every other parameter the bridge changed (EKF2, COM_OBL_RC_ACT) back on close.
    """

    source_system: int = 245
    source_component: int = 190
    heartbeat_rate_hz: float = 1.0
    setpoint_rate_hz: float = 25.0
    heartbeat_timeout_s: float = 3.0
    command_timeout_s: float = 1.0
    command_retries: int = 3
    mode_confirm_timeout_s: float = 3.0
    param_timeout_s: float = 1.0
    param_retries: int = 3
    set_loss_action_hold: bool = True
    default_max_speed_m_s: float = 1.0
    baud: int = 921600
    map_z_offset_m: float = 0.0
    tune_xy_gains: bool = True
    mpc_xy_p: float = 1.8
    mpc_xy_vel_p_acc: float = 4.0
    mpc_xy_vel_i_acc: float = 2.0
    mpc_xy_vel_d_acc: float = 0.2
    restore_xy_gains: bool = True
    tune_ekf2: bool = False
    ekf2_ev_delay_ms: float = 0.0
    restore_params: bool = True
    trajectory: TrajectoryLimits = TrajectoryLimits()

    def __post_init__(self) -> None:
        for name, lo, hi in (("source_system", 1, 255), ("source_component", 0, 255), ("command_retries", 1, 20), ("param_retries", 1, 20)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise SettingsError(f"bridge.{name}", f"must be an integer within [{lo}, {hi}], got {v!r}")
        check_range("bridge.heartbeat_rate_hz", self.heartbeat_rate_hz, 0.2, 10.0)
        check_range("bridge.setpoint_rate_hz", self.setpoint_rate_hz, 20.0, 200.0)
        check_range("bridge.heartbeat_timeout_s", self.heartbeat_timeout_s, 0.5, 60.0)
        check_range("bridge.command_timeout_s", self.command_timeout_s, 0.05, 30.0)
        check_range("bridge.mode_confirm_timeout_s", self.mode_confirm_timeout_s, 0.1, 60.0)
        check_range("bridge.param_timeout_s", self.param_timeout_s, 0.05, 30.0)
        check_range("bridge.default_max_speed_m_s", self.default_max_speed_m_s, 0.05, 15.0)
        check_range("bridge.map_z_offset_m", self.map_z_offset_m, 0.0, 100.0)
        check_range("bridge.ekf2_ev_delay_ms", self.ekf2_ev_delay_ms, 0.0, 300.0)
        for name in ("set_loss_action_hold", "tune_xy_gains", "restore_xy_gains", "tune_ekf2", "restore_params"):
            if not isinstance(getattr(self, name), bool):
                raise SettingsError(f"bridge.{name}", f"must be true or false, got {getattr(self, name)!r}")
        for param, (lo, hi) in XY_GAIN_RANGES.items():
            check_range(f"bridge.{param.lower()}", getattr(self, param.lower()), lo, hi)

    def xy_gains(self) -> dict[str, float]:
        """The MPC_XY_* values to set on connect (PX4 parameter name → value)."""
        return {param: float(getattr(self, param.lower())) for param in XY_GAIN_RANGES}

    def ekf2_params(self) -> dict[str, tuple[float, bool]]:
        """The EKF2 values to set on connect with ``tune_ekf2`` (name → (value, integer?))."""
        out = dict(EKF2_VIO_PARAMS)
        out["EKF2_EV_DELAY"] = (float(self.ekf2_ev_delay_ms), False)
        return out


@dataclass(frozen=True)
class XyGainsConfig:
    """The horizontal position-loop gains as found and left on connect (PX4 name → value; None = not
    answered). ``requested`` is empty when tuning is off; ``applied`` says every value read back is the
    requested one."""

    requested: dict
    previous: dict
    read_back: dict
    applied: bool

    off: str = "tune_xy_gains off"

    def summary(self) -> str:
        if not self.requested:
            return f"left as they are ({self.off})"
        parts = [f"{k} {self.previous.get(k)!s} → {self.read_back.get(k)!s}" for k in self.requested]
        return ("set: " if self.applied else "NOT all set: ") + ", ".join(parts)


@dataclass(frozen=True)
class StatusText:
    """One reassembled STATUSTEXT: MAV_SEVERITY (0 emergency … 7 debug), the text, when it came."""

    severity: int
    text: str
    received_monotonic_s: float


@dataclass(frozen=True)
class OffboardLossConfig:
    """The autopilot's offboard-loss parameters as read on connect (None = could not be read)."""

    timeout_s: float | None
    action: int | None
    action_name: str
    changed_to_hold: bool = False


@dataclass(frozen=True)
class _Setpoint:
    """What the stream sends: a position (NED; with a max speed: the goal of a jerk-limited trajectory;
    else as it is, with the given velocity / acceleration feed-forward) or a velocity (NED), plus a yaw."""

    kind: str  # "position" | "velocity"
    vector_ned: tuple[float, float, float]
    yaw_ned_rad: float | None
    max_speed_m_s: float | None = None
    vel_ff_ned: tuple[float, float, float] | None = None
    acc_ff_ned: tuple[float, float, float] | None = None


@dataclass
class _Telemetry:
    position_ned: tuple[float, float, float] | None = None
    velocity_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position_time: float = 0.0
    attitude_ned_frd: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    heartbeat_time: float = 0.0
    landed_state: int | None = None
    battery_pct: float = -1.0
    battery_v: float = 0.0
    last_status_text: str = ""


_MAV_TYPE_GCS = 6
_MAV_AUTOPILOT_INVALID = 8
_MAV_STATE_ACTIVE = 4
_MAV_MODE_FLAG_SAFETY_ARMED = 128
_MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
_MAV_LANDED_STATE_ON_GROUND = 1
_MAV_CMD_COMPONENT_ARM_DISARM = 400
_MAV_CMD_DO_SET_MODE = 176
_MAV_CMD_NAV_LAND = 21
_MAV_RESULT_ACCEPTED = 0
_MAV_RESULT_IN_PROGRESS = 5
_MAV_RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}
_MAV_FRAME_LOCAL_NED = 1
_MAV_ESTIMATOR_TYPE_VIO = 3
_MAV_PARAM_TYPE_INT32 = 6
_MAV_PARAM_TYPE_REAL32 = 9
# POSITION_TARGET_TYPEMASK bits
_IGNORE_POS = 1 | 2 | 4
_IGNORE_VEL = 8 | 16 | 32
_IGNORE_ACC = 64 | 128 | 256
_IGNORE_YAW = 1024
_IGNORE_YAW_RATE = 2048


def _import_mavutil() -> Any:
    # MAVLink 2 (PX4 speaks it); must be set before pymavlink picks its dialect.
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    return mavutil


def decode_param_value(value: float, param_type: int) -> float:
    """A PARAM_VALUE's number: PX4 sends integer parameters *bytewise* (the int32's bits in the float);
    a peer that sends them as plain floats is understood too (an integral float is taken as it is)."""
    v = float(value)
    if param_type in (1, 2, 3, 4, 5, 6) and not (math.isfinite(v) and v == round(v)):
        return float(struct.unpack("<i", struct.pack("<f", v))[0])
    return v


def _encode_int_bytewise(value: int) -> float:
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


# ---------------------------------------------------------------------------------------------
# The bridge
# ---------------------------------------------------------------------------------------------


class MavlinkBridge:
    """A MAVLink 2 link to one PX4-like autopilot, in ``map`` (ENU) terms.

    Parameters
    ----------
    url : str
        A pymavlink connection string; PX4 SITL's offboard link is ``udpin:0.0.0.0:14540``.
    settings : BridgeSettings
        Rates, timeouts, identity.

    Call :meth:`connect` first. Commands block until acknowledged (at most
    ``command_timeout_s × command_retries``) and raise :class:`CommandDenied` when refused or
    :class:`VehicleTimeout` when unanswered. Telemetry is read with :meth:`state`.
    """

    def __init__(
        self,
        url: str = "udpin:0.0.0.0:14540",
        *,
        settings: BridgeSettings = BridgeSettings(),
        clock: Any = None,
        stamp_clock_ns: Any = None,
        threaded: bool = True,
    ) -> None:
        if not isinstance(url, str) or ":" not in url and not url.startswith("/"):
            raise ValueError(f"url must be a pymavlink connection string like 'udpin:0.0.0.0:14540', got {url!r}")
        if not isinstance(settings, BridgeSettings):
            raise ValueError(f"settings must be a BridgeSettings, got {type(settings).__name__}")
        self.url = url
        self.settings = settings
        # lockstep runs (evaluation/evaluate.py): ``clock`` (seconds, monotonic) for every timeout, telemetry
        # age and the setpoint stream's cadence; ``stamp_clock_ns`` for VehicleState stamps; with
        # ``threaded=False`` no receive/transmit threads: the caller drives :meth:`pump`
        self._clock = clock if clock is not None else time.monotonic
        self._stamp_clock_ns = stamp_clock_ns if stamp_clock_ns is not None else messages.now_ns
        self._threaded = bool(threaded)
        self._next_pump_hb = 0.0
        self._next_pump_sp = 0.0
        self._last_pump_sp: float | None = None
        self._mavutil: Any = None
        self._conn: Any = None
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._send_lock = threading.Lock()
        self._tel = _Telemetry()
        self._target_system = 1
        self._target_component = 1
        self._acks: dict[int, deque] = {}
        self._params: dict[str, tuple[float, int]] = {}
        self._chunks: dict[tuple[int, int, int], list[str]] = {}
        self._texts: deque[StatusText] = deque(maxlen=64)
        self._new_texts: deque[StatusText] = deque(maxlen=256)
        self._setpoint: _Setpoint | None = None
        self._traj: TrajectoryState | None = None  # the jerk-limited carrot (NED) while a max speed is given
        self._streaming = True
        self._closed = threading.Event()
        self._threads: list[threading.Thread] = []
        self._setpoints_sent = 0
        self.offboard_loss = OffboardLossConfig(None, None, "unknown")
        self.xy_gains = XyGainsConfig({}, {}, {}, False)
        self.ekf2 = XyGainsConfig({}, {}, {}, False, "tune_ekf2 off")
        self._restore: dict[str, tuple[float, int]] = {}  # parameters changed on connect: name → (raw, type) found
        self._connected = False
        self._ready = False  # connected AND the parameters are set: only then the mission may fly
        self._odom_sent = 0

    # -- connection ---------------------------------------------------------------------------

    def connect(self, timeout_s: float = 10.0) -> OffboardLossConfig:
        """Open the link, wait for the autopilot's heartbeat, start the setpoint stream, read (and maybe
        set) the offboard-loss parameters.

        Raises :class:`VehicleTimeout` when no heartbeat comes within ``timeout_s`` (the link stays open:
        call again to keep waiting, or :meth:`close`), :class:`VehicleError` when the link cannot be opened.
        """
        check_range("timeout_s", timeout_s, 0.01, 3600.0)
        if self._closed.is_set():
            raise VehicleError("this bridge was closed; make a new one")
        if self._connected:
            return self.offboard_loss
        if self._conn is None:
            mavutil = _import_mavutil()
            self._mavutil = mavutil
            try:
                self._conn = mavutil.mavlink_connection(
                    self.url,
                    baud=self.settings.baud,
                    source_system=self.settings.source_system,
                    source_component=self.settings.source_component,
                    dialect="common",
                    autoreconnect=False,
                )
            except Exception as exc:  # pymavlink raises OSError, ValueError or bare exceptions for bad URLs
                raise VehicleError(f"could not open the MAVLink link {self.url!r}: {exc}") from exc
            if self._threaded:
                self._start_thread(self._rx_loop, "mavlink-rx")
        deadline = self._clock() + float(timeout_s)
        with self._cond:
            while self._tel.heartbeat_time == 0.0:
                left = deadline - self._clock()
                if left <= 0 or self._closed.is_set():
                    break
                self._cond.wait(min(left, 0.1))
            got = self._tel.heartbeat_time > 0.0
        if not got:
            raise VehicleTimeout(f"no autopilot heartbeat on {self.url} within {timeout_s:.1f} s")
        self._connected = True
        log.info("autopilot %d/%d found on %s, mode %s", self._target_system, self._target_component, self.url, self.mode())
        if self._threaded:
            self._start_thread(self._tx_loop, "mavlink-tx")
        self.offboard_loss = self._configure_offboard_loss()
        self.xy_gains = self._configure_xy_gains()
        self.ekf2 = self._configure_ekf2()
        self._ready = True  # only now: the mission must not arm on a vehicle still being set up
        return self.offboard_loss

    def _start_thread(self, fn: Any, name: str) -> None:
        t = threading.Thread(target=fn, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def close(self) -> None:
        """Restore the position-loop gains (``restore_xy_gains``), stop the threads and close the link
        (idempotent)."""
        if not self._closed.is_set():
            self._restore_xy_gains()
            self._restore_params()
        self._closed.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        self._threads.clear()
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception:  # closing a dead socket must not raise into shutdown
                log.debug("closing the MAVLink link failed", exc_info=True)
        self._connected = False
        self._ready = False

    def __enter__(self) -> "MavlinkBridge":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- receive ------------------------------------------------------------------------------

    def _rx_loop(self) -> None:
        conn = self._conn
        while not self._closed.is_set():
            try:
                msg = conn.recv_match(blocking=True, timeout=0.1)
            except Exception as exc:  # a closed socket or a garbled packet
                if self._closed.is_set():
                    return
                log.warning("MAVLink receive failed: %s", exc)
                time.sleep(0.05)
                continue
            if msg is None:
                continue
            try:
                self._handle(msg)
            except Exception:  # never let one odd message kill telemetry
                log.exception("handling %s failed", msg.get_type())

    def _handle(self, msg: Any) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return
        src = msg.get_srcSystem()
        if src == self.settings.source_system and msg.get_srcComponent() == self.settings.source_component:
            return  # our own echo
        now = self._clock()
        with self._cond:
            tel = self._tel
            if mtype == "HEARTBEAT":
                if msg.autopilot == _MAV_AUTOPILOT_INVALID or msg.type == _MAV_TYPE_GCS:
                    return
                if tel.heartbeat_time == 0.0:
                    self._target_system, self._target_component = src, msg.get_srcComponent()
                elif src != self._target_system:
                    return
                tel.base_mode = int(msg.base_mode)
                tel.custom_mode = int(msg.custom_mode)
                tel.system_status = int(msg.system_status)
                tel.heartbeat_time = now
                self._cond.notify_all()
                return
            if tel.heartbeat_time and src != self._target_system:
                return
            if mtype == "LOCAL_POSITION_NED":
                tel.position_ned = (float(msg.x), float(msg.y), float(msg.z))
                tel.velocity_ned = (float(msg.vx), float(msg.vy), float(msg.vz))
                tel.position_time = now
            elif mtype == "ATTITUDE_QUATERNION":
                q = (float(msg.q1), float(msg.q2), float(msg.q3), float(msg.q4))
                if all(math.isfinite(c) for c in q) and sum(c * c for c in q) > 1e-6:
                    tel.attitude_ned_frd = q
            elif mtype == "EXTENDED_SYS_STATE":
                tel.landed_state = int(msg.landed_state)
            elif mtype == "BATTERY_STATUS":
                if msg.battery_remaining >= 0:
                    tel.battery_pct = float(msg.battery_remaining)
                v = [c for c in msg.voltages if c != 65535]
                if v:
                    tel.battery_v = sum(v) / 1000.0
            elif mtype == "SYS_STATUS":
                if msg.voltage_battery not in (0, 65535) and tel.battery_v == 0.0:
                    tel.battery_v = msg.voltage_battery / 1000.0
                if msg.battery_remaining >= 0 and tel.battery_pct < 0:
                    tel.battery_pct = float(msg.battery_remaining)
            elif mtype == "COMMAND_ACK":
                self._acks.setdefault(int(msg.command), deque(maxlen=8)).append((int(msg.result), now))
                self._cond.notify_all()
            elif mtype == "PARAM_VALUE":
                name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
                name = name.rstrip("\x00")
                self._params[name] = (decode_param_value(msg.param_value, int(msg.param_type)), float(msg.param_value))
                self._cond.notify_all()
            elif mtype == "STATUSTEXT":
                self._statustext(msg, src, now)
            elif mtype == "TIMESYNC" and int(msg.tc1) == 0:
                # answer PX4's time-sync request with our stamp clock (the clock of the odometry's time_usec):
                # once PX4's estimate of the offset converges it places each ODOMETRY at its capture time
                # instead of its arrival (EKF2's delay compensation then sees the true latency)
                try:
                    self._send("timesync_send", int(self._stamp_clock_ns()), int(msg.ts1))
                except Exception as exc:  # the link may be closing
                    log.debug("TIMESYNC reply failed: %s", exc)

    def _statustext(self, msg: Any, src: int, now: float) -> None:
        text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
        text = text.split("\x00", 1)[0]
        ident = int(getattr(msg, "id", 0) or 0)
        if ident == 0:
            full = text
        else:
            k = (src, msg.get_srcComponent(), ident)
            parts = self._chunks.setdefault(k, [])
            seq = int(getattr(msg, "chunk_seq", 0) or 0)
            while len(parts) <= seq:
                parts.append("")
            parts[seq] = text
            if len(text) >= 50:
                if len(self._chunks) > 32:  # drop abandoned partial texts
                    self._chunks.pop(next(iter(self._chunks)))
                return
            full = "".join(self._chunks.pop(k))
        st = StatusText(int(msg.severity), full, now)
        self._texts.append(st)
        self._new_texts.append(st)
        self._tel.last_status_text = full
        log.info("autopilot says: %s", full)

    # -- transmit -----------------------------------------------------------------------------

    def _send(self, fn_name: str, *args: Any) -> None:
        conn = self._conn
        if conn is None:
            raise VehicleError("the MAVLink link is not open (call connect())")
        with self._send_lock:
            getattr(conn.mav, fn_name)(*args)

    def _tx_loop(self) -> None:
        period = 1.0 / self.settings.setpoint_rate_hz
        hb_period = 1.0 / self.settings.heartbeat_rate_hz
        next_hb = 0.0
        next_t = time.monotonic()
        last = next_t
        while not self._closed.is_set():
            now = time.monotonic()
            try:
                if now >= next_hb:
                    self._send("heartbeat_send", _MAV_TYPE_GCS, _MAV_AUTOPILOT_INVALID, 0, 0, _MAV_STATE_ACTIVE)
                    next_hb = now + hb_period
                if self._streaming:
                    self._send_setpoint(now - last)
            except Exception:
                if self._closed.is_set():
                    return
                log.exception("sending to the autopilot failed")
            last = now
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # fell behind (a stall): do not burst to catch up
                next_t = time.monotonic()
                delay = 0.0
            self._closed.wait(max(delay, 0.0))

    def pump(self, now_s: float | None = None, *, max_messages: int = 1000) -> int:
        """Lockstep mode (``threaded=False``): handle every MAVLink message waiting on the link, then
        send the heartbeat and the setpoint when due by the injected clock. Returns how many messages
        were handled. Harmless before :meth:`connect` opened the link (returns 0)."""
        conn = self._conn
        if conn is None or self._closed.is_set():
            return 0
        n = 0
        for _ in range(max_messages):
            try:
                msg = conn.recv_match(blocking=False)
            except Exception as exc:  # a garbled packet
                log.warning("MAVLink receive failed: %s", exc)
                break
            if msg is None:
                break
            n += 1
            try:
                self._handle(msg)
            except Exception:
                log.exception("handling %s failed", msg.get_type())
        if not self._connected:
            return n
        now = self._clock() if now_s is None else float(now_s)
        try:
            if now >= self._next_pump_hb:
                self._send("heartbeat_send", _MAV_TYPE_GCS, _MAV_AUTOPILOT_INVALID, 0, 0, _MAV_STATE_ACTIVE)
                self._next_pump_hb = now + 1.0 / self.settings.heartbeat_rate_hz
            if self._streaming and now >= self._next_pump_sp:
                period = 1.0 / self.settings.setpoint_rate_hz
                last = self._last_pump_sp
                self._send_setpoint(0.0 if last is None else now - last)
                self._last_pump_sp = now
                self._next_pump_sp = now + period if now - self._next_pump_sp > period else self._next_pump_sp + period
        except Exception:
            if not self._closed.is_set():
                log.exception("sending to the autopilot failed")
        return n

    def _send_setpoint(self, dt_s: float) -> None:
        """Send the current setpoint: a position goal with a max speed moves a jerk-limited trajectory one
        step and sends its position, velocity and acceleration (type mask: all three used); a plain
        position goes with its feed-forward (velocity 0 and no acceleration when none was given)."""
        with self._lock:
            sp = self._setpoint
            pos = self._tel.position_ned
            if sp is None:
                if pos is None:
                    sp = _Setpoint("velocity", (0.0, 0.0, 0.0), None)
                else:  # hold where we are until told otherwise
                    sp = _Setpoint("position", pos, None)
            vel_ff = sp.vel_ff_ned or (0.0, 0.0, 0.0)
            acc_ff = sp.acc_ff_ned
            target = sp.vector_ned
            if sp.kind == "position" and sp.max_speed_m_s is not None:
                if self._traj is None:
                    self._traj = TrajectoryState(tuple(float(c) for c in (pos if pos is not None else sp.vector_ned)))
                self._traj = jerk_limited_step(self._traj, np.asarray(sp.vector_ned, dtype=float), max(min(dt_s, 0.2), 0.0),
                                               sp.max_speed_m_s, self.settings.trajectory)
                target, vel_ff, acc_ff = self._traj.p, self._traj.v, self._traj.a
            self._setpoints_sent += 1
        yaw = sp.yaw_ned_rad
        mask = _IGNORE_YAW_RATE | (_IGNORE_YAW if yaw is None else 0) | (_IGNORE_ACC if acc_ff is None else 0)
        ax, ay, az = acc_ff if acc_ff is not None else (0.0, 0.0, 0.0)
        if sp.kind == "position":
            x, y, z = target
            vx, vy, vz = vel_ff
        else:
            mask |= _IGNORE_POS | _IGNORE_ACC
            x = y = z = 0.0
            ax = ay = az = 0.0
            vx, vy, vz = target
        t_boot_ms = int(self._clock() * 1000) & 0xFFFFFFFF
        self._send(
            "set_position_target_local_ned_send",
            t_boot_ms,
            self._target_system,
            self._target_component,
            _MAV_FRAME_LOCAL_NED,
            mask,
            x, y, z,
            vx, vy, vz,
            ax, ay, az,
            0.0 if yaw is None else float(yaw),
            0.0,
        )

    def set_streaming(self, enabled: bool) -> None:
        """Start or stop the setpoint stream (it runs from :meth:`connect` on). Stopping it in flight
        triggers the autopilot's offboard-loss failsafe after COM_OF_LOSS_T: for tests and diagnostics."""
        self._streaming = bool(enabled)

    @property
    def setpoints_sent(self) -> int:
        """How many setpoints the stream has sent so far."""
        return self._setpoints_sent

    # -- setpoints ----------------------------------------------------------------------------

    def set_position_target(
        self, position_map_m: Sequence[float], yaw_rad: float | None = None, *, max_speed_m_s: float | None = None,
        velocity_map_m_s: Sequence[float] | None = None, acceleration_map_m_s2: Sequence[float] | None = None,
    ) -> None:
        """Fly to ``position_map_m`` (map ENU, m) with heading ``yaw_rad`` (map, CCW from +x; None keeps
        the autopilot's). With ``max_speed_m_s`` the streamed setpoint is a jerk-limited trajectory to the
        goal at most that fast (:mod:`onboard.trajectory`, ``BridgeSettings.trajectory``), sent with its
        velocity and acceleration as feed-forward; without it, the goal is sent as it is, with
        ``velocity_map_m_s`` (m/s) and ``acceleration_map_m_s2`` (m/s²) as feed-forward when given."""
        p = np.asarray(position_map_m, dtype=float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"position_map_m must be 3 finite numbers (x, y, z in map, m), got {position_map_m!r}")
        yaw_ned = self._yaw_arg(yaw_rad)
        if max_speed_m_s is not None:
            check_range("max_speed_m_s", max_speed_m_s, 0.01, 20.0)
        ff = []
        for name, vec in (("velocity_map_m_s", velocity_map_m_s), ("acceleration_map_m_s2", acceleration_map_m_s2)):
            if vec is None:
                ff.append(None)
                continue
            a = np.asarray(vec, dtype=float).reshape(-1)
            if a.shape != (3,) or not np.all(np.isfinite(a)):
                raise ValueError(f"{name} must be 3 finite numbers (map), got {vec!r}")
            ff.append(enu_to_ned(a))
        sp = _Setpoint("position", self._map_to_ned(p), yaw_ned, None if max_speed_m_s is None else float(max_speed_m_s), ff[0], ff[1])
        with self._lock:
            prev = self._setpoint
            carrot_active = prev is not None and prev.kind == "position" and prev.max_speed_m_s is not None
            if sp.max_speed_m_s is not None and not carrot_active:
                # the trajectory starts at the last commanded point (with its feed-forward velocity), or (None)
                # where the vehicle is
                self._traj = None if prev is None or prev.kind != "position" else TrajectoryState(
                    prev.vector_ned, prev.vel_ff_ned or (0.0, 0.0, 0.0))
            self._setpoint = sp

    def set_velocity_target(self, vel_map_m_s: Sequence[float], yaw_rad: float | None = None) -> None:
        """Fly at ``vel_map_m_s`` (map ENU, m/s) with heading ``yaw_rad`` (None keeps the autopilot's)."""
        v = np.asarray(vel_map_m_s, dtype=float).reshape(-1)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise ValueError(f"vel_map_m_s must be 3 finite numbers (m/s in map), got {vel_map_m_s!r}")
        yaw_ned = self._yaw_arg(yaw_rad)
        with self._lock:
            self._setpoint = _Setpoint("velocity", enu_to_ned(v), yaw_ned)
            self._traj = None

    def send_odometry(self, odom: messages.VisualOdometry, *, reset_counter: int | None = None,
                      offset_map_m: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Forward the tracking camera's visual odometry to the autopilot as MAVLink ``ODOMETRY``, the way
        ModalAI's vision hub and MAVROS's ``vision_pose`` do: pose in ``MAV_FRAME_LOCAL_NED`` (the VIO's
        ``odom`` is ``map``: both start at the take-off point), body FRD, velocity in
        ``MAV_FRAME_LOCAL_NED``, the variances on the covariances' diagonals (x, y swapped into NED),
        ``estimator_type`` VIO, ``quality`` and the reset counter (``reset_counter`` overrides the VIO's:
        a correction counts as a reset). ``offset_map_m`` (map ENU, m) is added to the position (the
        shaft localizer's correction). PX4 fuses it with ``EKF2_EV_CTRL`` (``tune_ekf2``)."""
        if not isinstance(odom, messages.VisualOdometry):
            raise ValueError(f"odom must be a VisualOdometry, got {type(odom).__name__}")
        pos = np.asarray(odom.position_m, dtype=float) + np.asarray(offset_map_m, dtype=float).reshape(3)
        if not np.all(np.isfinite(pos)):
            raise ValueError(f"odometry position must be finite, got {odom.position_m!r}")
        x, y, z = self._map_to_ned(pos)
        q = quat_enu_flu_to_ned_frd(odom.orientation_wxyz)
        vx, vy, vz = enu_to_ned(odom.velocity_m_s)
        wx, wy, wz = (float(c) for c in R_FRD_FLU @ np.asarray(odom.angular_velocity_rad_s, dtype=float))
        pv = [float(c) for c in odom.position_variance_m2]
        vv = [float(c) for c in odom.velocity_variance_m2_s2]
        pose_cov = [float("nan")] * 21
        vel_cov = [float("nan")] * 21
        pose_cov[0], pose_cov[6], pose_cov[11] = pv[1], pv[0], pv[2]  # NED x = map y
        pose_cov[15] = pose_cov[18] = pose_cov[20] = float(odom.yaw_variance_rad2)
        vel_cov[0], vel_cov[6], vel_cov[11] = vv[1], vv[0], vv[2]
        for i in range(21):  # the cross terms: 0 (the diagonal is what PX4 reads)
            if i not in (0, 6, 11, 15, 18, 20):
                pose_cov[i] = 0.0
                vel_cov[i] = 0.0
        vel_cov[15] = vel_cov[18] = vel_cov[20] = 0.0
        rc = int(odom.reset_counter if reset_counter is None else reset_counter) & 0xFF
        self._send(
            "odometry_send",
            int(odom.header.stamp_ns // 1000),
            _MAV_FRAME_LOCAL_NED, _MAV_FRAME_LOCAL_NED,
            float(x), float(y), float(z), [float(c) for c in q],
            float(vx), float(vy), float(vz), wx, wy, wz,
            pose_cov, vel_cov, rc, _MAV_ESTIMATOR_TYPE_VIO, int(max(0, min(100, odom.quality_pct))),
        )
        self._odom_sent += 1

    @property
    def odometry_sent(self) -> int:
        """How many ODOMETRY messages were sent."""
        return self._odom_sent

    def hold_position(self) -> None:
        """Hold the current position (the setpoint becomes the latest reported position, yaw kept)."""
        st = self.state()
        self.set_position_target(st.position_m, None)

    def _ned_to_map(self, p_ned: Sequence[float]) -> tuple[float, float, float]:
        """A position from PX4's local NED to ``map`` (ENU, minus ``map_z_offset_m`` in z)."""
        x, y, z = ned_to_enu(p_ned)
        return (x, y, z - self.settings.map_z_offset_m)

    def _map_to_ned(self, p_map: Sequence[float]) -> tuple[float, float, float]:
        """A position from ``map`` to PX4's local NED (the inverse of :meth:`_ned_to_map`)."""
        x, y, z = (float(c) for c in p_map)
        return enu_to_ned((x, y, z + self.settings.map_z_offset_m))

    @staticmethod
    def _yaw_arg(yaw_rad: float | None) -> float | None:
        if yaw_rad is None:
            return None
        if isinstance(yaw_rad, bool) or not isinstance(yaw_rad, (int, float)) or not math.isfinite(yaw_rad):
            raise ValueError(f"yaw_rad must be a finite number or None, got {yaw_rad!r}")
        return yaw_enu_to_ned(yaw_rad)

    def current_setpoint_map(self) -> tuple[str, tuple[float, float, float]] | None:
        """The commanded (kind, vector in map ENU), or None before the first one."""
        with self._lock:
            sp = self._setpoint
        if sp is None:
            return None
        return (sp.kind, self._ned_to_map(sp.vector_ned) if sp.kind == "position" else ned_to_enu(sp.vector_ned))

    # -- commands -----------------------------------------------------------------------------

    def _command(self, name: str, command: int, *params: float) -> int:
        """Send COMMAND_LONG until acknowledged; return the result, raise CommandDenied/VehicleTimeout."""
        p = list(params) + [0.0] * (7 - len(params))
        sent_at = self._clock()
        with self._cond:
            self._acks.pop(command, None)  # a late duplicate ack of an earlier command is stale
        denied: int | None = None
        for attempt in range(self.settings.command_retries):
            self._send("command_long_send", self._target_system, self._target_component, command, attempt, *p)
            deadline = self._clock() + self.settings.command_timeout_s
            with self._cond:
                while denied is None:
                    q = self._acks.get(command)
                    while q and denied is None:
                        result, _ = q.popleft()
                        if result == _MAV_RESULT_IN_PROGRESS:
                            deadline = self._clock() + self.settings.command_timeout_s
                        elif result == _MAV_RESULT_ACCEPTED:
                            return result
                        else:
                            denied = result
                    left = deadline - self._clock()
                    if denied is not None or left <= 0 or self._closed.is_set():
                        break
                    self._cond.wait(min(left, 0.05))
            if denied is not None:
                raise CommandDenied(_MAV_RESULT_NAMES.get(denied, str(denied)), name, self._denial_reason(sent_at))
            if self._closed.is_set():
                break
            log.debug("no ack for %s (attempt %d)", name, attempt + 1)
        raise VehicleTimeout(
            f"{name}: no COMMAND_ACK within {self.settings.command_timeout_s * self.settings.command_retries:.1f} s"
        )

    def _denial_reason(self, since: float) -> str:
        """The autopilot's STATUSTEXT explaining a refusal (PX4 sends it around the ack): wait briefly."""
        deadline = self._clock() + 0.3
        while True:
            with self._lock:
                texts = [t for t in self._texts if t.received_monotonic_s >= since - 0.05]
            warn = [t for t in texts if t.severity <= 4] or texts
            if warn:
                return warn[-1].text
            if self._clock() >= deadline:
                return ""
            time.sleep(0.02)

    def arm(self) -> None:
        """Arm; confirmed from HEARTBEAT. CommandDenied (with the autopilot's reason) when refused."""
        self._command("arm", _MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        self._wait_for(lambda: self.armed, "arm: the vehicle did not report armed")

    def disarm(self, *, force: bool = False) -> None:
        """Disarm (``force`` = 21196, PX4's magic to disarm in flight); confirmed from HEARTBEAT."""
        self._command("disarm", _MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 21196.0 if force else 0.0)
        self._wait_for(lambda: not self.armed, "disarm: the vehicle still reports armed")

    def set_offboard(self) -> None:
        """Switch to OFFBOARD (DO_SET_MODE 1, 6) and confirm it from HEARTBEAT.custom_mode. PX4 refuses
        it unless setpoints have been streaming (they are, from :meth:`connect` on)."""
        self._command("set_offboard", _MAV_CMD_DO_SET_MODE, float(_MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(PX4_MAIN_MODE_OFFBOARD))
        self._wait_for(lambda: self.mode() == "OFFBOARD", "set_offboard: the vehicle did not report OFFBOARD")

    def set_hold_mode(self) -> None:
        """Switch to PX4's AUTO.LOITER (Hold) and confirm it."""
        self._command(
            "set_hold", _MAV_CMD_DO_SET_MODE, float(_MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
            float(PX4_MAIN_MODE_AUTO), float(PX4_AUTO_SUB_MODE_LOITER),
        )
        self._wait_for(lambda: self.mode() == "AUTO.LOITER", "set_hold: the vehicle did not report AUTO.LOITER")

    def land(self) -> None:
        """Land where the vehicle is (MAV_CMD_NAV_LAND; PX4 switches to AUTO.LAND and disarms itself
        after touch-down)."""
        nan = float("nan")
        self._command("land", _MAV_CMD_NAV_LAND, 0.0, 0.0, 0.0, nan, nan, nan, nan)

    def _wait_for(self, pred: Any, what: str) -> None:
        deadline = self._clock() + self.settings.mode_confirm_timeout_s
        with self._cond:
            while not pred():
                left = deadline - self._clock()
                if left <= 0 or self._closed.is_set():
                    raise VehicleTimeout(f"{what} within {self.settings.mode_confirm_timeout_s:.1f} s")
                self._cond.wait(min(left, 0.05))

    # -- parameters ---------------------------------------------------------------------------

    def read_param(self, name: str) -> float | None:
        """A parameter's value (integer parameters decoded), or None when the autopilot does not answer."""
        if not isinstance(name, str) or not 0 < len(name) <= 16:
            raise ValueError(f"name must be a parameter name of 1–16 characters, got {name!r}")
        v = self._param_request(name)
        return None if v is None else v[0]

    def _param_request(self, name: str) -> tuple[float, float] | None:
        with self._cond:
            self._params.pop(name, None)
        for _ in range(self.settings.param_retries):
            self._send("param_request_read_send", self._target_system, self._target_component, name.encode(), -1)
            deadline = self._clock() + self.settings.param_timeout_s
            with self._cond:
                while name not in self._params:
                    left = deadline - self._clock()
                    if left <= 0 or self._closed.is_set():
                        break
                    self._cond.wait(min(left, 0.05))
                if name in self._params:
                    return self._params[name]
        return None

    def set_param_int(self, name: str, value: int, *, like_raw: float | None = None) -> int | None:
        """Set an INT32 parameter and return the value read back (None when unanswered). PX4 wants
        integers bytewise; when the peer sent the parameter as a plain float (``like_raw`` integral) it is
        answered the same way."""
        plain = like_raw is not None and math.isfinite(like_raw) and like_raw == round(like_raw) and like_raw != 0.0
        raw = float(value) if plain else _encode_int_bytewise(value)
        got = self._set_param(name, raw, _MAV_PARAM_TYPE_INT32)
        return None if got is None else int(got)

    def set_param_float(self, name: str, value: float) -> float | None:
        """Set a REAL32 parameter and return the value read back from its PARAM_VALUE (None when
        unanswered). The caller checks the range: PX4 does not enforce the documented limits."""
        if not isinstance(name, str) or not 0 < len(name) <= 16:
            raise ValueError(f"name must be a parameter name of 1–16 characters, got {name!r}")
        v = float(value)
        if not math.isfinite(v):
            raise ValueError(f"value of {name} must be finite, got {value!r}")
        return self._set_param(name, v, _MAV_PARAM_TYPE_REAL32)

    def _set_param(self, name: str, raw: float, param_type: int) -> float | None:
        """PARAM_SET ``name`` (retried) and wait for its PARAM_VALUE: the value read back, or None."""
        with self._cond:
            self._params.pop(name, None)
        for _ in range(self.settings.param_retries):
            self._send("param_set_send", self._target_system, self._target_component, name.encode(), raw, param_type)
            deadline = self._clock() + self.settings.param_timeout_s
            with self._cond:
                while name not in self._params:
                    left = deadline - self._clock()
                    if left <= 0 or self._closed.is_set():
                        break
                    self._cond.wait(min(left, 0.05))
                if name in self._params:
                    return float(self._params[name][0])
        return None

    def _configure_xy_gains(self) -> XyGainsConfig:
        """Read the MPC_XY_* gains, set the configured ones (``tune_xy_gains``), read them back."""
        s = self.settings
        if not s.tune_xy_gains:
            log.info("position-loop gains (MPC_XY_*) left as they are (tune_xy_gains off)")
            return XyGainsConfig({}, {}, {}, False)
        requested = s.xy_gains()
        previous: dict[str, float | None] = {}
        back: dict[str, float | None] = {}
        for name, value in requested.items():
            old = self._param_request(name)
            previous[name] = None if old is None else float(old[0])
            if old is None:
                back[name] = None  # PX4 did not answer: do not write what we could not restore
                continue
            back[name] = old[0] if math.isclose(old[0], value, rel_tol=1e-5, abs_tol=1e-6) else self.set_param_float(name, value)
        applied = all(b is not None and math.isclose(b, requested[k], rel_tol=1e-5, abs_tol=1e-6) for k, b in back.items())
        cfg = XyGainsConfig(requested, previous, back, applied)
        (log.info if applied else log.warning)("position-loop gains %s", cfg.summary())
        return cfg

    def _restore_xy_gains(self) -> None:
        """Set the MPC_XY_* values found on connect again (once, not waiting for the answer: close must
        not block on a vehicle that may be gone)."""
        cfg = self.xy_gains
        if not (self.settings.restore_xy_gains and self._connected and self._conn is not None and cfg.requested):
            return
        restored = []
        for name, old in cfg.previous.items():
            new = cfg.read_back.get(name)
            if old is None or new is None or math.isclose(old, new, rel_tol=1e-5, abs_tol=1e-6):
                continue
            try:
                self._send("param_set_send", self._target_system, self._target_component, name.encode(), float(old), _MAV_PARAM_TYPE_REAL32)
            except Exception as exc:  # a dead link must not raise into shutdown
                log.warning("could not restore %s to %g: %s", name, old, exc)
                continue
            restored.append(f"{name} {old:g}")
        if restored:
            log.info("position-loop gains restored: %s", ", ".join(restored))

    def _configure_ekf2(self) -> XyGainsConfig:
        """Read the EKF2 parameters of :meth:`BridgeSettings.ekf2_params`, log what was found, and with
        ``tune_ekf2`` set them (each read back; remembered for :meth:`_restore_params`)."""
        s = self.settings
        wanted = s.ekf2_params()
        previous: dict[str, float | None] = {}
        back: dict[str, float | None] = {}
        raws: dict[str, tuple[float, float] | None] = {}
        for name in wanted:
            raws[name] = self._param_request(name)
            previous[name] = None if raws[name] is None else float(raws[name][0])
        found = ", ".join(f"{k} {'?' if v is None else f'{v:g}'}" for k, v in previous.items())
        if not s.tune_ekf2:
            log.info("EKF2 left as it is (tune_ekf2 off): %s", found)
            return XyGainsConfig({}, previous, {}, False, "tune_ekf2 off")
        log.info("EKF2 found: %s", found)
        for name, (value, is_int) in wanted.items():
            old = raws[name]
            if old is None:
                back[name] = None  # not answered (another PX4 version?): do not write what we could not restore
                continue
            if math.isclose(old[0], value, rel_tol=1e-5, abs_tol=1e-6):
                back[name] = old[0]
                continue
            got = self.set_param_int(name, int(value), like_raw=old[1]) if is_int else self.set_param_float(name, float(value))
            back[name] = None if got is None else float(got)
            if got is not None:
                self._restore.setdefault(name, (old[1], _MAV_PARAM_TYPE_INT32 if is_int else _MAV_PARAM_TYPE_REAL32))
        requested = {k: float(v) for k, (v, _) in wanted.items()}
        applied = all(b is not None and math.isclose(b, requested[k], rel_tol=1e-5, abs_tol=1e-6) for k, b in back.items())
        cfg = XyGainsConfig(requested, previous, back, applied, "tune_ekf2 off")
        (log.info if applied else log.warning)("EKF2 for external vision %s", cfg.summary())
        return cfg

    def _restore_params(self) -> None:
        """Set every parameter recorded in ``_restore`` (EKF2, COM_OBL_RC_ACT) back to the value found on
        connect, as it was sent (once, not waiting: close must not block on a vehicle that may be gone)."""
        if not (self.settings.restore_params and self._connected and self._conn is not None):
            return
        done = []
        for name, (raw, ptype) in list(self._restore.items()):
            try:
                self._send("param_set_send", self._target_system, self._target_component, name.encode(), float(raw), ptype)
            except Exception as exc:  # a dead link must not raise into shutdown
                log.warning("could not restore %s: %s", name, exc)
                continue
            done.append(name)
        self._restore.clear()
        if done:
            log.info("parameters restored: %s", ", ".join(done))

    def _configure_offboard_loss(self) -> OffboardLossConfig:
        t = self._param_request("COM_OF_LOSS_T")
        a = self._param_request("COM_OBL_RC_ACT")
        timeout_s = None if t is None else t[0]
        action = None if a is None else int(a[0])
        changed = False
        if action is not None and action != COM_OBL_RC_ACT_HOLD and self.settings.set_loss_action_hold:
            back = self.set_param_int("COM_OBL_RC_ACT", COM_OBL_RC_ACT_HOLD, like_raw=a[1] if a else None)
            if back == COM_OBL_RC_ACT_HOLD:
                log.info("offboard-loss action set from %s to hold", COM_OBL_RC_ACT_NAMES.get(action, action))
                self._restore.setdefault("COM_OBL_RC_ACT", (a[1], _MAV_PARAM_TYPE_INT32))
                action, changed = back, True
            else:
                log.warning("could not set COM_OBL_RC_ACT to hold (read back %r)", back)
        name = "unknown" if action is None else COM_OBL_RC_ACT_NAMES.get(action, f"value {action}")
        log.info(
            "offboard loss: after COM_OF_LOSS_T = %s s the autopilot will %s (COM_OBL_RC_ACT = %s)",
            "?" if timeout_s is None else f"{timeout_s:.2f}", name, "?" if action is None else action,
        )
        return OffboardLossConfig(timeout_s, action, name, changed)

    # -- telemetry ----------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        """Ready: the parameters are set (:meth:`connect` returned) and the autopilot's heartbeat is fresh
        (within ``heartbeat_timeout_s``)."""
        return self._ready and self.heartbeat_age_s() < self.settings.heartbeat_timeout_s

    @property
    def armed(self) -> bool:
        return bool(self._tel.base_mode & _MAV_MODE_FLAG_SAFETY_ARMED)

    def mode(self) -> str:
        """The autopilot's flight mode ("OFFBOARD", "AUTO.LAND", ...), "" before the first heartbeat."""
        if self._tel.heartbeat_time == 0.0:
            return ""
        return px4_mode_name(self._tel.custom_mode)

    def heartbeat_age_s(self) -> float:
        """Seconds since the autopilot's last heartbeat (inf before the first)."""
        t = self._tel.heartbeat_time
        return math.inf if t == 0.0 else self._clock() - t

    def position_age_s(self) -> float:
        """Seconds since the last LOCAL_POSITION_NED (inf before the first)."""
        t = self._tel.position_time
        return math.inf if t == 0.0 else self._clock() - t

    def pop_status_texts(self) -> list[StatusText]:
        """The STATUSTEXTs that arrived since the last call (oldest first)."""
        with self._lock:
            out = list(self._new_texts)
            self._new_texts.clear()
        return out

    def state(self) -> messages.VehicleState:
        """The vehicle as the autopilot reports it, in ``map`` (ENU, FLU body)."""
        with self._lock:
            tel = copy.copy(self._tel)
        hb_age = math.inf if tel.heartbeat_time == 0.0 else self._clock() - tel.heartbeat_time
        pos = self._ned_to_map(tel.position_ned) if tel.position_ned is not None else (0.0, 0.0, 0.0)
        armed = bool(tel.base_mode & _MAV_MODE_FLAG_SAFETY_ARMED)
        landed = (tel.landed_state == _MAV_LANDED_STATE_ON_GROUND) if tel.landed_state is not None else not armed
        return messages.VehicleState(
            header=messages.Header(stamp_ns=int(self._stamp_clock_ns()), frame_id="map"),
            position_m=pos,
            velocity_m_s=ned_to_enu(tel.velocity_ned),
            orientation_wxyz=quat_ned_frd_to_enu_flu(tel.attitude_ned_frd),
            armed=armed,
            mode=px4_mode_name(tel.custom_mode) if tel.heartbeat_time else "",
            landed=landed,
            connected=self._ready and hb_age < self.settings.heartbeat_timeout_s and not self._closed.is_set(),
            heartbeat_age_s=hb_age if math.isfinite(hb_age) else 1e9,
            battery_pct=tel.battery_pct,
            battery_v=tel.battery_v,
            status_text=tel.last_status_text,
        )

