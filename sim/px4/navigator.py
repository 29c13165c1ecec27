"""What each mode of the PX4 stand-in flies: the setpoints it gives the vehicle's position controller.

* OFFBOARD: the latest offboard setpoint (a yaw rate becomes a yaw ahead by the vehicle's yaw time
  constant); before the first one, hold.
* AUTO.TAKEOFF: climb above where the mode began to the take-off altitude (never descend to take off);
  once within 0.1 m of it, AUTO.LOITER at that altitude.
* AUTO.LAND: descend at ``MPC_LAND_SPEED`` above where the mode began.
* AUTO.RTL: climb to the return altitude (at least ``MIS_TAKEOFF_ALT``), fly over home (the map
  origin), descend at ``MPC_LAND_SPEED``.
* POSCTL / ALTCTL / MANUAL (no sticks on this vehicle) and AUTO.LOITER: hold where the mode began.

Every mode change captures the hold point: the estimated position and heading at that moment.
Everything is in ``map`` (ENU) in the estimated frame, as PX4's setpoints are.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from sim.px4.conventions import AUTO, OFFBOARD, SUB_LAND, SUB_LOITER, SUB_RTL, SUB_TAKEOFF

if TYPE_CHECKING:
    from sim.px4.offboard import OffboardSetpoints
    from sim.px4.params import Parameters
    from sim.vehicle import Quadrotor

__all__ = ["Navigator"]


class Navigator:
    """The hold point, the take-off and return altitudes, and the setpoint of the mode in force.

    Parameters
    ----------
    vehicle : Quadrotor
        What it sets the setpoints of.
    params : Parameters
        MIS_TAKEOFF_ALT and MPC_LAND_SPEED are read when used.
    offboard : OffboardSetpoints
        The offboard setpoint stream.
    """

    def __init__(self, vehicle: Quadrotor, params: Parameters, offboard: OffboardSetpoints) -> None:
        self._vehicle = vehicle
        self._params = params
        self._offboard = offboard
        self._effective_prev: tuple[int, int] | None = None  # the mode the hold point belongs to
        self._hold_enu: np.ndarray | None = None
        self._hold_yaw: float | None = None
        self._takeoff_z_enu: float | None = None
        self._rtl_z_enu: float | None = None

    def capture_hold(self) -> None:
        """Hold where the estimate is now."""
        est = self._vehicle.reported_state()
        self._hold_enu = np.array(est.position_m)
        self._hold_yaw = est.yaw_rad

    def set_takeoff_altitude(self, alt_above_home_m: float) -> None:
        """Where AUTO.TAKEOFF climbs to (home is the map origin, street level at the take-off point)."""
        est = self._vehicle.reported_state()
        self._takeoff_z_enu = max(float(alt_above_home_m), est.position_m[2])

    def takeoff_reached(self) -> bool:
        """In AUTO.TAKEOFF: the climb is within 0.1 m of the take-off altitude; then the hold point is at
        that altitude (not where the climb was when it counted as done) and belongs to AUTO.LOITER."""
        if self._takeoff_z_enu is None:
            return False
        if not self._vehicle.reported_state().position_m[2] >= self._takeoff_z_enu - 0.1:
            return False
        self._effective_prev = (AUTO, SUB_LOITER)
        if self._hold_enu is not None:
            self._hold_enu = np.array([self._hold_enu[0], self._hold_enu[1], self._takeoff_z_enu])
        return True

    def apply(self, mode: tuple[int, int], armed: bool) -> None:
        """Give the vehicle the setpoint of ``mode`` (disarmed: make sure its motors are off)."""
        v = self._vehicle
        if mode != self._effective_prev:
            self.capture_hold()
            if mode == (AUTO, SUB_RTL):
                self._rtl_z_enu = max(self._hold_enu[2], float(self._params["MIS_TAKEOFF_ALT"]))
            self._effective_prev = mode
        if not armed:
            if v.armed:
                v.set_armed(False)
            return
        hold = self._hold_enu if self._hold_enu is not None else np.array(v.reported_state().position_m)
        if mode == (OFFBOARD, 0):
            sp = self._offboard
            if not sp.have:
                v.set_setpoint(position_m=hold, yaw_rad=self._hold_yaw)
                return
            yaw = sp.yaw
            if yaw is None and sp.yaw_rate is not None:
                est = v.reported_state()
                yaw = est.yaw_rad + sp.yaw_rate * v.params.yaw_tau_s
            v.set_setpoint(position_m=sp.pos, velocity_m_s=sp.vel, yaw_rad=yaw, acceleration_m_s2=sp.acc)
        elif mode == (AUTO, SUB_TAKEOFF):
            z = self._takeoff_z_enu if self._takeoff_z_enu is not None else hold[2] + 2.5
            v.set_setpoint(position_m=(hold[0], hold[1], z), yaw_rad=self._hold_yaw)
        elif mode == (AUTO, SUB_LAND):
            self._descend(hold[0], hold[1])
        elif mode == (AUTO, SUB_RTL):
            est = np.array(v.reported_state().position_m)
            z = self._rtl_z_enu if self._rtl_z_enu is not None else est[2]
            if est[2] < z - 0.3 and math.hypot(est[0], est[1]) > 0.5:
                v.set_setpoint(position_m=(hold[0], hold[1], z), yaw_rad=self._hold_yaw)
            elif math.hypot(est[0], est[1]) > 0.3:
                v.set_setpoint(position_m=(0.0, 0.0, z), yaw_rad=self._hold_yaw)
            else:
                self._descend(0.0, 0.0)
        else:  # POSCTL/ALTCTL/MANUAL without sticks, AUTO.LOITER: hold where the mode began
            v.set_setpoint(position_m=hold, yaw_rad=self._hold_yaw)

    def _descend(self, x: float, y: float) -> None:
        """Down at MPC_LAND_SPEED over (x, y)."""
        speed = float(self._params["MPC_LAND_SPEED"])
        self._vehicle.set_setpoint(position_m=(x, y, np.nan), velocity_m_s=(np.nan, np.nan, -speed), yaw_rad=self._hold_yaw)
