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
conversions are :mod:`sewerdrone.px4`'s, given to the bridge by :mod:`onboard.bridge.frames` only (:func:`ned_to_enu`, :func:`enu_to_ned`,
:func:`yaw_ned_to_enu`, :func:`yaw_enu_to_ned`, :func:`quat_ned_frd_to_enu_flu`,
:func:`quat_enu_flu_to_ned_frd`, re-exported here); no pymavlink message leaves the bridge.

Parts: :class:`MavlinkBridge` is the one class the rest of ``onboard`` uses; it owns one of each part of
:mod:`onboard.bridge` (the link and its loops, telemetry, parameters, commands, the setpoint stream, the
odometry forwarder) and routes each received message to the part that takes it. The settings, records,
frame conversions and PX4 numbers are re-exported from here.

Pointing it at PX4 SITL: PX4 SITL's offboard API link sends to UDP 14540 on localhost, so
``sewerdrone onboard --mavlink udpin:0.0.0.0:14540`` (the default) flies it; any pymavlink URL works
(``udpout:192.168.1.10:14540``, ``serial:/dev/ttyACM0:921600`` is written ``/dev/ttyACM0`` with the baud
in ``BridgeSettings.baud``).
"""

from __future__ import annotations

import logging
import time
from typing import Any, Sequence

from sewerdrone import messages
from sewerdrone.errors import VehicleError, VehicleTimeout
from sewerdrone.settings import check_range
from onboard.bridge.commands import CommandClient
from onboard.bridge.frames import (
    R_ENU_NED,
    R_FRD_FLU,
    enu_to_ned,
    ned_to_enu,
    quat_enu_flu_to_ned_frd,
    quat_ned_frd_to_enu_flu,
    wrap_angle,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)
from onboard.bridge.link import MavlinkLink
from onboard.bridge.odometry import OdometryForwarder
from onboard.bridge.params import ParameterManager
from onboard.bridge.px4 import (
    COM_OBL_RC_ACT_HOLD,
    COM_OBL_RC_ACT_NAMES,
    MAV_AUTOPILOT_INVALID,
    MAV_TYPE_GCS,
    PX4_AUTO_SUB_MODE_LOITER,
    PX4_AUTO_SUB_MODES,
    PX4_MAIN_MODE_AUTO,
    PX4_MAIN_MODE_OFFBOARD,
    PX4_MAIN_MODES,
    decode_param_value,
    px4_custom_mode,
    px4_mode_name,
)
from onboard.bridge.settings import (
    EKF2_VIO_PARAMS,
    XY_GAIN_RANGES,
    BridgeSettings,
    OffboardLossConfig,
    StatusText,
    XyGainsConfig,
)
from onboard.bridge.setpoints import SetpointStreamer
from onboard.bridge.telemetry import TelemetryTracker

__all__ = [
    "COM_OBL_RC_ACT_HOLD", "COM_OBL_RC_ACT_NAMES", "EKF2_VIO_PARAMS", "PX4_AUTO_SUB_MODES", "PX4_AUTO_SUB_MODE_LOITER",
    "PX4_MAIN_MODES", "PX4_MAIN_MODE_AUTO", "PX4_MAIN_MODE_OFFBOARD", "R_ENU_NED", "R_FRD_FLU", "XY_GAIN_RANGES",
    "BridgeSettings", "MavlinkBridge", "OffboardLossConfig", "StatusText", "XyGainsConfig", "decode_param_value",
    "enu_to_ned", "ned_to_enu", "px4_custom_mode", "px4_mode_name", "quat_enu_flu_to_ned_frd", "quat_ned_frd_to_enu_flu",
    "wrap_angle", "yaw_enu_to_ned", "yaw_ned_to_enu",
]

log = logging.getLogger(__name__)


class MavlinkBridge:
    """A MAVLink 2 link to one PX4-like autopilot, in ``map`` (ENU) terms.

    Parameters
    ----------
    url : str
        A pymavlink connection string; PX4 SITL's offboard link is ``udpin:0.0.0.0:14540``.
    settings : BridgeSettings
        Rates, timeouts, identity.
    clock : callable, optional
        Lockstep runs (evaluation/evaluate.py): seconds, monotonic, for every timeout, telemetry age and
        the setpoint stream's cadence (default :func:`time.monotonic`).
    stamp_clock_ns : callable, optional
        Nanoseconds for VehicleState stamps and TIMESYNC answers (default :func:`sewerdrone.messages.now_ns`).
    threaded : bool
        False: no receive/transmit threads; the caller drives :meth:`pump`.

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
        stamp = stamp_clock_ns if stamp_clock_ns is not None else messages.now_ns
        self._link = MavlinkLink(url, settings, clock=clock if clock is not None else time.monotonic,
                                 threaded=threaded, on_message=self._handle)
        self._telemetry = TelemetryTracker(self._link, stamp)
        self._params = ParameterManager(self._link)
        self._commands = CommandClient(self._link, self._telemetry)
        self._setpoints = SetpointStreamer(self._link, self._telemetry)
        self._odometry = OdometryForwarder(self._link, stamp)
        self._connected = False
        self._ready = False  # connected AND the parameters are set: only then the mission may fly

    # -- connection ---------------------------------------------------------------------------

    def connect(self, timeout_s: float = 10.0) -> OffboardLossConfig:
        """Open the link, wait for the autopilot's heartbeat, start the setpoint stream, read (and maybe
        set) the offboard-loss parameters, the position-loop gains and EKF2 (:mod:`onboard.bridge.params`).

        Raises :class:`VehicleTimeout` when no heartbeat comes within ``timeout_s`` (the link stays open:
        call again to keep waiting, or :meth:`close`), :class:`VehicleError` when the link cannot be opened.
        """
        check_range("timeout_s", timeout_s, 0.01, 3600.0)
        link = self._link
        if link.closed.is_set():
            raise VehicleError("this bridge was closed; make a new one")
        if self._connected:
            return self.offboard_loss
        link.open()
        deadline = link.clock() + float(timeout_s)
        with link.cond:
            while not self._telemetry.heard and link.wait_step(deadline, 0.1):
                pass
            got = self._telemetry.heard
        if not got:
            raise VehicleTimeout(f"no autopilot heartbeat on {self.url} within {timeout_s:.1f} s")
        self._connected = True
        log.info("autopilot %d/%d found on %s, mode %s", link.target_system, link.target_component, self.url, self.mode())
        link.start_transmit(self._setpoints)
        self._params.configure()
        self._ready = True  # only now: the mission must not arm on a vehicle still being set up
        return self.offboard_loss

    def close(self) -> None:
        """Set back the parameters changed on connect (``restore_xy_gains``, ``restore_params``), stop the
        threads and close the link (idempotent)."""
        if not self._link.closed.is_set() and self._connected:
            self._params.restore()
        self._link.close()
        self._connected = False
        self._ready = False

    def __enter__(self) -> "MavlinkBridge":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def _threads(self) -> list:
        """The link's receive/transmit threads (none in lockstep)."""
        return self._link.threads

    # -- receive: each message to the part that takes it --------------------------------------

    def _handle(self, msg: Any) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return
        src = msg.get_srcSystem()
        if src == self.settings.source_system and msg.get_srcComponent() == self.settings.source_component:
            return  # our own echo
        link, tel = self._link, self._telemetry
        now = link.clock()
        with link.cond:
            if mtype == "HEARTBEAT":
                if msg.autopilot == MAV_AUTOPILOT_INVALID or msg.type == MAV_TYPE_GCS:
                    return
                if not tel.heard:  # the first autopilot heard is the one the bridge talks to
                    link.target_system, link.target_component = src, msg.get_srcComponent()
                elif src != link.target_system:
                    return
                tel.on_heartbeat(msg, now)
                link.cond.notify_all()
                return
            if tel.heard and src != link.target_system:
                return
            if tel.handle(mtype, msg, src, now):
                return
            if mtype == "COMMAND_ACK":
                self._commands.on_ack(msg, now)
                link.cond.notify_all()
            elif mtype == "PARAM_VALUE":
                self._params.on_value(msg)
                link.cond.notify_all()
            elif mtype == "TIMESYNC":
                self._odometry.on_timesync(msg)

    def _statustext(self, msg: Any, src: int, now: float) -> None:
        self._telemetry.statustext(msg, src, now)

    def pump(self, now_s: float | None = None, *, max_messages: int = 1000) -> int:
        """Lockstep mode (``threaded=False``): handle every MAVLink message waiting on the link, then
        send the heartbeat and the setpoint when due by the injected clock. Returns how many messages
        were handled. Harmless before :meth:`connect` opened the link (returns 0)."""
        return self._link.pump(self._setpoints if self._connected else None, now_s, max_messages=max_messages)

    def spawn(self, target: Any, name: str) -> Any:
        """A thread for blocking vehicle work (connect, arm, land): :meth:`MavlinkLink.spawn`; in
        lockstep its waits follow :meth:`pump`, so seeded runs repeat exactly."""
        return self._link.spawn(target, name)

    def settle(self, timeout_s: float = 10.0) -> bool:
        """Lockstep: wait until the threads of :meth:`spawn` have parked after the latest :meth:`pump`
        (or ended). Threaded: True at once."""
        return self._link.settle(timeout_s)

    def sleep(self, seconds: float, stop: Any = None) -> None:
        """Wait ``seconds`` of the bridge's clock (simulated in lockstep), or until ``stop`` is set or the
        link closes."""
        self._link.sleep(seconds, stop)

    # -- setpoints ----------------------------------------------------------------------------

    def set_streaming(self, enabled: bool) -> None:
        """Start or stop the setpoint stream (it runs from :meth:`connect` on). Stopping it in flight
        triggers the autopilot's offboard-loss failsafe after COM_OF_LOSS_T: for tests and diagnostics."""
        self._setpoints.streaming = bool(enabled)

    @property
    def setpoints_sent(self) -> int:
        """How many setpoints the stream has sent so far."""
        return self._setpoints.sent

    def set_position_target(
        self, position_map_m: Sequence[float], yaw_rad: float | None = None, *, max_speed_m_s: float | None = None,
        velocity_map_m_s: Sequence[float] | None = None, acceleration_map_m_s2: Sequence[float] | None = None,
    ) -> None:
        """Fly to ``position_map_m`` (map ENU, m) with heading ``yaw_rad`` (map, CCW from +x; None keeps
        the autopilot's). With ``max_speed_m_s`` the streamed setpoint is a jerk-limited trajectory to the
        goal at most that fast (:mod:`onboard.trajectory`, ``BridgeSettings.trajectory``), sent with its
        velocity and acceleration as feed-forward; without it, the goal is sent as it is, with
        ``velocity_map_m_s`` (m/s) and ``acceleration_map_m_s2`` (m/s²) as feed-forward when given."""
        self._setpoints.set_position_target(position_map_m, yaw_rad, max_speed_m_s=max_speed_m_s,
                                            velocity_map_m_s=velocity_map_m_s, acceleration_map_m_s2=acceleration_map_m_s2)

    def set_velocity_target(self, vel_map_m_s: Sequence[float], yaw_rad: float | None = None) -> None:
        """Fly at ``vel_map_m_s`` (map ENU, m/s) with heading ``yaw_rad`` (None keeps the autopilot's)."""
        self._setpoints.set_velocity_target(vel_map_m_s, yaw_rad)

    def hold_position(self) -> None:
        """Hold the current position (the setpoint becomes the latest reported position, yaw kept)."""
        st = self.state()
        self.set_position_target(st.position_m, None)

    def current_setpoint_map(self) -> tuple[str, tuple[float, float, float]] | None:
        """The commanded (kind, vector in map ENU), or None before the first one."""
        return self._setpoints.current_setpoint_map()

    def streamed_setpoint_map(self) -> tuple[str, tuple[float, float, float], tuple[float, float, float]] | None:
        """What the stream last sent (kind, position, velocity; map ENU): with a max speed, the trajectory's
        point and feed-forward rather than its goal. None before the first send."""
        return self._setpoints.last_sent_map()

    # -- visual odometry ----------------------------------------------------------------------

    def send_odometry(self, odom: messages.VisualOdometry, *, reset_counter: int | None = None,
                      offset_map_m: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Forward the tracking camera's visual odometry to the autopilot as MAVLink ``ODOMETRY``
        (:mod:`onboard.bridge.odometry`): pose and velocity in ``MAV_FRAME_LOCAL_NED``, body FRD, the
        variances on the covariances' diagonals, ``estimator_type`` VIO, ``quality`` and the reset counter
        (``reset_counter`` overrides the VIO's: a correction counts as a reset). ``offset_map_m`` (map
        ENU, m) is added to the position (the shaft localizer's correction). PX4 fuses it with
        ``EKF2_EV_CTRL`` (``tune_ekf2``)."""
        self._odometry.send(odom, reset_counter=reset_counter, offset_map_m=offset_map_m)

    @property
    def odometry_sent(self) -> int:
        """How many ODOMETRY messages were sent."""
        return self._odometry.sent

    # -- commands -----------------------------------------------------------------------------

    def arm(self) -> None:
        """Arm; confirmed from HEARTBEAT. CommandDenied (with the autopilot's reason) when refused."""
        self._commands.arm()

    def disarm(self, *, force: bool = False) -> None:
        """Disarm (``force`` = 21196, PX4's magic to disarm in flight); confirmed from HEARTBEAT."""
        self._commands.disarm(force=force)

    def set_offboard(self) -> None:
        """Switch to OFFBOARD (DO_SET_MODE 1, 6) and confirm it from HEARTBEAT.custom_mode. PX4 refuses
        it unless setpoints have been streaming (they are, from :meth:`connect` on)."""
        self._commands.set_offboard()

    def set_hold_mode(self) -> None:
        """Switch to PX4's AUTO.LOITER (Hold) and confirm it."""
        self._commands.set_hold_mode()

    def land(self) -> None:
        """Land where the vehicle is (MAV_CMD_NAV_LAND; PX4 switches to AUTO.LAND and disarms itself
        after touch-down)."""
        self._commands.land()

    # -- parameters ---------------------------------------------------------------------------

    @property
    def offboard_loss(self) -> OffboardLossConfig:
        """COM_OF_LOSS_T / COM_OBL_RC_ACT as found (and maybe set to Hold) on connect."""
        return self._params.offboard_loss

    @property
    def xy_gains(self) -> XyGainsConfig:
        """The MPC_XY_* gains as found and left on connect (``tune_xy_gains``)."""
        return self._params.xy_gains

    @property
    def ekf2(self) -> XyGainsConfig:
        """The EKF2 parameters as found and left on connect (``tune_ekf2``)."""
        return self._params.ekf2

    @property
    def fuses_vision_xy(self) -> bool:
        """Whether the autopilot fuses the forwarded ODOMETRY's horizontal position (EKF2_EV_CTRL bit 0,
        as left on connect): only then does a VIO correction (a reset) move its estimate. False when the
        parameter was not read (before connect, another autopilot)."""
        cfg = self._params.ekf2
        value = cfg.read_back.get("EKF2_EV_CTRL") if cfg.requested else cfg.previous.get("EKF2_EV_CTRL")
        return value is not None and int(value) & 1 == 1

    def read_param(self, name: str) -> float | None:
        """A parameter's value (integer parameters decoded), or None when the autopilot does not answer."""
        return self._params.read(name)

    def set_param_int(self, name: str, value: int, *, like_raw: float | None = None) -> int | None:
        """Set an INT32 parameter and return the value read back (None when unanswered). PX4 wants
        integers bytewise; when the peer sent the parameter as a plain float (``like_raw`` integral) it is
        answered the same way."""
        return self._params.set_int(name, value, like_raw=like_raw)

    def set_param_float(self, name: str, value: float) -> float | None:
        """Set a REAL32 parameter and return the value read back from its PARAM_VALUE (None when
        unanswered). The caller checks the range: PX4 does not enforce the documented limits."""
        return self._params.set_float(name, value)

    # -- telemetry ----------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        """Ready: the parameters are set (:meth:`connect` returned) and the autopilot's heartbeat is fresh
        (within ``heartbeat_timeout_s``)."""
        return self._ready and self.heartbeat_age_s() < self.settings.heartbeat_timeout_s

    @property
    def armed(self) -> bool:
        return self._telemetry.armed

    def mode(self) -> str:
        """The autopilot's flight mode ("OFFBOARD", "AUTO.LAND", ...), "" before the first heartbeat."""
        return self._telemetry.mode()

    def heartbeat_age_s(self) -> float:
        """Seconds since the autopilot's last heartbeat (inf before the first)."""
        return self._telemetry.heartbeat_age_s()

    def position_age_s(self) -> float:
        """Seconds since the last LOCAL_POSITION_NED (inf before the first)."""
        return self._telemetry.position_age_s()

    def pop_status_texts(self) -> list[StatusText]:
        """The STATUSTEXTs that arrived since the last call (oldest first)."""
        return self._telemetry.pop_status_texts()

    def state(self) -> messages.VehicleState:
        """The vehicle as the autopilot reports it, in ``map`` (ENU, FLU body)."""
        return self._telemetry.state(ready=self._ready)
