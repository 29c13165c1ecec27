"""The simulated quadrotor's position controller: PX4's multicopter position control in shape.

``mc_pos_control``: a P loop on position gives a velocity setpoint (plus the setpoint's velocity as
feed-forward), clamped to the horizontal and vertical velocity limits; a PID loop on velocity gives an
acceleration setpoint (plus the setpoint's acceleration as feed-forward; the D term acts on the
estimator's acceleration, as PX4's ``PositionControl``: ``acc_sp = P·e_v + ∫ − D·a``), clamped to the
vertical acceleration limits, then horizontally to the acceleration limit and to the tilt the thrust
allows. The integrator has anti-windup (no integration while saturated or on the ground) and is
clamped to ±2 m/s².

It runs on the *estimated* state (as PX4 does): the caller passes the true state and the estimator's
error. Plain floats rather than numpy in the per-step path: three-element arrays cost more in call
overhead than in maths.
"""

from __future__ import annotations

import math

import numpy as np

from sim.multicopter.params import GRAVITY_M_S2, VehicleParams

__all__ = ["PositionController"]


def _vec_or_nan(value, name: str) -> list[float]:
    """A 3-vector setpoint as floats; None → all NaN (no axis commanded)."""
    if value is None:
        return [math.nan] * 3
    if type(value) is np.ndarray and value.dtype == np.float64 and value.shape == (3,):
        return value.tolist()  # what the conversion below gives for it (the autopilot's setpoint arrays)
    v = np.asarray(value, dtype=float).reshape(-1)
    if v.shape != (3,):
        raise ValueError(f"{name} must have 3 elements, got shape {v.shape}")
    return v.tolist()


class PositionController:
    """The cascade's setpoint and integrator; :meth:`acceleration_setpoint` is one control step.

    Parameters
    ----------
    tilt_max_rad : float
        The tilt limit (``MPC_TILTMAX_AIR``, rad); the gains are read from the ``VehicleParams``
        passed to each step, so that an in-flight gain change takes effect at once.
    """

    def __init__(self, tilt_max_rad: float) -> None:
        self._tan_tilt = math.tan(tilt_max_rad)
        # setpoint (ENU, estimated frame); NaN = axis not commanded
        self.sp_pos: list[float] = [math.nan] * 3
        self.sp_vel: list[float] = [math.nan] * 3
        self.sp_acc: list[float] = [0.0, 0.0, 0.0]
        self.sp_yaw: float | None = None
        self.vel_int: list[float] = [0.0, 0.0, 0.0]  # the velocity loop's integrator (m/s²)

    def set_setpoint(self, position_m=None, velocity_m_s=None, yaw_rad: float | None = None, acceleration_m_s2=None) -> None:
        """See :meth:`sim.vehicle.Quadrotor.set_setpoint`."""
        self.sp_pos = _vec_or_nan(position_m, "position_m")
        self.sp_vel = _vec_or_nan(velocity_m_s, "velocity_m_s")
        acc = _vec_or_nan(acceleration_m_s2, "acceleration_m_s2")
        self.sp_acc = [0.0 if c != c else float(c) for c in acc]
        if yaw_rad is not None and not math.isfinite(float(yaw_rad)):
            yaw_rad = None
        self.sp_yaw = None if yaw_rad is None else float(yaw_rad)

    def reset_integrator(self, axes: int = 3) -> None:
        """Zero the integrator of the first ``axes`` axes (3: all, 2: horizontal)."""
        self.vel_int = [0.0] * axes + self.vel_int[axes:]

    def acceleration_setpoint(self, P: VehicleParams, h: float, p: list[float], v: list[float], bias: list[float],
                              vel_noise: list[float], a_meas: list[float], on_ground: bool) -> list[float]:
        """One step of the cascade (``h`` s) on the estimate ``p + bias``, ``v + vel_noise`` (ENU lists);
        ``a_meas``: the estimator's acceleration. Returns the acceleration setpoint (m/s², ENU, without
        gravity) and integrates the velocity error."""
        kp = (P.pos_gain_xy, P.pos_gain_xy, P.pos_gain_z)
        vel_sp = [0.0, 0.0, 0.0]
        for i in range(3):
            sp, sv = self.sp_pos[i], self.sp_vel[i]
            if sp == sp:  # not NaN
                vel_sp[i] += kp[i] * (sp - (p[i] + bias[i]))
            if sv == sv:
                vel_sp[i] += sv
        # velocity limits: horizontal norm, vertical up/down
        hn = math.hypot(vel_sp[0], vel_sp[1])
        if hn > P.xy_vel_max_m_s:
            k = P.xy_vel_max_m_s / hn
            vel_sp[0] *= k
            vel_sp[1] *= k
        vel_sp[2] = min(max(vel_sp[2], -P.z_vel_max_down_m_s), P.z_vel_max_up_m_s)
        err = [vel_sp[i] - (v[i] + vel_noise[i]) for i in range(3)]
        kv = (P.vel_gain_xy, P.vel_gain_xy, P.vel_gain_z)
        ki = (P.vel_int_xy, P.vel_int_xy, P.vel_int_z)
        vi = self.vel_int
        acc = [kv[i] * err[i] + vi[i] + self.sp_acc[i] for i in range(3)]
        kd = P.vel_deriv_xy
        if kd > 0.0:  # PX4: − MPC_XY_VEL_D_ACC × the estimator's acceleration
            acc[0] -= kd * a_meas[0]
            acc[1] -= kd * a_meas[1]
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
        if not saturated and not on_ground:
            self.vel_int = [min(2.0, max(-2.0, vi[i] + ki[i] * err[i] * h)) for i in range(3)]
        return acc

    def yaw_setpoint(self, yaw_rad: float, yaw_bias_rad: float) -> float:
        """The true heading to turn to: the setpoint (estimated frame) less the estimator's yaw error;
        without a yaw setpoint, the present heading."""
        return yaw_rad if self.sp_yaw is None else self.sp_yaw - yaw_bias_rad
