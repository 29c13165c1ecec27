"""The simulated quadrotor: PX4-like position control, simple rigid-body dynamics, battery and VO drift.

Everything is in ``map`` (ENU, z up, metres) and ``base_link`` (FLU); the MAVLink side converts to NED
(:mod:`sim.autopilot`). ``position_m`` is the centre of the body; the body touches the ground when its
bottom (``position_m.z - height_m / 2``) reaches the floor below it.

:class:`Quadrotor` integrates the rigid-body dynamics (a point mass with linear drag), the air
disturbance (an Ornstein–Uhlenbeck acceleration, stronger in a shaft, plus an optional
:data:`WindField`) and the ground contact; its parts are in :mod:`sim.multicopter`:

* the controller (:class:`~sim.multicopter.control.PositionController`) follows PX4's multicopter
  position controller in shape (``mc_pos_control``): a P loop on position gives a velocity setpoint
  (plus feed-forward), clamped to the velocity limits; a PID loop on velocity gives an acceleration
  setpoint, clamped to the acceleration and tilt limits. Attitude is not simulated as a separate loop:
  the realised acceleration follows the setpoint with a first-order lag (``attitude_tau_s``), the
  body's z axis is the thrust direction (:mod:`~sim.multicopter.attitude`), and yaw follows its
  setpoint with a first-order lag and a rate limit;
* the controller runs on the *estimated* state, as PX4 does (``estimate_delay_s`` ago, if that is set:
  an estimator's lag): the estimate is the true state plus a visual-odometry-like bias (:class:`~sim.multicopter.drift.EstimateError`: a random walk in time and in
  distance flown, stronger over featureless ground), so the true position differs from the commanded
  one by the bias;
* the battery (:class:`~sim.multicopter.battery.Battery`) drains with the thrust.

Deterministic for a given ``seed`` and sequence of calls.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque

import numpy as np

from sewerdrone.geometry import rot_z
from sim.multicopter.attitude import body_orientation, quat_wxyz
from sim.multicopter.battery import Battery
from sim.multicopter.control import PositionController
from sim.multicopter.drift import EstimateError, VioDrift, vo_drift_step, wrap_angle
from sim.multicopter.params import GRAVITY_M_S2, ReportedState, TrueState, VehicleParams, WindField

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


def _tup(v) -> tuple:
    if type(v) is np.ndarray and v.dtype == np.float64:  # the state's own arrays: no conversion
        return tuple(v.tolist())
    return tuple(np.asarray(v, dtype=float).tolist())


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
        self._wind = wind
        self._wind_accel = getattr(wind, "accel", None) if wind is not None else None
        self._dist_l = [0.0, 0.0, 0.0]  # the OU disturbance (m/s²)
        self._armed = False
        self._ground_z_m = 0.0 if position_m is not None else p0[2] - self._half_h
        self._on_ground = bool(p0[2] <= self._ground_z_m + self._half_h + 1e-9)
        self._ctl = PositionController(params.tilt_max_rad)
        self._battery = Battery()
        self._err = EstimateError()
        self._hist: deque = deque()  # (time, p, v, a) of past sub-steps, kept only with an estimate_delay_s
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
            self._ctl.reset_integrator()
            self._hist.clear()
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
        self._ctl.set_setpoint(position_m, velocity_m_s, yaw_rad, acceleration_m_s2)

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
        return self._p + self._err.bias

    def _substep(self, h: float, in_shaft: bool, featureless: bool) -> None:
        P = self.params
        err = self._err
        # state as plain floats for the step (see sim.multicopter.control)
        p = self._p.tolist()
        v = self._v.tolist()
        ac = self._a_ctrl.tolist()
        # disturbance (OU process), always drawn so the random sequence is independent of the branch
        sigma = P.wind_sigma_shaft_m_s2 if in_shaft else P.wind_sigma_open_m_s2
        alpha = math.exp(-h / P.wind_tau_s)
        noise = self._rng.standard_normal(7).tolist()
        kd = sigma * math.sqrt(1 - alpha * alpha)
        d = self._dist_l
        d = [alpha * d[0] + kd * noise[0], alpha * d[1] + kd * noise[1], alpha * d[2] + 0.5 * kd * noise[2]]
        self._dist_l = d
        r = P.wind_body_x_ratio
        if r != 1.0:  # the horizontal part along the body's axes, x's σ r times y's (mean square kept): to map
            gy = math.sqrt(2.0 / (1.0 + r * r))
            bx, by = r * gy * d[0], gy * d[1]
            c, s = math.cos(self._yaw), math.sin(self._yaw)
            d = [c * bx - s * by, s * bx + c * by, d[2]]

        if self._armed and P.estimate_delay_s > 0.0:  # the controller acts on the state of estimate_delay_s ago
            pd, vd, ad = self._delayed_state(P.estimate_delay_s, p, v)
            acc_sp = self._ctl.acceleration_setpoint(P, h, pd, vd, err.bias, err.vel_noise, ad, self._on_ground)
            yaw_sp = self._ctl.yaw_setpoint(self._yaw, err.yaw_bias)
        elif self._armed:
            acc_sp = self._ctl.acceleration_setpoint(P, h, p, v, err.bias, err.vel_noise, self._a_total.tolist(), self._on_ground)
            yaw_sp = self._ctl.yaw_setpoint(self._yaw, err.yaw_bias)
        else:
            acc_sp, yaw_sp = [0.0, 0.0, -GRAVITY_M_S2], self._yaw
        # first-order attitude/thrust response
        beta = 1.0 - math.exp(-h / P.attitude_tau_s)
        if self._armed:
            ac = [ac[i] + beta * (acc_sp[i] - ac[i]) for i in range(3)]
        else:
            ac = [0.0, 0.0, -GRAVITY_M_S2]
        # yaw: first-order with a rate limit
        yaw_err = wrap_angle(yaw_sp - self._yaw)
        rate = max(-P.yaw_rate_max_rad_s, min(P.yaw_rate_max_rad_s, yaw_err / P.yaw_tau_s))
        if self._on_ground:
            rate = 0.0
        self._yaw = wrap_angle(self._yaw + rate * h)
        self._yaw_rate = rate

        a = list(ac)
        if not self._on_ground:
            for i in range(3):
                a[i] += d[i] - P.drag_per_s * v[i]
            if self._wind_accel is not None:  # a field with a float entry point (sim.propwash.PropWash)
                w = self._wind_accel(p[0], p[1], p[2], self._t)
                a = [a[i] + w[i] for i in range(3)]
            elif self._wind is not None:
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
                self._ctl.reset_integrator()
            dist_m = math.hypot(p[0] - x0, p[1] - y0)
        # standing still on the ground: VO does not drift
        err.step(P, h, featureless, dist_m, self._on_ground and not self._armed, noise[3:])
        self._battery.drain(P, h, self._armed, self._on_ground, ac)
        self._t += h
        # back to arrays
        self._p = np.array(p)
        self._v = np.array(v)
        self._a_ctrl = np.array(ac)
        self._a_total = np.array(a)

    def _delayed_state(self, delay_s: float, p: list[float], v: list[float]) -> tuple[list[float], list[float], list[float]]:
        """The true position, velocity and acceleration of ``delay_s`` ago (linear between sub-steps; the
        oldest kept while the history is shorter), after recording the present ones."""
        hist = self._hist
        hist.append((self._t, p[:], v[:], self._a_total.tolist()))
        t_d = self._t - delay_s
        while len(hist) > 1 and hist[1][0] <= t_d:
            hist.popleft()
        t0, p0, v0, a0 = hist[0]
        if len(hist) == 1 or t_d <= t0:
            return p0, v0, a0
        t1, p1, v1, a1 = hist[1]
        w = (t_d - t0) / (t1 - t0)
        return ([x + w * (y - x) for x, y in zip(p0, p1)], [x + w * (y - x) for x, y in zip(v0, v1)],
                [x + w * (y - x) for x, y in zip(a0, a1)])

    # ----------------------------------------------------------------------------------- state

    def _orientation_matrix(self) -> np.ndarray:
        """Body FLU → map: z along the thrust direction, x towards the heading."""
        R = self._cache.get("R")
        if R is None:
            R = self._cache["R"] = body_orientation(self._a_ctrl, self._yaw, level=self._on_ground or not self._armed)
        return R  # type: ignore[return-value]

    @property
    def time_s(self) -> float:
        return self._t

    @property
    def on_ground(self) -> bool:
        return self._on_ground

    @property
    def battery_fraction(self) -> float:
        return self._battery.fraction

    def set_battery_fraction(self, fraction: float) -> None:
        """Set the state of charge (0–1): fault injection of a weak or aged pack."""
        self._battery.set_fraction(fraction)
        self._cache.clear()

    def battery_voltage_v(self) -> float:
        """Pack voltage (V): a LiPo open-circuit curve minus the sag under the present load."""
        return self._battery.voltage_v(self.params, self._armed)

    def battery_current_a(self) -> float:
        """Current (A): the hover current drains the capacity in ``battery_hover_life_s``."""
        return self._battery.current_a(self.params)

    def add_estimate_bias(self, dxyz_m) -> None:
        """Shift the autopilot's position estimate by ``dxyz_m`` (ENU, m): fault injection of drift."""
        self._err.add(self._finite3(dxyz_m, "dxyz_m"))
        self._cache.clear()

    @property
    def estimate_offset_m(self) -> tuple[float, float, float]:
        """The autopilot's estimate minus the VIO's pose (ENU, m): 0 unless a correction was fused."""
        return _tup(self._err.offset)

    def set_estimate_offset(self, offset_m) -> None:
        """Make the autopilot's estimate the VIO's pose plus ``offset_m`` (ENU, m): what an estimator
        fusing external-vision odometry does when that odometry carries a correction (or a reset)."""
        self._err.set_offset(self._finite3(offset_m, "offset_m"))
        self._cache.clear()

    @staticmethod
    def _finite3(value, name: str) -> np.ndarray:
        d = np.asarray(value, dtype=float).reshape(-1)
        if d.shape != (3,) or not np.all(np.isfinite(d)):
            raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
        return d

    def _estimate(self, bias) -> ReportedState:
        """The true state seen with the position error ``bias`` (m) and the estimator's heading error."""
        yaw_bias = self._err.yaw_bias
        # the heading and attitude are the same for the VIO's pose and the estimator's: once per state
        est = self._cache.get("est_attitude")
        if est is None or est[0] != yaw_bias:
            R = rot_z(yaw_bias) @ self._orientation_matrix()
            est = self._cache["est_attitude"] = (yaw_bias, quat_wxyz(R.tolist()), float(wrap_angle(self._yaw + yaw_bias)))
        b = bias.tolist() if type(bias) is np.ndarray else bias
        return ReportedState(
            position_m=tuple([p + d for p, d in zip(self._p.tolist(), b)]),  # the float sums NumPy's add makes
            velocity_m_s=tuple([v + n for v, n in zip(self._v.tolist(), self._err.vel_noise)]),
            orientation_wxyz=est[1],
            yaw_rad=est[2],
            bias_m=_tup(bias),
            yaw_bias_rad=float(yaw_bias),
        )

    def vio_state(self) -> ReportedState:
        """What the tracking camera's visual odometry reports: the true pose plus the VO drift (without the
        estimator's offset), heading with the yaw drift (``map`` ENU; the VIO's ``odom`` frame starts on it)."""
        cached = self._cache.get("vio")
        if cached is None:
            cached = self._cache["vio"] = self._estimate(self._err.vio_bias())
        return cached  # type: ignore[return-value]

    def reported_state(self) -> ReportedState:
        """The estimator's view: true position + VO bias, heading + yaw bias (``map`` ENU)."""
        cached = self._cache.get("reported")
        if cached is None:
            cached = self._cache["reported"] = self._estimate(self._err.bias)
        return cached  # type: ignore[return-value]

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
            orientation_wxyz=quat_wxyz(R.tolist()),
            yaw_rad=float(self._yaw),
            angular_velocity_rad_s=(0.0, 0.0, self._yaw_rate),
            on_ground=self._on_ground,
            armed=self._armed,
            battery_fraction=self._battery.fraction,
            battery_v=self.battery_voltage_v(),
            battery_current_a=self.battery_current_a(),
            battery_consumed_mah=self._battery.consumed_mah,
        )
        self._cache["true"] = out
        return out

    # ----------------------------------------------------------------------------------- test and fault hooks

    def place(self, position_m, *, velocity_m_s=(0.0, 0.0, 0.0)) -> None:
        """Move the true body (tests, scenario start); the estimate keeps its bias."""
        p = np.asarray(position_m, dtype=float).reshape(3)
        if not np.all(np.isfinite(p)):
            raise ValueError(f"position_m must be finite, got {p.tolist()}")
        self._cache.clear()
        self._hist.clear()  # a delayed estimate starts from the new place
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
        self._ctl.reset_integrator(2)

    def set_wind(self, wind: WindField | None) -> None:
        """Replace the extra acceleration field (``WindField``, m/s² ENU; None = none), e.g. the
        prop wash of :class:`sim.propwash.PropWash` in a confined shaft."""
        if wind is not None and not callable(wind):
            raise ValueError(f"wind must be a WindField (callable) or None, got {type(wind).__name__}")
        self._wind = wind
        self._wind_accel = getattr(wind, "accel", None) if wind is not None else None

    def push(self, delta_velocity_m_s) -> None:
        """Add an impulse to the true velocity (a gust, a test pushing the vehicle)."""
        dv = np.asarray(delta_velocity_m_s, dtype=float).reshape(3)
        self._cache.clear()
        self._v = self._v + dv
        if np.any(dv):
            self._on_ground = False
