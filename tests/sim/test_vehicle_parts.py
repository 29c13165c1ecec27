"""The parts of the simulated quadrotor (sim.multicopter) on their own: controller limits, battery, drift."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.multicopter.attitude import body_orientation, quat_wxyz
from sim.multicopter.battery import Battery
from sim.multicopter.control import PositionController
from sim.multicopter.drift import EstimateError
from sim.multicopter.params import GRAVITY_M_S2, VehicleParams

P = VehicleParams()
ZERO = [0.0, 0.0, 0.0]


def step(ctl: PositionController, p=ZERO, v=ZERO, *, bias=ZERO, on_ground=False, h=0.01) -> list[float]:
    return ctl.acceleration_setpoint(P, h, list(p), list(v), list(bias), ZERO, ZERO, on_ground)


def test_small_position_error_gives_the_cascade_of_the_two_p_gains():
    ctl = PositionController(P.tilt_max_rad)
    ctl.set_setpoint(position_m=(0.1, -0.05, 1.2))
    acc = step(ctl, p=(0.0, 0.0, 1.0))
    assert acc[0] == pytest.approx(P.vel_gain_xy * P.pos_gain_xy * 0.1)
    assert acc[1] == pytest.approx(P.vel_gain_xy * P.pos_gain_xy * -0.05)
    assert acc[2] == pytest.approx(P.vel_gain_z * P.pos_gain_z * 0.2)


def test_the_controller_works_on_the_estimate_not_the_truth():
    ctl = PositionController(P.tilt_max_rad)
    ctl.set_setpoint(position_m=(1.0, 0.0, 1.0))
    # true x 0.9 with an estimate error of +0.1: the estimate is on the setpoint, nothing to correct
    acc = step(ctl, p=(0.9, 0.0, 1.0), bias=(0.1, 0.0, 0.0))
    assert acc[0] == pytest.approx(0.0, abs=1e-12)


def test_far_setpoint_is_limited_in_velocity_and_in_acceleration_and_does_not_wind_up():
    ctl = PositionController(P.tilt_max_rad)
    ctl.set_setpoint(position_m=(50.0, 50.0, 1.0))
    acc = step(ctl, p=(0.0, 0.0, 1.0))
    # the velocity setpoint is clamped to xy_vel_max, its P term then to the acceleration limit
    assert math.hypot(acc[0], acc[1]) == pytest.approx(min(P.xy_acc_max_m_s2, P.vel_gain_xy * P.xy_vel_max_m_s))
    assert acc[0] == pytest.approx(acc[1])
    ctl.set_setpoint(position_m=(50.0, 50.0, 1.0))
    ctl.vel_int = [0.0, 0.0, 0.0]
    for _ in range(100):
        acc = step(ctl, p=(0.0, 0.0, 1.0))
    assert math.hypot(acc[0], acc[1]) <= P.xy_acc_max_m_s2 + 1e-9
    assert all(abs(c) <= 2.0 for c in ctl.vel_int)


def test_tilt_limit_caps_the_horizontal_acceleration_when_descending_hard():
    ctl = PositionController(math.radians(10.0))
    ctl.set_setpoint(position_m=(50.0, 0.0, -50.0))
    acc = step(ctl, p=(0.0, 0.0, 1.0))
    assert acc[2] == pytest.approx(-P.z_acc_max_down_m_s2)
    assert abs(acc[0]) == pytest.approx((GRAVITY_M_S2 + acc[2]) * math.tan(math.radians(10.0)))


def test_integrator_holds_on_the_ground_and_resets_by_axis():
    ctl = PositionController(P.tilt_max_rad)
    ctl.set_setpoint(position_m=(0.2, 0.2, 0.2))
    step(ctl, on_ground=True)
    assert ctl.vel_int == [0.0, 0.0, 0.0]
    step(ctl)
    assert all(c > 0 for c in ctl.vel_int)
    ctl.reset_integrator(2)
    assert ctl.vel_int[:2] == [0.0, 0.0] and ctl.vel_int[2] > 0


def test_setpoint_axes_nan_and_bad_shapes():
    ctl = PositionController(P.tilt_max_rad)
    ctl.set_setpoint(velocity_m_s=(0.5, math.nan, 0.0), acceleration_m_s2=(math.nan, 1.0, math.nan), yaw_rad=math.inf)
    assert all(c != c for c in ctl.sp_pos)
    assert ctl.sp_acc == [0.0, 1.0, 0.0] and ctl.sp_yaw is None
    assert ctl.yaw_setpoint(0.7, 0.1) == 0.7, "no yaw setpoint: keep the heading"
    ctl.set_setpoint(yaw_rad=1.0)
    assert ctl.yaw_setpoint(0.7, 0.1) == pytest.approx(0.9), "the setpoint is in the estimated frame"
    with pytest.raises(ValueError, match="position_m"):
        ctl.set_setpoint(position_m=(1.0, 2.0))


def test_battery_lasts_its_hover_life_at_hover_and_sags_under_load():
    b = Battery()
    assert b.voltage_v(P, armed=False) == pytest.approx(4.2 * P.battery_cells)
    n = 1000
    for _ in range(n):
        b.drain(P, P.battery_hover_life_s / n, True, False, [0.0, 0.0, 0.0])
    assert b.power_ratio == pytest.approx(1.0)
    assert b.fraction == pytest.approx(0.0, abs=1e-9)
    assert b.consumed_mah == pytest.approx(P.battery_capacity_mah)
    assert b.current_a(P) == pytest.approx(P.battery_capacity_mah / 1000.0 / (P.battery_hover_life_s / 3600.0))
    assert b.voltage_v(P, armed=True) == pytest.approx(P.battery_cells * (3.3 - P.battery_sag_v_per_cell))
    with pytest.raises(ValueError, match="fraction"):
        b.set_fraction(1.5)


def test_estimate_error_does_not_drift_standing_still_and_keeps_the_offset_apart():
    e = EstimateError()
    rng = np.random.default_rng(0)
    for _ in range(100):
        e.step(P, 0.01, False, 0.0, True, rng.standard_normal(4).tolist())
    assert e.bias == [0.0, 0.0, 0.0] and e.yaw_bias == 0.0
    for _ in range(100):
        e.step(P, 0.01, True, 0.01, False, rng.standard_normal(4).tolist())
    drifted = np.array(e.bias)
    assert np.linalg.norm(drifted) > 0
    e.set_offset(np.array([0.5, 0.0, 0.0]))
    assert np.allclose(e.bias, drifted + [0.5, 0.0, 0.0])
    assert np.allclose(e.vio_bias(), drifted), "the VIO's own error is the drift without the correction"


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.5, math.pi - 1e-3])
def test_attitude_points_the_body_z_along_the_thrust_and_level_on_the_ground(yaw):
    acc = np.array([2.0, -1.0, 0.5])
    R = body_orientation(acc, yaw, level=False)
    thrust = acc + [0.0, 0.0, GRAVITY_M_S2]
    assert np.allclose(R[:, 2], thrust / np.linalg.norm(thrust))
    assert np.allclose(R.T @ R, np.eye(3))
    heading = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    assert R[:, 1] @ heading == pytest.approx(0.0, abs=1e-12), "the heading lies in the body's x-z plane"
    assert R[:, 0] @ heading > 0
    level = body_orientation(acc, yaw, level=True)
    assert np.allclose(level[:, 2], [0.0, 0.0, 1.0])
    w, x, y, z = quat_wxyz(level.tolist())
    assert w >= 0 and 2 * math.atan2(z, w) == pytest.approx(yaw, abs=1e-9)
