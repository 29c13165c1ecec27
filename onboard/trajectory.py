"""A jerk-limited point-to-point trajectory for the setpoint stream (position, velocity, acceleration).

PX4's position controller follows a setpoint best when the setpoint is a trajectory it can fly: with
velocity and acceleration feed-forward that never ask for more than its limits (``MPC_ACC_HOR``,
``MPC_JERK_AUTO``), it tracks with little lag instead of chasing a jumping point. :func:`jerk_limited_step`
moves a state (p, v, a) one time step towards a goal: the wanted velocity points at the goal with the
speed from which the vehicle can still stop within the distance left (``d = v²/(2 a) + v a / j``, the
stopping distance with the acceleration ramped at the jerk limit), the acceleration moves towards what
reaches that velocity, limited in size by ``a_max`` and in change by ``j_max``. Near the goal (closer
than ``snap_m`` and slower than ``snap_m_s``) the state lands on the goal at rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TrajectoryLimits:
    """Limits of the trajectory (m/s, m/s², m/s³). PX4 v1.16's multicopter defaults are MPC_ACC_HOR 3,
    MPC_JERK_AUTO 4; the inspection drone flies gentler."""

    a_max_m_s2: float = 1.0
    j_max_m_s3: float = 3.0
    snap_m: float = 0.005
    snap_m_s: float = 0.02

    def __post_init__(self) -> None:
        for name in ("a_max_m_s2", "j_max_m_s3", "snap_m", "snap_m_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")


@dataclass(frozen=True)
class TrajectoryState:
    """Position (m), velocity (m/s) and acceleration (m/s²) of the trajectory, in any fixed frame."""

    p: tuple[float, float, float]
    v: tuple[float, float, float] = (0.0, 0.0, 0.0)
    a: tuple[float, float, float] = (0.0, 0.0, 0.0)


def stopping_speed(distance_m: float, a_max: float, j_max: float) -> float:
    """The highest speed (m/s) from which the vehicle stops within ``distance_m`` with the acceleration
    ``a_max`` reached at the jerk limit ``j_max``: the positive root of ``d = v²/(2a) + v a/j``."""
    d = max(0.0, float(distance_m))
    k = a_max / j_max
    return -a_max * k + math.sqrt((a_max * k) ** 2 + 2.0 * a_max * d)


def jerk_limited_step(state: TrajectoryState, goal: np.ndarray, dt_s: float, v_max_m_s: float,
                      limits: TrajectoryLimits = TrajectoryLimits()) -> TrajectoryState:
    """One step of ``dt_s`` seconds towards ``goal`` (3,) at most ``v_max_m_s``."""
    if not (math.isfinite(dt_s) and dt_s >= 0):
        raise ValueError(f"dt_s must be a finite number ≥ 0, got {dt_s!r}")
    g = np.asarray(goal, dtype=float).reshape(3)
    p = np.asarray(state.p, dtype=float)
    v = np.asarray(state.v, dtype=float)
    a = np.asarray(state.a, dtype=float)
    if dt_s == 0:
        return state
    to = g - p
    dist = float(np.linalg.norm(to))
    if dist <= limits.snap_m and float(np.linalg.norm(v)) <= limits.snap_m_s:
        return TrajectoryState(tuple(map(float, g)))
    a_max, j_max = limits.a_max_m_s2, limits.j_max_m_s3
    speed = min(float(v_max_m_s), stopping_speed(dist, a_max, j_max))
    v_want = to / dist * speed if dist > 1e-9 else np.zeros(3)
    # the acceleration that reaches v_want within about the time the jerk limit needs to build it
    tau = max(dt_s, a_max / j_max)
    a_want = (v_want - v) / tau
    n = float(np.linalg.norm(a_want))
    if n > a_max:
        a_want *= a_max / n
    da = a_want - a
    n = float(np.linalg.norm(da))
    if n > j_max * dt_s:
        da *= j_max * dt_s / n
    a_new = a + da
    v_new = v + a_new * dt_s
    p_new = p + v * dt_s + 0.5 * a_new * dt_s * dt_s
    return TrajectoryState(tuple(map(float, p_new)), tuple(map(float, v_new)), tuple(map(float, a_new)))
