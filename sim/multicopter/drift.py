"""Visual-odometry drift and the estimator's error built on it.

The vehicle's estimate is the true state plus a VO-like bias: a random walk in time and in distance
flown (stronger over featureless ground, none while standing still on the ground), and a heading
error that walks in time. An estimator fusing external-vision odometry adds an offset to the VIO's
pose (:meth:`EstimateError.set_offset`): the VIO's own error is ``bias − offset``.
"""

from __future__ import annotations

import math

import numpy as np

from sim.multicopter.params import VehicleParams

__all__ = ["EstimateError", "VioDrift", "vo_drift_step", "wrap_angle"]


def wrap_angle(angle_rad: float) -> float:
    """An angle wrapped to [−π, π) (rad)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def vo_drift_step(P: VehicleParams, bias: list[float], yaw_bias: float, h: float, featureless: bool, dist_m: float,
                  still: bool, noise: list[float]) -> tuple[list[float], float]:
    """One step of the visual odometry's drift: a random walk in time (stronger over featureless ground)
    and in distance flown (``dist_m`` this step); none while standing still. ``noise``: 4 standard normal
    draws. Returns the new (x, y, z) bias (m) and yaw bias (rad)."""
    s_t = 0.0 if still else P.drift_xy_featureless_m_per_sqrt_s if featureless else P.drift_xy_m_per_sqrt_s
    s_xy = math.sqrt(s_t * s_t * h + P.drift_xy_m_per_sqrt_m**2 * dist_m)
    s_z = 0.0 if still else P.drift_z_m_per_sqrt_s * math.sqrt(h)
    s_yaw = 0.0 if still else P.drift_yaw_rad_per_sqrt_s * math.sqrt(h)
    return [bias[0] + s_xy * noise[0], bias[1] + s_xy * noise[1], bias[2] + s_z * noise[2]], wrap_angle(yaw_bias + s_yaw * noise[3])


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


class EstimateError:
    """What the vehicle's estimate adds to its true state (``map`` ENU).

    ``bias``: the position estimate's error (m); ``offset``: the part of it an estimator's correction put
    there (the VIO's error is ``bias − offset``); ``yaw_bias``: the heading's error (rad); ``vel_noise``:
    the velocity estimate's error this step (m/s). The random draws come from the vehicle (one
    generator for the disturbance and the drift, so the sequence does not depend on the branch taken).
    """

    def __init__(self) -> None:
        self.bias: list[float] = [0.0, 0.0, 0.0]
        self.offset = np.zeros(3)
        self.yaw_bias = 0.0
        self.vel_noise: list[float] = [0.0, 0.0, 0.0]

    def step(self, P: VehicleParams, h: float, featureless: bool, dist_m: float, still: bool, noise: list[float]) -> None:
        """Drift for ``h`` s after ``dist_m`` m flown; ``noise``: 4 standard normal draws."""
        self.bias, self.yaw_bias = vo_drift_step(P, self.bias, self.yaw_bias, h, featureless, dist_m, still, noise)
        k = 0.5 * P.velocity_noise_m_s
        self.vel_noise = [k * noise[1], k * noise[2], k * noise[0]]

    def add(self, dxyz_m: np.ndarray) -> None:
        """Shift the estimate by ``dxyz_m`` (m)."""
        self.bias = (np.asarray(self.bias) + dxyz_m).tolist()

    def set_offset(self, offset_m: np.ndarray) -> None:
        """Make the estimate the VIO's pose plus ``offset_m`` (m)."""
        self.bias = (np.asarray(self.bias) + (offset_m - self.offset)).tolist()
        self.offset = offset_m.copy()

    def vio_bias(self) -> np.ndarray:
        """The VIO's own error (m): the bias without the estimator's offset."""
        return np.asarray(self.bias) - self.offset
