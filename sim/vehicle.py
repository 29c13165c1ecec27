"""The simulated quadrotor: PX4-like position control, simple rigid-body dynamics, battery and VO drift.

Everything is in ``map`` (ENU, z up, metres) and ``base_link`` (FLU); the MAVLink side converts to NED
(:mod:`sim.autopilot`). ``position_m`` is the centre of the body; the body touches the ground when its
bottom (``position_m.z - height_m / 2``) reaches the floor below it.

The controller follows PX4's multicopter position controller in shape (``mc_pos_control``): a P loop
on position gives a velocity setpoint (plus feed-forward), clamped to the velocity limits; a PID loop on
velocity gives an acceleration setpoint, clamped to the acceleration and tilt limits. Attitude is not
simulated as a separate loop: the realised acceleration follows the setpoint with a first-order lag
(``attitude_tau_s``), the body's z axis is the thrust direction, and yaw follows its setpoint with a
first-order lag and a rate limit.

The controller runs on the *estimated* state, as PX4 does: the estimate is the true state plus a
visual-odometry-like bias (a random walk in time and in distance flown, stronger over featureless
ground), so the true position differs from the commanded one by the bias.

Deterministic for a given ``seed`` and sequence of calls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from sewerdrone.airframe import AIRFRAME
from sewerdrone.geometry import rot_z

__all__ = [
    "GRAVITY_M_S2",
    "Quadrotor",
    "ReportedState",
    "TrueState",
    "VehicleParams",
    "VioDrift",
    "WindField",
    "vo_drift_step",
]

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


def vo_drift_step(P: VehicleParams, bias: list[float], yaw_bias: float, h: float, featureless: bool, dist_m: float,
                  still: bool, noise: list[float]) -> tuple[list[float], float]:
    """One step of the visual odometry's drift: a random walk in time (stronger over featureless ground)
    and in distance flown (``dist_m`` this step); none while standing still. ``noise``: 4 standard normal
    draws. Returns the new (x, y, z) bias (m) and yaw bias (rad)."""
    s_t = 0.0 if still else P.drift_xy_featureless_m_per_sqrt_s if featureless else P.drift_xy_m_per_sqrt_s
    s_xy = math.sqrt(s_t * s_t * h + P.drift_xy_m_per_sqrt_m**2 * dist_m)
    s_z = 0.0 if still else P.drift_z_m_per_sqrt_s * math.sqrt(h)
    s_yaw = 0.0 if still else P.drift_yaw_rad_per_sqrt_s * math.sqrt(h)
    return [bias[0] + s_xy * noise[0], bias[1] + s_xy * noise[1], bias[2] + s_z * noise[2]], _wrap(yaw_bias + s_yaw * noise[3])


class VioDrift:
    """The VO drift model on its own, for a vehicle simulated elsewhere (PX4's SIH): feed it the true
    position each step; :attr:`bias_m` / :attr:`yaw_bias_rad` are what the VIO adds to the truth."""

    def __init__(self, params: VehicleParams = VehicleParams(), *, seed: int = 0) -> None:
        self.params = params
        self._rng = np.random.default_rng(seed)
        self.bias_m = [0.0, 0.0, 0.0]
        self.yaw_bias_rad = 0.0
        self._last: np.ndarray | None = None

    def step(self, position_m, dt_s: float, *, featureless: bool = False, still: bool = False) -> None:
        p = np.asarray(position_m, dtype=float).reshape(3)
        dist = 0.0 if self._last is None else float(np.linalg.norm(p - self._last))
        self._last = p.copy()
        if dt_s > 0:
            self.bias_m, self.yaw_bias_rad = vo_drift_step(self.params, self.bias_m, self.yaw_bias_rad, float(dt_s), featureless,
                                                           dist, still, self._rng.standard_normal(4).tolist())


def _wrap(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def _tup(v: np.ndarray) -> tuple:
    return tuple(np.asarray(v, dtype=float).tolist())


def _quat_wxyz(R) -> tuple[float, float, float, float]:
    """Unit quaternion (w ≥ 0) of a rotation matrix given as nested sequences (Shepperd's method);
    plain floats (the per-step hot path)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    tr = r00 + r11 + r22
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = math.sqrt(1.0 + r00 - r11 - r22) * 2
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = math.sqrt(1.0 + r11 - r00 - r22) * 2
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = math.sqrt(1.0 + r22 - r00 - r11) * 2
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    n = math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    sign = -1.0 if q[0] < 0 else 1.0
    return (sign * q[0] / n, sign * q[1] / n, sign * q[2] / n, sign * q[3] / n)


class Quadrotor:
    """A point-mass quadrotor with a PX4-like cascaded position controller.

    Parameters
    ----------
    params : VehicleParams
        Physical and controller parameters.
    seed : int
        Seed of the disturbance and drift random generators.
    position_m : (3,) float, optional
        Initial true position (ENU). Default: on the ground at the origin.
    yaw_rad : float
        Initial heading (counter-clockwise from +x).
    wind : WindField, optional
        Extra acceleration field (m/s², ENU) added to the random disturbance.

    Notes
    -----
    Commands: :meth:`set_armed`, :meth:`set_setpoint`. Advance with :meth:`step`. Read
    :attr:`true_state` (ground truth) and :meth:`reported_state` (what the autopilot reports).
    """

    def __init__(
        self,
        params: VehicleParams = VehicleParams(),
        *,
        seed: int = 0,
        position_m: tuple[float, float, float] | None = None,
        yaw_rad: float = 0.0,
        wind: WindField | None = None,
    ) -> None:
        if not isinstance(params, VehicleParams):
            raise ValueError(f"params must be VehicleParams, got {type(params).__name__}")
        self.params = params
        self._rng = np.random.default_rng(seed)
        self._half_h = params.height_m / 2.0
        p0 = np.array([0.0, 0.0, self._half_h]) if position_m is None else np.asarray(position_m, dtype=float).reshape(3)
        if not np.all(np.isfinite(p0)):
            raise ValueError(f"position_m must be finite, got {p0.tolist()}")
        self._t = 0.0
        self._p = p0.copy()
        self._v = np.zeros(3)
        self._a_ctrl = np.zeros(3)  # realised control acceleration (without gravity)
        self._a_total = np.zeros(3)
        self._yaw = float(yaw_rad)
        self._yaw_rate = 0.0
        self._vel_int = np.zeros(3)
        self._wind = wind
        self._dist = np.zeros(3)
        self._dist_l = [0.0, 0.0, 0.0]
        self._tan_tilt = math.tan(params.tilt_max_rad)
        self._armed = False
        self._ground_z_m = 0.0 if position_m is not None else p0[2] - self._half_h
        self._on_ground = bool(p0[2] <= self._ground_z_m + self._half_h + 1e-9)
        # setpoint (ENU); NaN = axis not commanded
        self._sp_pos = np.full(3, np.nan)
        self._sp_vel = np.full(3, np.nan)
        self._sp_acc_l = [0.0, 0.0, 0.0]
        self._sp_yaw: float | None = None
        self._hold_pos = p0.copy()
        # battery
        self._battery = 1.0
        self._power_ratio = 0.0
        self._consumed_mah = 0.0
        # VO drift: ``_bias`` is the estimate's error; the VIO's own error is ``_bias − _est_offset`` (the
        # offset is what the autopilot's estimator adds to the VIO: a correction sent in ODOMETRY)
        self._bias = np.zeros(3)
        self._est_offset = np.zeros(3)
        self._yaw_bias = 0.0
        self._vel_noise = np.zeros(3)
        self._cache: dict[str, object] = {}

    # ----------------------------------------------------------------------------------- commands

    @property
    def armed(self) -> bool:
        return self._armed

    def set_armed(self, armed: bool) -> None:
        """Spin the motors up (armed) or cut them (disarmed: no thrust, the vehicle falls)."""
        armed = bool(armed)
        self._cache.clear()
        if armed and not self._armed:
            self._vel_int[:] = 0.0
            self._hold_pos = self._estimated_position()
        self._armed = armed

    def set_setpoint(
        self,
        position_m: tuple[float, float, float] | np.ndarray | None = None,
        velocity_m_s: tuple[float, float, float] | np.ndarray | None = None,
        yaw_rad: float | None = None,
        acceleration_m_s2: tuple[float, float, float] | np.ndarray | None = None,
    ) -> None:
        """Set the controller's setpoint in ``map`` (ENU), in the *estimated* frame (as PX4's).

        Each axis may be NaN (not commanded). An axis with a position follows it, with the velocity
        as feed-forward; an axis with only a velocity follows the velocity; an axis with neither
        holds the velocity at zero. ``acceleration_m_s2`` is added to the velocity loop's output
        (PX4's acceleration feed-forward), NaN axes none. ``yaw_rad`` None keeps the current heading.
        """
        self._sp_pos = self._vec_or_nan(position_m, "position_m")
        self._sp_vel = self._vec_or_nan(velocity_m_s, "velocity_m_s")
        acc = self._vec_or_nan(acceleration_m_s2, "acceleration_m_s2")
        self._sp_acc_l = [0.0 if c != c else float(c) for c in acc.tolist()]
        if yaw_rad is not None and not math.isfinite(float(yaw_rad)):
            yaw_rad = None
        self._sp_yaw = None if yaw_rad is None else float(yaw_rad)

    def set_xy_gains(
        self,
        *,
        pos_p: float | None = None,
        vel_p: float | None = None,
        vel_i: float | None = None,
        vel_d: float | None = None,
    ) -> None:
        """Change the horizontal controller gains in flight (PX4's ``MPC_XY_P``, ``MPC_XY_VEL_P_ACC``,
        ``MPC_XY_VEL_I_ACC``, ``MPC_XY_VEL_D_ACC``); None keeps a gain. The integrator is kept, as PX4
        keeps it across a parameter update."""
        import dataclasses

        changes = {}
        for field_name, v in (("pos_gain_xy", pos_p), ("vel_gain_xy", vel_p), ("vel_int_xy", vel_i), ("vel_deriv_xy", vel_d)):
            if v is None:
                continue
            v = float(v)
            if not math.isfinite(v) or v < 0:
                raise ValueError(f"{field_name} must be finite and ≥ 0, got {v}")
            changes[field_name] = v
        if changes:
            self.params = dataclasses.replace(self.params, **changes)

    def hold(self, yaw_rad: float | None = None) -> None:
        """Hold the current estimated position (PX4's hold / position mode without sticks)."""
        self.set_setpoint(position_m=self._estimated_position(), yaw_rad=yaw_rad)

    @staticmethod
    def _vec_or_nan(value, name: str) -> np.ndarray:
        if value is None:
            return np.full(3, np.nan)
        v = np.asarray(value, dtype=float).reshape(-1)
        if v.shape != (3,):
            raise ValueError(f"{name} must have 3 elements, got shape {v.shape}")
        return v.copy()

    # ----------------------------------------------------------------------------------- dynamics

    def step(
        self,
        dt_s: float,
        *,
        in_shaft: bool = False,
        featureless: bool = False,
        ground_z_m: float | None = None,
    ) -> None:
        """Advance the simulation by ``dt_s`` seconds (split into sub-steps of ``max_substep_s``).

        Parameters
        ----------
        dt_s : float
            Time step in seconds, > 0.
        in_shaft : bool
            The body is inside a shaft: stronger air disturbance.
        featureless : bool
            The tracking camera sees little texture: the VO drift grows faster.
        ground_z_m : float, optional
            Height (``map`` z) of the floor below the vehicle; default: the last one given (0 at start).
        """
        dt_s = float(dt_s)
        if not math.isfinite(dt_s) or dt_s <= 0:
            raise ValueError(f"dt_s must be a positive finite number, got {dt_s}")
        if ground_z_m is not None and math.isfinite(float(ground_z_m)):
            self._ground_z_m = float(ground_z_m)
        n = max(1, int(math.ceil(dt_s / self.params.max_substep_s - 1e-9)))
        h = dt_s / n
        self._cache.clear()
        for _ in range(n):
            self._substep(h, bool(in_shaft), bool(featureless))

    def _estimated_position(self) -> np.ndarray:
        return self._p + self._bias

    def _control(self, h: float, p: list[float], v: list[float]) -> tuple[list[float], float]:
        """PX4-like cascade on the estimated state (``p``, ``v`` lists): (acceleration setpoint, yaw setpoint).

        Plain floats rather than numpy: three-element arrays cost more in call overhead than in maths.
        """
        P = self.params
        b = self._bias_l
        vn = self._vel_noise_l
        kp = (P.pos_gain_xy, P.pos_gain_xy, P.pos_gain_z)
        vel_sp = [0.0, 0.0, 0.0]
        for i in range(3):
            sp, sv = self._sp_pos_l[i], self._sp_vel_l[i]
            if sp == sp:  # not NaN
                vel_sp[i] += kp[i] * (sp - (p[i] + b[i]))
            if sv == sv:
                vel_sp[i] += sv
        # velocity limits: horizontal norm, vertical up/down
        hn = math.hypot(vel_sp[0], vel_sp[1])
        if hn > P.xy_vel_max_m_s:
            k = P.xy_vel_max_m_s / hn
            vel_sp[0] *= k
            vel_sp[1] *= k
        vel_sp[2] = min(max(vel_sp[2], -P.z_vel_max_down_m_s), P.z_vel_max_up_m_s)
        err = [vel_sp[i] - (v[i] + vn[i]) for i in range(3)]
        kv = (P.vel_gain_xy, P.vel_gain_xy, P.vel_gain_z)
        ki = (P.vel_int_xy, P.vel_int_xy, P.vel_int_z)
        vi = self._vel_int_l
        acc = [kv[i] * err[i] + vi[i] + self._sp_acc_l[i] for i in range(3)]
        kd = P.vel_deriv_xy
        if kd > 0.0:  # PX4: − MPC_XY_VEL_D_ACC × the estimator's acceleration
            acc[0] -= kd * self._a_meas_l[0]
            acc[1] -= kd * self._a_meas_l[1]
        # limits: vertical, then horizontal by the acceleration limit and the tilt the thrust allows
        acc[2] = min(max(acc[2], -P.z_acc_max_down_m_s2), P.z_acc_max_up_m_s2)
        tilt_lim = (GRAVITY_M_S2 + acc[2]) * self._tan_tilt
        hmax = max(0.0, min(P.xy_acc_max_m_s2, tilt_lim))
        an = math.hypot(acc[0], acc[1])
        saturated = an > hmax
        if saturated:
            k = hmax / an
            acc[0] *= k
            acc[1] *= k
        # integrate with anti-windup (no integration while saturated or on the ground)
        if not saturated and not self._on_ground:
            self._vel_int_l = [min(2.0, max(-2.0, vi[i] + ki[i] * err[i] * h)) for i in range(3)]
        yaw_sp = self._yaw if self._sp_yaw is None else self._sp_yaw - self._yaw_bias
        return acc, yaw_sp

    def _substep(self, h: float, in_shaft: bool, featureless: bool) -> None:
        P = self.params
        # state as plain floats for the step (see _control)
        p = self._p.tolist()
        v = self._v.tolist()
        ac = self._a_ctrl.tolist()
        self._bias_l = self._bias.tolist()
        self._vel_noise_l = self._vel_noise.tolist()
        self._vel_int_l = self._vel_int.tolist()
        self._sp_pos_l = self._sp_pos.tolist()
        self._sp_vel_l = self._sp_vel.tolist()
        self._a_meas_l = self._a_total.tolist()
        # disturbance (OU process), always drawn so the random sequence is independent of the branch
        sigma = P.wind_sigma_shaft_m_s2 if in_shaft else P.wind_sigma_open_m_s2
        alpha = math.exp(-h / P.wind_tau_s)
        noise = self._rng.standard_normal(7).tolist()
        kd = sigma * math.sqrt(1 - alpha * alpha)
        d = self._dist_l
        d = [alpha * d[0] + kd * noise[0], alpha * d[1] + kd * noise[1], alpha * d[2] + 0.5 * kd * noise[2]]
        self._dist_l = d

        if self._armed:
            acc_sp, yaw_sp = self._control(h, p, v)
        else:
            acc_sp, yaw_sp = [0.0, 0.0, -GRAVITY_M_S2], self._yaw
        # first-order attitude/thrust response
        beta = 1.0 - math.exp(-h / P.attitude_tau_s)
        if self._armed:
            ac = [ac[i] + beta * (acc_sp[i] - ac[i]) for i in range(3)]
        else:
            ac = [0.0, 0.0, -GRAVITY_M_S2]
        # yaw: first-order with a rate limit
        yaw_err = _wrap(yaw_sp - self._yaw)
        rate = max(-P.yaw_rate_max_rad_s, min(P.yaw_rate_max_rad_s, yaw_err / P.yaw_tau_s))
        if self._on_ground:
            rate = 0.0
        self._yaw = _wrap(self._yaw + rate * h)
        self._yaw_rate = rate

        a = list(ac)
        if not self._on_ground:
            for i in range(3):
                a[i] += d[i] - P.drag_per_s * v[i]
            if self._wind is not None:
                w = np.asarray(self._wind(np.array(p), self._t), dtype=float).reshape(3).tolist()
                a = [a[i] + w[i] for i in range(3)]
        # ground contact: stay on the ground unless the thrust lifts the vehicle off
        floor_center = self._ground_z_m + self._half_h
        dist_m = 0.0
        if self._on_ground and a[2] <= 0.05:
            a = [0.0, 0.0, 0.0]
            v = [0.0, 0.0, 0.0]
            p[2] = floor_center
        else:
            self._on_ground = False
            x0, y0 = p[0], p[1]
            v = [v[i] + a[i] * h for i in range(3)]
            p = [p[i] + v[i] * h for i in range(3)]
            if p[2] <= floor_center:
                p[2] = floor_center
                v = [0.0, 0.0, 0.0]
                self._on_ground = True
                self._vel_int_l = [0.0, 0.0, 0.0]
            dist_m = math.hypot(p[0] - x0, p[1] - y0)
        self._drift(h, featureless, dist_m, noise[3:])
        # battery: electric power ∝ thrust^1.5 (momentum theory), 1.0 at hover
        if self._armed:
            thrust = math.sqrt(ac[0] ** 2 + ac[1] ** 2 + (ac[2] + GRAVITY_M_S2) ** 2) / GRAVITY_M_S2
            self._power_ratio = max(0.05, thrust) ** 1.5 if not self._on_ground else 0.08
        else:
            self._power_ratio = P.battery_idle_power_ratio
        used = h * self._power_ratio / P.battery_hover_life_s
        self._battery = max(0.0, self._battery - used)
        self._consumed_mah += used * P.battery_capacity_mah
        self._t += h
        # back to arrays
        self._p = np.array(p)
        self._v = np.array(v)
        self._a_ctrl = np.array(ac)
        self._a_total = np.array(a)
        self._bias = np.array(self._bias_l)
        self._vel_noise = np.array(self._vel_noise_l)
        self._vel_int = np.array(self._vel_int_l)
        self._dist = np.array(d)

    def _drift(self, h: float, featureless: bool, dist_m: float, noise: list[float]) -> None:
        still = self._on_ground and not self._armed  # standing still on the ground: VO does not drift
        self._bias_l, self._yaw_bias = vo_drift_step(self.params, self._bias_l, self._yaw_bias, h, featureless, dist_m, still, noise)
        k = 0.5 * self.params.velocity_noise_m_s
        self._vel_noise_l = [k * noise[1], k * noise[2], k * noise[0]]

    # ----------------------------------------------------------------------------------- state

    def _orientation_matrix(self) -> np.ndarray:
        """Body FLU → map: z along the thrust direction, x towards the heading."""
        R = self._cache.get("R")
        if R is None:
            R = self._cache["R"] = self._orientation_matrix_uncached()
        return R  # type: ignore[return-value]

    def _orientation_matrix_uncached(self) -> np.ndarray:
        if self._on_ground or not self._armed:
            return rot_z(self._yaw)
        f = self._a_ctrl + np.array([0.0, 0.0, GRAVITY_M_S2])
        n = float(np.linalg.norm(f))
        if n < 1e-6 or f[2] <= 0:
            return rot_z(self._yaw)
        zx, zy, zz = (float(c) / n for c in f)
        cx, cy = math.cos(self._yaw), math.sin(self._yaw)
        # y_b = z_b × x_c (x_c = heading in the horizontal plane), x_b = y_b × z_b
        yx, yy, yz = -zz * cy, zz * cx, zx * cy - zy * cx
        ny = math.sqrt(yx * yx + yy * yy + yz * yz)
        yx, yy, yz = yx / ny, yy / ny, yz / ny
        xx, xy, xz = yy * zz - yz * zy, yz * zx - yx * zz, yx * zy - yy * zx
        return np.array([[xx, yx, zx], [xy, yy, zy], [xz, yz, zz]])

    @property
    def time_s(self) -> float:
        return self._t

    @property
    def on_ground(self) -> bool:
        return self._on_ground

    @property
    def battery_fraction(self) -> float:
        return self._battery

    def set_battery_fraction(self, fraction: float) -> None:
        """Set the state of charge (0–1): fault injection of a weak or aged pack."""
        f = float(fraction)
        if not 0.0 <= f <= 1.0:
            raise ValueError(f"fraction must be within [0, 1], got {fraction}")
        self._battery = f
        self._cache.clear()

    def add_estimate_bias(self, dxyz_m) -> None:
        """Shift the autopilot's position estimate by ``dxyz_m`` (ENU, m): fault injection of drift."""
        d = np.asarray(dxyz_m, dtype=float).reshape(-1)
        if d.shape != (3,) or not np.all(np.isfinite(d)):
            raise ValueError(f"dxyz_m must be 3 finite numbers, got {dxyz_m!r}")
        self._bias = self._bias + d
        self._cache.clear()

    @property
    def estimate_offset_m(self) -> tuple[float, float, float]:
        """The autopilot's estimate minus the VIO's pose (ENU, m): 0 unless a correction was fused."""
        return _tup(self._est_offset)

    def set_estimate_offset(self, offset_m) -> None:
        """Make the autopilot's estimate the VIO's pose plus ``offset_m`` (ENU, m): what an estimator
        fusing external-vision odometry does when that odometry carries a correction (or a reset)."""
        d = np.asarray(offset_m, dtype=float).reshape(-1)
        if d.shape != (3,) or not np.all(np.isfinite(d)):
            raise ValueError(f"offset_m must be 3 finite numbers, got {offset_m!r}")
        self._bias = self._bias + (d - self._est_offset)
        self._est_offset = d.copy()
        self._cache.clear()

    def vio_state(self) -> ReportedState:
        """What the tracking camera's visual odometry reports: the true pose plus the VO drift (without the
        estimator's offset), heading with the yaw drift (``map`` ENU; the VIO's ``odom`` frame starts on it)."""
        cached = self._cache.get("vio")
        if cached is not None:
            return cached  # type: ignore[return-value]
        R = rot_z(self._yaw_bias) @ self._orientation_matrix()
        bias = self._bias - self._est_offset
        out = ReportedState(
            position_m=_tup(self._p + bias),
            velocity_m_s=_tup(self._v + self._vel_noise),
            orientation_wxyz=_quat_wxyz(R.tolist()),
            yaw_rad=float(_wrap(self._yaw + self._yaw_bias)),
            bias_m=_tup(bias),
            yaw_bias_rad=float(self._yaw_bias),
        )
        self._cache["vio"] = out
        return out

    def battery_voltage_v(self) -> float:
        """Pack voltage (V): a LiPo open-circuit curve minus the sag under the present load."""
        P = self.params
        soc = self._battery
        ocv = 3.3 + 0.45 * soc + 0.45 * soc**3  # 4.2 V full, 3.3 V empty per cell
        sag = P.battery_sag_v_per_cell * self._power_ratio if self._armed else 0.0
        return P.battery_cells * (ocv - sag)

    def battery_current_a(self) -> float:
        """Current (A): the hover current drains the capacity in ``battery_hover_life_s``."""
        P = self.params
        hover_a = P.battery_capacity_mah / 1000.0 / (P.battery_hover_life_s / 3600.0)
        return hover_a * self._power_ratio

    @property
    def true_state(self) -> TrueState:
        """Ground truth (``map`` ENU, body FLU)."""
        cached = self._cache.get("true")
        if cached is not None:
            return cached  # type: ignore[return-value]
        R = self._orientation_matrix()
        out = TrueState(
            time_s=self._t,
            position_m=_tup(self._p),
            velocity_m_s=_tup(self._v),
            acceleration_m_s2=_tup(self._a_total),
            orientation_wxyz=_quat_wxyz(R.tolist()),
            yaw_rad=float(self._yaw),
            angular_velocity_rad_s=(0.0, 0.0, self._yaw_rate),
            on_ground=self._on_ground,
            armed=self._armed,
            battery_fraction=self._battery,
            battery_v=self.battery_voltage_v(),
            battery_current_a=self.battery_current_a(),
            battery_consumed_mah=self._consumed_mah,
        )
        self._cache["true"] = out
        return out

    def reported_state(self) -> ReportedState:
        """The estimator's view: true position + VO bias, heading + yaw bias (``map`` ENU)."""
        cached = self._cache.get("reported")
        if cached is not None:
            return cached  # type: ignore[return-value]
        R = rot_z(self._yaw_bias) @ self._orientation_matrix()
        out = ReportedState(
            position_m=_tup(self._estimated_position()),
            velocity_m_s=_tup(self._v + self._vel_noise),
            orientation_wxyz=_quat_wxyz(R.tolist()),
            yaw_rad=float(_wrap(self._yaw + self._yaw_bias)),
            bias_m=_tup(self._bias),
            yaw_bias_rad=float(self._yaw_bias),
        )
        self._cache["reported"] = out
        return out

    def place(self, position_m, *, velocity_m_s=(0.0, 0.0, 0.0)) -> None:
        """Move the true body (tests, scenario start); the estimate keeps its bias."""
        p = np.asarray(position_m, dtype=float).reshape(3)
        if not np.all(np.isfinite(p)):
            raise ValueError(f"position_m must be finite, got {p.tolist()}")
        self._cache.clear()
        self._p = p.copy()
        self._v = np.asarray(velocity_m_s, dtype=float).reshape(3).copy()
        self._on_ground = self._p[2] <= self._ground_z_m + self._half_h + 1e-9 and not np.any(self._v)

    def collide(self, xy_m) -> None:
        """An inelastic side impact: put the body back at ``xy_m`` (the last free spot) and stop its
        horizontal motion; the controller's integrator is reset as after a bump."""
        xy = np.asarray(xy_m, dtype=float).reshape(-1)
        if xy.shape != (2,) or not np.all(np.isfinite(xy)):
            raise ValueError(f"xy_m must be 2 finite numbers, got {xy_m!r}")
        self._cache.clear()
        self._p[:2] = xy
        self._v[:2] = 0.0
        self._vel_int[:2] = 0.0

    def set_wind(self, wind: WindField | None) -> None:
        """Replace the extra acceleration field (``WindField``, m/s² ENU; None = none), e.g. the
        prop wash of :class:`sim.propwash.PropWash` in a confined shaft."""
        if wind is not None and not callable(wind):
            raise ValueError(f"wind must be a WindField (callable) or None, got {type(wind).__name__}")
        self._wind = wind

    def push(self, delta_velocity_m_s) -> None:
        """Add an impulse to the true velocity (a gust, a test pushing the vehicle)."""
        dv = np.asarray(delta_velocity_m_s, dtype=float).reshape(3)
        self._cache.clear()
        self._v = self._v + dv
        if np.any(dv):
            self._on_ground = False
