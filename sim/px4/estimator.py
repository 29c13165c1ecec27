"""The PX4 stand-in's estimator: when its position is valid, and EKF2's external-vision fusion.

The estimate itself is the vehicle's (:meth:`sim.vehicle.Quadrotor.reported_state`: the truth plus the
visual odometry's drift, :mod:`sim.multicopter.drift`). This part says when the estimate counts as
valid (``estimator_init_s`` after boot: arming and modes other than MANUAL are refused before) and
fuses ODOMETRY as EKF2 does when ``EKF2_EV_CTRL`` asks for positions: the estimate follows the
vision's position (horizontal: bit 0, vertical: bit 1). A new ``reset_counter`` moves it at once;
otherwise it converges within ``_EV_TAU_S`` and a sample whose innovation exceeds ``_EV_GATE_SD``
standard deviations (the larger of EKF2_EVP_NOISE and the reported one, as EKF2 with EKF2_EV_NOISE_MD 0
and EKF2_EVP_GATE 5) is rejected: a late sample (a starved link) is not fused as now. Only
MAV_FRAME_LOCAL_NED poses are fused (``MAV_FRAME_LOCAL_FRD`` would need a heading alignment this
stand-in does not model).
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from sim.px4.clock import Clock
from sim.px4.conventions import ned_enu

if TYPE_CHECKING:
    from sim.px4.params import Parameters
    from sim.vehicle import Quadrotor

log = logging.getLogger(__name__)

__all__ = ["Estimator"]

#: How fast the estimate is pulled onto fused external-vision positions (s).
_EV_TAU_S = 0.2
_EV_GATE_SD = 5.0
#: External vision counts as lost after this long without ODOMETRY (PX4: EKF2's EV timeout).
_EV_TIMEOUT_S = 0.5


class Estimator:
    """Readiness and external-vision fusion of the vehicle's estimate.

    Parameters
    ----------
    vehicle : Quadrotor
        Whose estimate it corrects (:meth:`~sim.vehicle.Quadrotor.set_estimate_offset`).
    params : Parameters
        EKF2_EV_CTRL and EKF2_EVP_NOISE are read at each sample.
    clock : Clock
        The simulated clock.
    init_s : float
        Seconds after boot before the position estimate is valid.
    """

    def __init__(self, vehicle: Quadrotor, params: Parameters, clock: Clock, *, init_s: float) -> None:
        self._vehicle = vehicle
        self._params = params
        self._clock = clock
        self._init_s = init_s
        self._ev_last_s: float | None = None
        self._ev_reset: int | None = None
        self._ev_count = 0
        self._ev_rejected = 0
        self._frame_warned = False

    def valid(self) -> bool:
        """The position estimate is valid (``init_s`` after the first update)."""
        since = self._clock.since_boot_s()
        return since is not None and since >= self._init_s

    def on_odometry(self, msg: Any, ml: Any) -> None:
        """Fuse an ODOMETRY message (``ml``: pymavlink's ``mavlink`` module, for the frame ids)."""
        if int(msg.frame_id) != ml.MAV_FRAME_LOCAL_NED:
            if not self._frame_warned:
                self._frame_warned = True
                log.warning("ODOMETRY in frame %d not fused: only MAV_FRAME_LOCAL_NED (1)", msg.frame_id)
            return
        ctrl = int(self._params["EKF2_EV_CTRL"])
        if not ctrl & 3:
            return
        pos = ned_enu(np.array([msg.x, msg.y, msg.z], dtype=float))
        if not np.all(np.isfinite(pos)):
            return
        v = self._vehicle
        now = self._clock.now_s
        vio = np.asarray(v.vio_state().position_m, dtype=float)
        target = pos - vio  # what the vision says the estimate should add to the VIO's drifted pose
        cur = np.asarray(v.estimate_offset_m, dtype=float)
        axes = np.array([ctrl & 1, ctrl & 1, ctrl & 2], dtype=bool)
        reset = self._ev_reset is not None and int(msg.reset_counter) != self._ev_reset
        self._ev_reset = int(msg.reset_counter)
        dt = 0.0 if self._ev_last_s is None else max(0.0, now - self._ev_last_s)
        self._ev_last_s = now
        self._ev_count += 1
        if reset or self._ev_count == 1:
            new = np.where(axes, target, cur)
        else:
            var = float(msg.pose_covariance[0]) if math.isfinite(float(msg.pose_covariance[0])) else 0.0
            sd = max(float(self._params["EKF2_EVP_NOISE"]), math.sqrt(max(var, 0.0)))
            if float(np.linalg.norm(np.where(axes, target - cur, 0.0))) > _EV_GATE_SD * sd:
                self._ev_rejected += 1
                return
            # a sample after a gap counts as one sample, not as the whole gap (it may be late: a starved link)
            k = min(1.0, min(dt, 0.05) / _EV_TAU_S) if dt > 0 else 0.0
            new = np.where(axes, cur + k * (target - cur), cur)
        v.set_estimate_offset(new)

    def external_vision(self) -> dict[str, Any]:
        """What the estimator makes of the ODOMETRY stream: fused count, rejected, last reset counter, and
        whether it is current (within ``_EV_TIMEOUT_S``)."""
        fresh = self._ev_last_s is not None and self._clock.now_s - self._ev_last_s <= _EV_TIMEOUT_S
        return {"fused": self._ev_count, "rejected": self._ev_rejected, "reset_counter": self._ev_reset,
                "active": bool(fresh and int(self._params["EKF2_EV_CTRL"]) & 3)}
