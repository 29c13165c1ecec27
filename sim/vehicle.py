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

from onboard.geometry import matrix_to_quat_wxyz, quat_wxyz_to_matrix, rot_z

__all__ = [
    "GRAVITY_M_S2",
    "Quadrotor",
    "ReportedState",
    "TrueState",
    "VehicleParams",
    "WindField",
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

    width_m: float = 0.2578
    height_m: float = 0.2178
    # position → velocity (MPC_XY_P, MPC_Z_P)
    pos_gain_xy: float = 0.95
    pos_gain_z: float = 1.0
    # velocity → acceleration (MPC_XY_VEL_P_ACC / _I_ACC / _D_ACC, MPC_Z_VEL_*)
    vel_gain_xy: float = 1.8
    vel_int_xy: float = 0.4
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
    # disturbance: Ornstein–Uhlenbeck acceleration (m/s²) with correlation time wind_tau_s
    wind_sigma_open_m_s2: float = 0.05
    wind_sigma_shaft_m_s2: float = 0.6
    wind_tau_s: float = 0.8
    # battery: 20 min at hover; 4S LiPo
    battery_hover_life_s: float = 1200.0
    battery_idle_power_ratio: float = 0.01
    battery_cells: int = 4
    battery_capacity_mah: float = 5000.0
    battery_sag_v_per_cell: float = 0.12
    # visual-odometry drift of the reported pose
    drift_xy_m_per_sqrt_s: float = 0.004
    drift_xy_featureless_m_per_sqrt_s: float = 0.03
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


def _wrap(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def _tup(v: np.ndarray) -> tuple:
    return tuple(float(x) for x in v)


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
        self._armed = False
        self._ground_z_m = 0.0 if position_m is not None else p0[2] - self._half_h
        self._on_ground = bool(p0[2] <= self._ground_z_m + self._half_h + 1e-9)
        # setpoint (ENU); NaN = axis not commanded
        self._sp_pos = np.full(3, np.nan)
        self._sp_vel = np.full(3, np.nan)
        self._sp_yaw: float | None = None
        self._hold_pos = p0.copy()
        # battery
        self._battery = 1.0
        self._power_ratio = 0.0
        self._consumed_mah = 0.0
        # VO drift
        self._bias = np.zeros(3)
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
    ) -> None:
        """Set the controller's setpoint in ``map`` (ENU), in the *estimated* frame (as PX4's).

        Each axis may be NaN (not commanded). An axis with a position follows it, with the velocity
        as feed-forward; an axis with only a velocity follows the velocity; an axis with neither
        holds the velocity at zero. ``yaw_rad`` None keeps the current heading.
        """
        self._sp_pos = self._vec_or_nan(position_m, "position_m")
        self._sp_vel = self._vec_or_nan(velocity_m_s, "velocity_m_s")
        if yaw_rad is not None and not math.isfinite(float(yaw_rad)):
            yaw_rad = None
        self._sp_yaw = None if yaw_rad is None else float(yaw_rad)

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

    def _control(self, h: float) -> tuple[np.ndarray, float]:
        """PX4-like cascade on the estimated state: returns (acceleration setpoint (3,), yaw setpoint)."""
        P = self.params
        p_est = self._estimated_position()
        v_est = self._v + self._vel_noise
        sp_pos, sp_vel = self._sp_pos, self._sp_vel
        no_axis = ~np.isfinite(sp_pos) & ~np.isfinite(sp_vel)
        kp = np.array([P.pos_gain_xy, P.pos_gain_xy, P.pos_gain_z])
        vel_sp = np.where(np.isfinite(sp_pos), kp * (np.nan_to_num(sp_pos) - p_est), 0.0)
        vel_sp = vel_sp + np.where(np.isfinite(sp_vel), np.nan_to_num(sp_vel), 0.0)
        vel_sp[no_axis] = 0.0
        # velocity limits: horizontal norm, vertical up/down
        hn = math.hypot(vel_sp[0], vel_sp[1])
        if hn > P.xy_vel_max_m_s:
            vel_sp[:2] *= P.xy_vel_max_m_s / hn
        vel_sp[2] = min(max(vel_sp[2], -P.z_vel_max_down_m_s), P.z_vel_max_up_m_s)
        err = vel_sp - v_est
        kv = np.array([P.vel_gain_xy, P.vel_gain_xy, P.vel_gain_z])
        ki = np.array([P.vel_int_xy, P.vel_int_xy, P.vel_int_z])
        acc_sp = kv * err + self._vel_int
        # limits: vertical, then horizontal by the acceleration limit and the tilt the thrust allows
        acc_sp[2] = min(max(acc_sp[2], -P.z_acc_max_down_m_s2), P.z_acc_max_up_m_s2)
        tilt_lim = (GRAVITY_M_S2 + acc_sp[2]) * math.tan(P.tilt_max_rad)
        hmax = max(0.0, min(P.xy_acc_max_m_s2, tilt_lim))
        an = math.hypot(acc_sp[0], acc_sp[1])
        saturated = an > hmax
        if saturated:
            acc_sp[:2] *= hmax / an
        # integrate with anti-windup (no integration while saturated or on the ground)
        if not saturated and not self._on_ground:
            self._vel_int = np.clip(self._vel_int + ki * err * h, -2.0, 2.0)
        yaw_sp = self._yaw if self._sp_yaw is None else self._sp_yaw - self._yaw_bias
        return acc_sp, yaw_sp

    def _substep(self, h: float, in_shaft: bool, featureless: bool) -> None:
        P = self.params
        rng = self._rng
        # disturbance (OU process), always drawn so the random sequence is independent of the branch
        sigma = P.wind_sigma_shaft_m_s2 if in_shaft else P.wind_sigma_open_m_s2
        alpha = math.exp(-h / P.wind_tau_s)
        noise = rng.standard_normal(7)
        self._dist = alpha * self._dist + sigma * math.sqrt(1 - alpha * alpha) * noise[:3] * np.array([1.0, 1.0, 0.5])

        if self._armed:
            acc_sp, yaw_sp = self._control(h)
        else:
            acc_sp, yaw_sp = np.array([0.0, 0.0, -GRAVITY_M_S2]), self._yaw
        # first-order attitude/thrust response
        beta = 1.0 - math.exp(-h / P.attitude_tau_s)
        self._a_ctrl = self._a_ctrl + beta * (acc_sp - self._a_ctrl)
        if not self._armed:
            self._a_ctrl[:] = (0.0, 0.0, -GRAVITY_M_S2)
        # yaw: first-order with a rate limit
        yaw_err = _wrap(yaw_sp - self._yaw)
        rate = max(-P.yaw_rate_max_rad_s, min(P.yaw_rate_max_rad_s, yaw_err / P.yaw_tau_s))
        if self._on_ground:
            rate = 0.0
        self._yaw = _wrap(self._yaw + rate * h)
        self._yaw_rate = rate

        a = self._a_ctrl.copy()
        if not self._on_ground:
            a += self._dist - P.drag_per_s * self._v
            if self._wind is not None:
                a += np.asarray(self._wind(self._p.copy(), self._t), dtype=float).reshape(3)
        # ground contact: stay on the ground unless the thrust lifts the vehicle off
        floor_center = self._ground_z_m + self._half_h
        dist_m = 0.0
        if self._on_ground and a[2] <= 0.05:
            a[:] = 0.0
            self._v[:] = 0.0
            self._p[2] = floor_center
        else:
            self._on_ground = False
            p_old = self._p.copy()
            self._v = self._v + a * h
            self._p = self._p + self._v * h
            if self._p[2] <= floor_center:
                self._p[2] = floor_center
                self._v[:] = 0.0
                self._on_ground = True
                self._vel_int[:] = 0.0
            dist_m = float(np.linalg.norm(self._p[:2] - p_old[:2]))
        self._drift(h, featureless, dist_m, noise[3:])
        self._a_total = a
        # battery: electric power ∝ thrust^1.5 (momentum theory), 1.0 at hover
        if self._armed:
            thrust = float(np.linalg.norm(self._a_ctrl + np.array([0.0, 0.0, GRAVITY_M_S2]))) / GRAVITY_M_S2
            self._power_ratio = max(0.05, thrust) ** 1.5 if not self._on_ground else 0.08
        else:
            self._power_ratio = P.battery_idle_power_ratio
        used = h * self._power_ratio / P.battery_hover_life_s
        self._battery = max(0.0, self._battery - used)
        self._consumed_mah += used * P.battery_capacity_mah
        self._t += h

    def _drift(self, h: float, featureless: bool, dist_m: float, noise: np.ndarray) -> None:
        P = self.params
        s_t = P.drift_xy_featureless_m_per_sqrt_s if featureless else P.drift_xy_m_per_sqrt_s
        if self._on_ground and not self._armed:
            s_t = 0.0  # standing still on the ground: VO does not drift
        s_xy = math.sqrt(s_t * s_t * h + P.drift_xy_m_per_sqrt_m**2 * dist_m)
        s_z = 0.0 if (self._on_ground and not self._armed) else P.drift_z_m_per_sqrt_s * math.sqrt(h)
        s_yaw = 0.0 if (self._on_ground and not self._armed) else P.drift_yaw_rad_per_sqrt_s * math.sqrt(h)
        self._bias = self._bias + np.array([s_xy * noise[0], s_xy * noise[1], s_z * noise[2]])
        self._yaw_bias = _wrap(self._yaw_bias + s_yaw * noise[3])
        self._vel_noise = P.velocity_noise_m_s * np.array([noise[1], noise[2], noise[0]]) * 0.5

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
            orientation_wxyz=_tup(matrix_to_quat_wxyz(R)),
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
            orientation_wxyz=_tup(matrix_to_quat_wxyz(R)),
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

    def push(self, delta_velocity_m_s) -> None:
        """Add an impulse to the true velocity (a gust, a test pushing the vehicle)."""
        dv = np.asarray(delta_velocity_m_s, dtype=float).reshape(3)
        self._cache.clear()
        self._v = self._v + dv
        if np.any(dv):
            self._on_ground = False
