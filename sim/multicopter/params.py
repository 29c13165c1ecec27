"""Parameters of the simulated quadrotor and the states it reports.

Everything is in ``map`` (ENU, z up, metres) and ``base_link`` (FLU). Controller gains and limits are
named after PX4's ``MPC_*`` parameters where one exists.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from sewerdrone.airframe import AIRFRAME

__all__ = ["GRAVITY_M_S2", "ReportedState", "TrueState", "VehicleParams", "WindField"]

GRAVITY_M_S2 = 9.80665

#: ``wind(position_m (3,), time_s) -> acceleration (3,)`` in m/s², ENU, added to the dynamics.
WindField = Callable[[np.ndarray, float], np.ndarray]


@dataclass(frozen=True)
class VehicleParams:
    """Physical and controller parameters of the simulated quadrotor.

    Controller gains and limits are named after PX4's ``MPC_*`` parameters where one exists; the
    limits are those of a small indoor inspection drone, lower than PX4's outdoor defaults.
    """

    width_m: float = AIRFRAME.width_m  # the airframe's (sewerdrone.airframe): one definition
    height_m: float = AIRFRAME.height_m
    # position → velocity (MPC_XY_P, MPC_Z_P)
    pos_gain_xy: float = 0.95
    pos_gain_z: float = 1.0
    # velocity → acceleration (MPC_XY_VEL_P_ACC / _I_ACC / _D_ACC, MPC_Z_VEL_*); the D term acts on the
    # estimator's acceleration as in PX4's PositionControl (acc_sp = P·e_v + ∫ − D·a). The xy gains can be
    # changed in flight (Quadrotor.set_xy_gains: the autopilot's PARAM_SET of the MPC_XY_* parameters).
    vel_gain_xy: float = 1.8
    vel_int_xy: float = 0.4
    vel_deriv_xy: float = 0.2
    vel_gain_z: float = 4.0
    vel_int_z: float = 2.0
    # limits (MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP/_DN, MPC_ACC_HOR_MAX, MPC_ACC_UP_MAX/_DOWN_MAX, MPC_TILTMAX_AIR)
    xy_vel_max_m_s: float = 1.5
    z_vel_max_up_m_s: float = 1.0
    z_vel_max_down_m_s: float = 0.8
    xy_acc_max_m_s2: float = 3.0
    z_acc_max_up_m_s2: float = 4.0
    z_acc_max_down_m_s2: float = 3.0
    tilt_max_rad: float = math.radians(35.0)
    # attitude response
    attitude_tau_s: float = 0.08
    # the autopilot's estimate lag (s): its controller acts on the state of this long ago (PX4's EKF2 on
    # SIH's noisy IMU lags the truth by ~0.15 s, docs/px4.md); 0 (our default) acts on the present state
    estimate_delay_s: float = 0.0
    yaw_tau_s: float = 0.25
    yaw_rate_max_rad_s: float = math.radians(60.0)
    # linear aerodynamic drag (1/s)
    drag_per_s: float = 0.15
    # disturbance: Ornstein–Uhlenbeck acceleration (m/s²) with correlation time wind_tau_s.
    # In the shaft: 0.1 m/s² (σ) by default, the level the descent was tuned and evaluated at. With
    # PX4's default (soft) position gains the hovering vehicle wanders ~45 mm RMS at 0.15 m/s² and
    # ~330 mm at 0.6 m/s², more than a 600 mm shaft with a ladder leaves; the Monte Carlo takes the
    # level as a parameter (evaluation/descent_montecarlo.py --wind) to show that sensitivity. The onboard
    # bridge sets stiffer gains on connect (MPC_XY_P 1.8, MPC_XY_VEL_P_ACC 4, _I_ACC 2: ~20 mm at 0.15).
    wind_sigma_open_m_s2: float = 0.05
    wind_sigma_shaft_m_s2: float = 0.1
    wind_tau_s: float = 0.8
    # the horizontal disturbance's σ along the body's x axis over that along its y axis, their mean
    # square kept at σ² (SIH's IMU noise moves the vehicle mostly along one body axis); 1 (our default):
    # isotropic, in the map's axes
    wind_body_x_ratio: float = 1.0
    # battery: 20 min at hover; 4S LiPo
    battery_hover_life_s: float = 1200.0
    battery_idle_power_ratio: float = 0.01
    battery_cells: int = 4
    battery_capacity_mah: float = 5000.0
    battery_sag_v_per_cell: float = 0.12
    # visual-odometry drift of the reported pose
    drift_xy_m_per_sqrt_s: float = 0.004
    drift_xy_featureless_m_per_sqrt_s: float = 0.02
    drift_xy_m_per_sqrt_m: float = 0.01
    drift_z_m_per_sqrt_s: float = 0.002
    drift_yaw_rad_per_sqrt_s: float = 0.0015
    velocity_noise_m_s: float = 0.01
    # integration
    max_substep_s: float = 0.01

    def without_drift(self) -> "VehicleParams":
        """The same vehicle with an exact estimate: no visual-odometry drift of any kind."""
        return dataclasses.replace(self, drift_xy_m_per_sqrt_s=0.0, drift_xy_featureless_m_per_sqrt_s=0.0,
                                   drift_xy_m_per_sqrt_m=0.0, drift_z_m_per_sqrt_s=0.0, drift_yaw_rad_per_sqrt_s=0.0)

    def __post_init__(self) -> None:
        for f in self.__dataclass_fields__:
            v = getattr(self, f)
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                if not math.isfinite(v) or v < 0:
                    raise ValueError(f"VehicleParams.{f} must be finite and ≥ 0, got {v}")
        for f in ("width_m", "height_m", "attitude_tau_s", "yaw_tau_s", "max_substep_s", "battery_hover_life_s"):
            if getattr(self, f) <= 0:
                raise ValueError(f"VehicleParams.{f} must be > 0, got {getattr(self, f)}")
        if not 0 < self.tilt_max_rad < math.pi / 2:
            raise ValueError(f"VehicleParams.tilt_max_rad must be within (0, π/2), got {self.tilt_max_rad}")


@dataclass(frozen=True)
class TrueState:
    """The simulator's ground truth of the vehicle (``map`` ENU, ``base_link`` FLU)."""

    time_s: float
    position_m: tuple[float, float, float]
    velocity_m_s: tuple[float, float, float]
    acceleration_m_s2: tuple[float, float, float]
    orientation_wxyz: tuple[float, float, float, float]
    yaw_rad: float
    angular_velocity_rad_s: tuple[float, float, float]
    on_ground: bool
    armed: bool
    battery_fraction: float
    battery_v: float
    battery_current_a: float
    battery_consumed_mah: float


@dataclass(frozen=True)
class ReportedState:
    """What the vehicle's own estimator reports: true state plus the VO bias (``map`` ENU)."""

    position_m: tuple[float, float, float]
    velocity_m_s: tuple[float, float, float]
    orientation_wxyz: tuple[float, float, float, float]
    yaw_rad: float
    bias_m: tuple[float, float, float]
    yaw_bias_rad: float
