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

``map`` (ENU, body FLU) ↔ PX4 local NED (body FRD) is converted in one place, :mod:`sewerdrone.px4`
(through :mod:`sim.px4.conventions`: :func:`ned_enu`, :func:`yaw_ned_enu`, :func:`quat_enu_flu_to_ned_frd`).

All timing comes from the ``now_s`` given to :meth:`SimAutopilot.update`, so the simulator's fast
mode drives it with simulated time.

:class:`SimAutopilot` is the composition of the parts in :mod:`sim.px4` (the MAVLink endpoint, the
parameter table, the estimator, the offboard stream, the land detector, the commander, the navigator,
the telemetry); it routes each message to its part and runs them in PX4's order each update. The
position controller the modes feed is the vehicle's (:mod:`sim.multicopter.control`).
"""

from __future__ import annotations

import logging
from typing import Any

from sim.px4.clock import Clock
from sim.px4.commander import Commander
from sim.px4.conventions import (
    ALTCTL,
    AUTO,
    MANUAL,
    OFFBOARD,
    POSCTL,
    PX4_MAIN,
    PX4_SUB_AUTO,
    SUB_LAND,
    SUB_LOITER,
    SUB_RTL,
    SUB_TAKEOFF,
    decode_px4_custom_mode,
    mavlink_module,
    ned_enu,
    px4_custom_mode,
    px4_mode_name,
    quat_enu_flu_to_ned_frd,
    quat_ned_frd_to_enu_flu,
    yaw_ned_enu,
)
from sim.px4.estimator import Estimator
from sim.px4.land_detector import LandDetector
from sim.px4.link import MavlinkEndpoint
from sim.px4.navigator import Navigator
from sim.px4.offboard import OffboardSetpoints
from sim.px4.params import DEFAULT_PX4_PARAMS, Parameters
from sim.px4.settings import AutopilotParams, AutopilotStatus
from sim.px4.telemetry import Telemetry
from sim.vehicle import Quadrotor

log = logging.getLogger(__name__)

__all__ = [
    "ALTCTL",
    "AUTO",
    "AutopilotParams",
    "AutopilotStatus",
    "DEFAULT_PX4_PARAMS",
    "MANUAL",
    "OFFBOARD",
    "POSCTL",
    "PX4_MAIN",
    "PX4_SUB_AUTO",
    "SUB_LAND",
    "SUB_LOITER",
    "SUB_RTL",
    "SUB_TAKEOFF",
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
        self._params = Parameters(vehicle, params)  # before the socket: bad overrides open nothing
        self._clock = Clock()
        self._link = MavlinkEndpoint(url, sysid=self.sysid, compid=self.compid, clock=self._clock,
                                     duplicate_ack_delay_s=settings.duplicate_ack_delay_s,
                                     max_messages_per_update=settings.max_messages_per_update)
        self._estimator = Estimator(vehicle, self._params, self._clock, init_s=settings.estimator_init_s)
        self._offboard = OffboardSetpoints(self._clock, min_s=settings.offboard_stream_min_s,
                                           max_gap_s=settings.offboard_stream_max_gap_s)
        self._land = LandDetector(settings.land_detect_s)
        self._nav = Navigator(vehicle, self._params, self._offboard)
        self._commander = Commander(vehicle=vehicle, params=self._params, clock=self._clock, link=self._link,
                                    estimator=self._estimator, offboard=self._offboard, land=self._land, nav=self._nav,
                                    settings=settings)
        self._telemetry = Telemetry(vehicle=vehicle, clock=self._clock, link=self._link, commander=self._commander,
                                    estimator=self._estimator, land=self._land, settings=settings)

    # ------------------------------------------------------------------------------- public API

    @property
    def armed(self) -> bool:
        return self._commander.armed

    @property
    def mode(self) -> tuple[int, int]:
        """The mode PX4 would report: ``(main_mode, sub_mode)`` (a failsafe's mode while it is active)."""
        return self._commander.mode

    @property
    def messages_in(self) -> int:
        """MAVLink messages received (BAD_DATA not counted)."""
        return self._link.messages_in

    @property
    def messages_out(self) -> int:
        """MAVLink messages sent."""
        return self._link.messages_out

    @property
    def external_vision(self) -> dict[str, Any]:
        """What the estimator makes of the ODOMETRY stream: fused count, rejected, last reset counter, and
        whether it is current."""
        return self._estimator.external_vision()

    def param(self, name: str) -> float:
        """A PX4 parameter's value."""
        if name not in self._params:
            raise ValueError(f"name: unknown PX4 parameter {name!r}")
        return self._params[name]

    def status(self) -> AutopilotStatus:
        """A snapshot of the autopilot's state."""
        c, link = self._commander, self._link
        main, sub = c.mode
        return AutopilotStatus(
            time_s=self._clock.now_s,
            armed=c.armed,
            main_mode=main,
            sub_mode=sub,
            mode=px4_mode_name(main, sub),
            user_mode=px4_mode_name(*c.user_mode),
            failsafe=c.failsafe_mode is not None,
            failsafe_reason=c.failsafe_reason,
            landed=self._land.landed,
            estimator_valid=self._estimator.valid(),
            offboard_stream_ok=self._offboard.stream_ok(),
            gcs_seen=link.gcs_seen,
            peer_seen=link.peer_seen,
            messages_in=link.messages_in,
            messages_out=link.messages_out,
        )

    def update(self, now_s: float) -> None:
        """Process all pending MAVLink input, run the mode logic and failsafes, send due telemetry.

        ``now_s`` is the simulation clock (seconds, any origin, non-decreasing).
        """
        if self._link.closed:
            return
        self._clock.advance(float(now_s))
        self._link.receive(self._on_message)
        self._commander.update()
        self._nav.apply(self._commander.mode, self._commander.armed)
        self._link.send_pending_acks()
        self._telemetry.send_due()

    def close(self) -> None:
        """Close the MAVLink socket; idempotent."""
        self._link.close()

    def __enter__(self) -> "SimAutopilot":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------------------- routing

    def _on_message(self, mtype: str, msg: Any, src: tuple[int, int]) -> None:
        """Each message to the part that handles it (those with a target only when addressed to us)."""
        link, ml = self._link, self._link.ml
        if mtype == "ODOMETRY":
            self._estimator.on_odometry(msg, ml)
        elif mtype == "TIMESYNC":
            if msg.tc1 == 0:
                link.send("timesync_send", int(self._clock.now_s * 1e9), msg.ts1)
        elif not link.for_us(msg):
            return
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._offboard.on_setpoint(msg, ml)
        elif mtype == "COMMAND_LONG":
            self._on_command(msg.command, [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7], src)
        elif mtype == "COMMAND_INT":
            self._on_command(msg.command, [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z], src)
        elif mtype == "PARAM_REQUEST_READ":
            self._params.on_request_read(link, msg.param_id, msg.param_index)
        elif mtype == "PARAM_REQUEST_LIST":
            self._params.on_request_list(link)
        elif mtype == "PARAM_SET":
            self._params.on_set(link, msg.param_id, msg.param_value)

    def _on_command(self, command: int, p: list[float], src: tuple[int, int]) -> None:
        if not (self._commander.on_command(command, p, src) or self._telemetry.on_command(command, p, src)):
            self._link.ack(command, self._link.ml.MAV_RESULT_UNSUPPORTED, src)
