"""The PX4 stand-in's commander: arming, modes and failsafes, with PX4's reasons for every refusal.

* Arm (COMPONENT_ARM_DISARM) is refused while the estimator has no position yet, in AUTO.LAND /
  AUTO.RTL, in OFFBOARD without a setpoint stream, and with the battery below 10 %; disarm is refused
  in the air. Param2 21196 forces either. Each refusal is a COMMAND_ACK and a STATUSTEXT saying why.
* DO_SET_MODE: PX4 custom modes only; OFFBOARD only while setpoints stream
  (:class:`~sim.px4.offboard.OffboardSetpoints`), any mode but MANUAL only with a valid estimate,
  AUTO.TAKEOFF only armed. An accepted change is acknowledged twice (``duplicate_mode_ack``).
  NAV_TAKEOFF (param7: AMSL altitude), NAV_LAND, NAV_RETURN_TO_LAUNCH.
* The offboard-loss failsafe after ``COM_OF_LOSS_T`` without setpoints while armed in OFFBOARD, with the
  action of ``COM_OBL_RC_ACT``: this vehicle has no RC, so the manual modes (0 Position, 1 Altitude,
  2 Manual) fall back to descending (Land), 3 Return, 4 Land, 5 Hold, 6 Terminate and 7 Disarm cut
  the motors. It clears when setpoints stream again, on disarm or on a mode change.
* Disarm when not taking off within ``COM_DISARM_PRFLT`` of arming and ``COM_DISARM_LAND`` after
  landing (:class:`~sim.px4.land_detector.LandDetector`).

The mode reported is the failsafe's while one is active, else the one the user chose.
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING

from sim.px4.clock import Clock
from sim.px4.conventions import AUTO, MANUAL, MODE_NAMES, OFFBOARD, POSCTL, SUB_LAND, SUB_LOITER, SUB_RTL, SUB_TAKEOFF, px4_mode_name

if TYPE_CHECKING:
    from sim.px4.estimator import Estimator
    from sim.px4.land_detector import LandDetector
    from sim.px4.link import MavlinkEndpoint
    from sim.px4.navigator import Navigator
    from sim.px4.offboard import OffboardSetpoints
    from sim.px4.params import Parameters
    from sim.px4.settings import AutopilotParams
    from sim.vehicle import Quadrotor

log = logging.getLogger(__name__)

__all__ = ["Commander"]

#: COMPONENT_ARM_DISARM param2 that forces arming or disarming (PX4, MAVLink spec).
_FORCE_MAGIC = 21196


class Commander:
    """Arming state, the user's mode and the failsafe's; the commands that change them.

    The collaborators are the autopilot's other parts: the vehicle (motors, battery), the parameter
    table, the clock, the link (acks and STATUSTEXT), the estimator (valid or not), the offboard stream,
    the land detector and the navigator (hold point, take-off altitude).
    """

    def __init__(self, *, vehicle: Quadrotor, params: Parameters, clock: Clock, link: MavlinkEndpoint, estimator: Estimator,
                 offboard: OffboardSetpoints, land: LandDetector, nav: Navigator, settings: AutopilotParams) -> None:
        self._vehicle = vehicle
        self._params = params
        self._clock = clock
        self._link = link
        self._estimator = estimator
        self._offboard = offboard
        self._land = land
        self._nav = nav
        self._settings = settings
        self.armed = False
        self.user_mode: tuple[int, int] = (POSCTL, 0)
        self.failsafe_mode: tuple[int, int] | None = None
        self.failsafe_reason = ""
        self._armed_at_s = 0.0
        self._flown_since_arm = False

    @property
    def mode(self) -> tuple[int, int]:
        """The mode PX4 would report: ``(main_mode, sub_mode)`` (a failsafe's mode while it is active)."""
        return self.failsafe_mode or self.user_mode

    # ------------------------------------------------------------------------------- each update

    def update(self) -> None:
        """Land detection, the automatic disarms, the offboard-loss failsafe, take-off completion."""
        ml = self._link.ml
        now = self._clock.now_s
        land = self._land
        land.update(self._vehicle.on_ground, now)
        if not self._vehicle.on_ground and self.armed:
            self._flown_since_arm = True
        if self.armed:
            if land.landed and not self._flown_since_arm:
                limit = float(self._params["COM_DISARM_PRFLT"])
                if limit > 0 and now - self._armed_at_s >= limit:
                    self._disarm("no takeoff within COM_DISARM_PRFLT")
                    self._link.statustext(ml.MAV_SEVERITY_INFO, "Disarmed by auto preflight disarming")
            elif land.landed and self._flown_since_arm and land.ground_since_s is not None:
                limit = float(self._params["COM_DISARM_LAND"])
                if limit >= 0 and land.landed_for_s(now) >= limit:
                    self._disarm("landed (COM_DISARM_LAND)")
                    self._link.statustext(ml.MAV_SEVERITY_INFO, "Disarmed by landing")
        # offboard loss failsafe (only while armed in OFFBOARD)
        if self.armed and self.user_mode == (OFFBOARD, 0):
            if self.failsafe_mode is None and self._offboard.lost(float(self._params["COM_OF_LOSS_T"])):
                self._offboard_loss_failsafe()
            elif self.failsafe_mode is not None and self._offboard.stream_ok():
                log.info("offboard signal regained: back to OFFBOARD")
                self.failsafe_mode = None
                self.failsafe_reason = ""
        # takeoff completion → hold (as PX4's AUTO.TAKEOFF → AUTO.LOITER)
        if self.mode == (AUTO, SUB_TAKEOFF) and self._nav.takeoff_reached():
            self.user_mode = (AUTO, SUB_LOITER)

    def _offboard_loss_failsafe(self) -> None:
        act = int(self._params["COM_OBL_RC_ACT"])
        if act == 5:
            self.failsafe_mode, what = (AUTO, SUB_LOITER), "holding"
        elif act == 3:
            self.failsafe_mode, what = (AUTO, SUB_RTL), "returning"
        elif act in (6, 7):
            self.failsafe_mode, what = None, "disarming"
        else:  # 0–2 need RC, which this vehicle lacks: PX4 falls back to descending; 4 = Land
            self.failsafe_mode, what = (AUTO, SUB_LAND), "landing"
        self.failsafe_reason = "offboard control signal lost"
        self._link.statustext(self._link.ml.MAV_SEVERITY_WARNING, f"Failsafe activated: no offboard signal, {what}")
        log.warning("offboard loss failsafe (COM_OBL_RC_ACT=%d): %s", act, what)
        if act in (6, 7):
            self._disarm("offboard loss failsafe (COM_OBL_RC_ACT=%d)" % act)

    # ------------------------------------------------------------------------------- commands

    def on_command(self, command: int, p: list[float], src: tuple[int, int]) -> bool:
        """Handle COMMAND_LONG/_INT ``command`` with params ``p`` from ``src``; False: not a commander's."""
        ml = self._link.ml
        if command == ml.MAV_CMD_COMPONENT_ARM_DISARM:
            self._cmd_arm(p, src)
        elif command == ml.MAV_CMD_DO_SET_MODE:
            self._cmd_set_mode(p, src)
        elif command == ml.MAV_CMD_NAV_TAKEOFF:
            self._cmd_takeoff(p, src)
        elif command == ml.MAV_CMD_NAV_LAND:
            self._set_user_mode((AUTO, SUB_LAND))
            self._link.ack(command, ml.MAV_RESULT_ACCEPTED, src)
        elif command == ml.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            if not self.armed:
                self._link.ack(command, ml.MAV_RESULT_DENIED, src)
            else:
                self._set_user_mode((AUTO, SUB_RTL))
                self._link.ack(command, ml.MAV_RESULT_ACCEPTED, src)
        else:
            return False
        return True

    def _cmd_arm(self, p: list[float], src: tuple[int, int]) -> None:
        link, ml = self._link, self._link.ml
        cmd = ml.MAV_CMD_COMPONENT_ARM_DISARM
        force = int(round(p[1])) == _FORCE_MAGIC
        if p[0] >= 0.5:
            if self.armed:
                link.ack(cmd, ml.MAV_RESULT_ACCEPTED, src)
                return
            denial = None if force else self._arm_denial()
            if denial is not None:
                link.refuse(cmd, denial[0], src, ml.MAV_SEVERITY_CRITICAL, denial[1])
                return
            self._arm()
            link.ack(cmd, ml.MAV_RESULT_ACCEPTED, src)
        else:
            if not self.armed:
                link.ack(cmd, ml.MAV_RESULT_ACCEPTED, src)
                return
            if not self._land.landed and not force:
                link.refuse(cmd, ml.MAV_RESULT_DENIED, src, ml.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
                return
            self._disarm("disarmed by command")
            link.ack(cmd, ml.MAV_RESULT_ACCEPTED, src)

    def _arm_denial(self) -> tuple[int, str] | None:
        ml = self._link.ml
        if not self._estimator.valid():
            return ml.MAV_RESULT_TEMPORARILY_REJECTED, "Arming denied: estimator not ready, no valid local position estimate"
        main, sub = self.mode
        if main == AUTO and sub in (SUB_LAND, SUB_RTL):
            return ml.MAV_RESULT_DENIED, f"Arming denied: {px4_mode_name(main, sub)} mode prevents arming"
        if main == OFFBOARD and not self._offboard.stream_ok():
            return ml.MAV_RESULT_TEMPORARILY_REJECTED, "Arming denied: offboard mode without a setpoint stream (offboard control signal lost)"
        if self._vehicle.battery_fraction < 0.10:
            return ml.MAV_RESULT_DENIED, "Arming denied: battery level too low"
        return None

    def _mode_denial(self, mode: tuple[int, int]) -> tuple[int, str] | None:
        ml = self._link.ml
        main, sub = mode
        if (main, sub) not in MODE_NAMES:
            return ml.MAV_RESULT_DENIED, f"Switching to mode {main}.{sub} is not supported"
        if main != MANUAL and not self._estimator.valid():
            return ml.MAV_RESULT_TEMPORARILY_REJECTED, f"Switching to {px4_mode_name(main, sub)} denied: no position estimate"
        if main == OFFBOARD and not self._offboard.stream_ok():
            return ml.MAV_RESULT_TEMPORARILY_REJECTED, "Switching to Offboard is currently not possible: no setpoint stream"
        if mode == (AUTO, SUB_TAKEOFF) and not self.armed:
            return ml.MAV_RESULT_TEMPORARILY_REJECTED, "Takeoff denied: vehicle not armed"
        return None

    def _cmd_set_mode(self, p: list[float], src: tuple[int, int]) -> None:
        link, ml = self._link, self._link.ml
        cmd = ml.MAV_CMD_DO_SET_MODE
        base = int(p[0]) if math.isfinite(p[0]) else 0
        if not base & ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            link.refuse(cmd, ml.MAV_RESULT_DENIED, src, ml.MAV_SEVERITY_WARNING, "Mode change denied: only PX4 custom modes are supported")
            return
        main = int(p[1]) if math.isfinite(p[1]) else 0
        sub = int(p[2]) if math.isfinite(p[2]) else 0
        mode = (main, sub if main == AUTO else 0)
        denial = self._mode_denial(mode)
        if denial is not None:
            link.refuse(cmd, denial[0], src, ml.MAV_SEVERITY_CRITICAL, denial[1])
            return
        if mode == (AUTO, SUB_TAKEOFF):
            self._start_takeoff(float(self._params["MIS_TAKEOFF_ALT"]))
        else:
            self._set_user_mode(mode)
        link.ack(cmd, ml.MAV_RESULT_ACCEPTED, src, duplicate=self._settings.duplicate_mode_ack)

    def _cmd_takeoff(self, p: list[float], src: tuple[int, int]) -> None:
        link, ml = self._link, self._link.ml
        cmd = ml.MAV_CMD_NAV_TAKEOFF
        if not self._estimator.valid():
            link.refuse(cmd, ml.MAV_RESULT_TEMPORARILY_REJECTED, src, ml.MAV_SEVERITY_CRITICAL, "Takeoff denied: no position estimate")
            return
        if not self.armed:
            link.refuse(cmd, ml.MAV_RESULT_DENIED, src, ml.MAV_SEVERITY_CRITICAL, "Takeoff denied: vehicle not armed")
            return
        alt = float(self._params["MIS_TAKEOFF_ALT"])
        if math.isfinite(p[6]):
            alt = max(0.5, p[6] - self._settings.home_amsl_m)
        self._start_takeoff(alt)
        link.ack(cmd, ml.MAV_RESULT_ACCEPTED, src)

    # ------------------------------------------------------------------------------- transitions

    def _arm(self) -> None:
        self.armed = True
        self._armed_at_s = self._clock.now_s
        self._flown_since_arm = False
        self._vehicle.set_armed(True)
        self._nav.capture_hold()
        log.info("armed in %s", px4_mode_name(*self.mode))

    def _disarm(self, reason: str) -> None:
        self.armed = False
        self._vehicle.set_armed(False)
        if self.failsafe_mode is not None:
            self.failsafe_mode = None
            self.failsafe_reason = ""
        if self.user_mode == (AUTO, SUB_TAKEOFF):
            self.user_mode = (AUTO, SUB_LOITER)
        log.info("disarmed: %s", reason)

    def _start_takeoff(self, alt_above_home_m: float) -> None:
        self._nav.set_takeoff_altitude(alt_above_home_m)
        self._set_user_mode((AUTO, SUB_TAKEOFF))

    def _set_user_mode(self, mode: tuple[int, int]) -> None:
        if mode != self.user_mode or self.failsafe_mode is not None:
            log.info("mode %s → %s", px4_mode_name(*self.mode), px4_mode_name(*mode))
        self.user_mode = mode
        self.failsafe_mode = None
        self.failsafe_reason = ""
