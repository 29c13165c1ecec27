"""The bridge's settings and the small frozen records it reports.

:class:`BridgeSettings` (rates, timeouts, identity, which PX4 parameters to set on connect),
:data:`XY_GAIN_RANGES` and :data:`EKF2_VIO_PARAMS` (the parameters and their documented ranges),
:class:`XyGainsConfig` (a parameter group as found and left on connect), :class:`OffboardLossConfig`
and :class:`StatusText`.
"""

from __future__ import annotations

from dataclasses import dataclass

from sewerdrone.errors import SettingsError
from sewerdrone.settings import check_range
from onboard.trajectory import TrajectoryLimits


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
    "EKF2_EVP_NOISE": (0.02, False),
    "EKF2_EVV_NOISE": (0.05, False),
    "EKF2_EVA_NOISE": (0.05, False),
    # the fusion horizon: EKF2 fuses every source EKF2_DELAY_MAX behind now and predicts the rest from the
    # IMU; it is at least the largest EKF2_*_DELAY, of sources on or off (GPS 110 ms, airspeed 100 ms by
    # default). A vision-only EKF2 needs only the VIO's latency (bridge.ekf2_delay_max_ms). Against SIH a
    # 200 ms horizon let the estimate lag the (exact) odometry ~0.2 s and the hover wander 94 mm RMS;
    # 30 ms: 62 mm (docs/px4.md). PX4 sizes its buffers at start: give these at start (README).
    # EKF2_EV_DELAY and EKF2_DELAY_MAX come from BridgeSettings (ekf2_params).
    "EKF2_GPS_DELAY": (0.0, False),
    "EKF2_ASP_DELAY": (0.0, False),
    "EKF2_OF_DELAY": (0.0, False),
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
    external vision (:data:`EKF2_VIO_PARAMS`, with ``ekf2_ev_delay_ms`` for EKF2_EV_DELAY and
    ``ekf2_delay_max_ms`` for EKF2_DELAY_MAX) on connect; ``restore_params`` sets every other parameter
    the bridge changed (EKF2, COM_OBL_RC_ACT) back on close.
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
    # EKF2_EV_DELAY: the odometry's mean age when PX4 receives it (PX4 stamps it on arrival, see
    # answer_timesync). 20 ms is an estimate for the simulator's VIO against PX4 SITL (the HIL stream, the
    # simulator's poll, the forwarder; docs/px4.md), not a measurement; for a VIO on the drone's
    # computer, measure it (capture stamp against arrival) and set it
    ekf2_ev_delay_ms: float = 20.0
    # EKF2_DELAY_MAX, the fusion horizon: at least the VIO's capture→arrival latency and its jitter
    ekf2_delay_max_ms: float = 60.0
    # Answer PX4's TIMESYNC so it stamps each ODOMETRY at its capture time. Off by default: against PX4
    # v1.16 SITL its filter of our answers wandered (observed offsets −71…+31 ms from its estimate, the
    # estimate moving 1.1 s in a mission), odometry arrived stamped up to 70 ms in the future, EKF2's
    # vision fusion kept stopping and one take-off ran away on dead reckoning (docs/px4.md).
    answer_timesync: bool = False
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
        check_range("bridge.ekf2_delay_max_ms", self.ekf2_delay_max_ms, max(1.0, self.ekf2_ev_delay_ms), 1000.0)
        for name in ("set_loss_action_hold", "tune_xy_gains", "restore_xy_gains", "tune_ekf2", "restore_params",
                     "answer_timesync"):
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
        out["EKF2_DELAY_MAX"] = (float(self.ekf2_delay_max_ms), False)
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
