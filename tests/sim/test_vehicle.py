"""The simulated quadrotor: controller convergence within limits, ground contact, battery, drift."""

from __future__ import annotations

import dataclasses

import math

import numpy as np
import pytest

from sewerdrone.geometry import quat_wxyz_to_matrix
from sim.vehicle import Quadrotor, VehicleParams

DT = 0.01


def fly(q: Quadrotor, seconds: float, **kw) -> list:
    states = []
    for _ in range(int(round(seconds / DT))):
        q.step(DT, **kw)
        states.append(q.true_state)
    return states


@pytest.mark.parametrize("goal", [(0.0, 0.0, 2.0), (3.0, -1.0, 2.5), (-2.0, 2.0, 1.0)])
def test_position_setpoint_converges_within_velocity_and_acceleration_limits(goal):
    q = Quadrotor(seed=3)
    P = q.params
    q.set_armed(True)
    q.set_setpoint(position_m=goal, yaw_rad=1.0)
    states = fly(q, 15.0)
    est = np.array(q.reported_state().position_m)
    assert np.allclose(est, goal, atol=0.05), "the controller holds the *estimated* position on the setpoint"
    assert np.linalg.norm(np.array(states[-1].position_m) - goal) < 0.25, "the true one is off by the drift only"
    v = np.array([s.velocity_m_s for s in states])
    assert np.max(np.hypot(v[:, 0], v[:, 1])) <= P.xy_vel_max_m_s * 1.1
    assert np.max(v[:, 2]) <= P.z_vel_max_up_m_s * 1.1
    assert np.min(v[:, 2]) >= -P.z_vel_max_down_m_s * 1.1
    a = np.array([s.acceleration_m_s2 for s in states])
    assert np.max(np.hypot(a[:, 0], a[:, 1])) <= P.xy_acc_max_m_s2 + 0.5  # + disturbance and drag
    assert abs(states[-1].yaw_rad - 1.0) < 0.05


def test_tilt_follows_acceleration():
    q = Quadrotor(seed=0, position_m=(0, 0, 2.0))
    q.set_armed(True)
    q.set_setpoint(position_m=(0, 0, 2.0))
    fly(q, 1.0)
    q.set_setpoint(position_m=(10.0, 0.0, 2.0), yaw_rad=0.0)
    fly(q, 0.4)
    R = quat_wxyz_to_matrix(q.true_state.orientation_wxyz)
    z_body = R[:, 2]
    assert z_body[0] > 0.1, "accelerating towards +x tilts the thrust axis towards +x"
    assert R[2, 0] < -0.1, "and the nose down"
    tilt = math.acos(min(1.0, z_body[2]))
    assert tilt <= q.params.tilt_max_rad + 1e-6


def test_velocity_setpoint_and_ground_contact():
    q = Quadrotor(seed=1)
    assert q.on_ground and math.isclose(q.true_state.position_m[2], q.params.height_m / 2)
    # disarmed: stays on the ground whatever the setpoint
    q.set_setpoint(position_m=(0, 0, 3.0))
    fly(q, 1.0)
    assert q.on_ground
    q.set_armed(True)
    q.set_setpoint(velocity_m_s=(0.5, 0.0, 0.5))
    fly(q, 4.0)
    s = q.true_state
    assert not s.on_ground
    assert abs(s.velocity_m_s[0] - 0.5) < 0.05 and abs(s.velocity_m_s[2] - 0.5) < 0.05
    # descend onto a floor 1 m below street level (inside a shaft)
    q.set_setpoint(velocity_m_s=(0.0, 0.0, -0.8))
    fly(q, 8.0, ground_z_m=-1.0, in_shaft=True)
    assert q.on_ground
    assert math.isclose(q.true_state.position_m[2], -1.0 + q.params.height_m / 2)
    # disarmed in the air: it falls
    q.set_setpoint(position_m=(0, 0, 2.0))
    fly(q, 4.0, ground_z_m=0.0)
    assert not q.on_ground
    q.set_armed(False)
    fly(q, 2.0, ground_z_m=0.0)
    assert q.on_ground


def test_battery_lasts_about_20_minutes_at_hover():
    q = Quadrotor(seed=0, position_m=(0, 0, 2.0))
    q.set_armed(True)
    q.set_setpoint(position_m=(0, 0, 2.0))
    v_full = q.battery_voltage_v()
    fly(q, 30.0)
    used = 1.0 - q.battery_fraction
    assert 30 / 1200 * 0.9 < used < 30 / 1200 * 1.15
    assert q.battery_voltage_v() < v_full
    assert 14.0 < q.battery_voltage_v() < 16.9
    assert q.true_state.battery_consumed_mah > 0
    # disarmed, the drain is tiny
    q2 = Quadrotor(seed=0)
    fly(q2, 30.0)
    assert 1.0 - q2.battery_fraction < used / 20


def test_drift_grows_and_is_worse_over_featureless_ground():
    def drift(featureless: bool, seed: int) -> tuple[float, float]:
        q = Quadrotor(seed=seed, position_m=(0, 0, 2.0))
        q.set_armed(True)
        q.set_setpoint(position_m=(0, 0, 2.0))
        fly(q, 2.5, featureless=featureless)
        early = float(np.linalg.norm(q.reported_state().bias_m[:2]))
        fly(q, 7.5, featureless=featureless)
        rs, ts = q.reported_state(), q.true_state
        assert np.allclose(np.array(rs.position_m) - ts.position_m, rs.bias_m), "reported = true + bias"
        return early, float(np.linalg.norm(rs.bias_m[:2]))

    normal = np.array([drift(False, s) for s in range(8)])
    featureless = np.array([drift(True, s) for s in range(8)])
    assert np.mean(featureless[:, 1]) > 3 * np.mean(normal[:, 1])
    assert np.mean(normal[:, 1]) > 0.001
    # a random walk: its spread grows with time (×2 expected from 2.5 s to 10 s)
    assert np.mean(featureless[:, 1] ** 2) > 2 * np.mean(featureless[:, 0] ** 2)


def test_deterministic_for_a_seed_and_different_across_seeds():
    def run(seed):
        q = Quadrotor(seed=seed)
        q.set_armed(True)
        q.set_setpoint(position_m=(1.0, 1.0, 2.0))
        fly(q, 5.0, in_shaft=True)
        return q.true_state.position_m, q.reported_state().position_m

    assert run(7) == run(7)
    assert run(7) != run(8)


def test_shaft_disturbance_moves_the_vehicle_more():
    def spread(in_shaft: bool) -> float:
        # the mechanism, at a shaft gust level well above the open air's
        params = dataclasses.replace(VehicleParams(), wind_sigma_open_m_s2=0.05, wind_sigma_shaft_m_s2=0.6)
        q = Quadrotor(params, seed=2, position_m=(0, 0, 2.0))
        q.set_armed(True)
        q.set_setpoint(position_m=(0, 0, 2.0))
        fly(q, 2.0)
        xs = [np.array(s.position_m[:2]) - q.reported_state().bias_m[:2] for s in fly(q, 20.0, in_shaft=in_shaft)]
        return float(np.std(np.array(xs)))

    assert spread(True) > 2 * spread(False)


def test_wind_field_is_applied():
    q = Quadrotor(seed=0, position_m=(0, 0, 2.0), wind=lambda p, t: np.array([1.0, 0.0, 0.0]))
    q.set_armed(True)
    q.set_setpoint(position_m=(0, 0, 2.0))
    states = fly(q, 3.0)
    assert max(s.position_m[0] for s in states) > 0.05  # pushed before the integrator catches up
    fly(q, 15.0)
    assert abs(q.reported_state().position_m[0]) < 0.05  # and brought back


def test_bad_input_is_rejected_with_the_argument_named():
    with pytest.raises(ValueError, match="dt_s"):
        Quadrotor().step(0.0)
    with pytest.raises(ValueError, match="position_m"):
        Quadrotor().set_setpoint(position_m=(1.0, 2.0))
    with pytest.raises(ValueError, match="tilt_max_rad"):
        VehicleParams(tilt_max_rad=2.0)
    with pytest.raises(ValueError, match="height_m"):
        VehicleParams(height_m=0.0)


def test_fault_injection_hooks():
    q = Quadrotor(seed=1, position_m=(0, 0, 2.0))
    q.set_battery_fraction(0.2)
    assert q.battery_fraction == pytest.approx(0.2)
    before = np.array(q.reported_state().position_m)
    q.add_estimate_bias((0.3, -0.1, 0.0))
    np.testing.assert_allclose(np.array(q.reported_state().position_m) - before, [0.3, -0.1, 0.0], atol=1e-9)
    np.testing.assert_allclose(q.true_state.position_m, (0, 0, 2.0))  # the truth does not move
    with pytest.raises(ValueError, match="fraction"):
        q.set_battery_fraction(1.5)
    with pytest.raises(ValueError, match="dxyz_m"):
        q.add_estimate_bias((1.0, float("nan"), 0.0))


def _hover_wander_m(q: Quadrotor, seconds: float = 60.0) -> float:
    q.set_armed(True)
    q.set_setpoint(position_m=(0, 0, 2.0))
    fly(q, 2.0, in_shaft=True)
    xy = np.array([s.position_m[:2] for s in fly(q, seconds, in_shaft=True)])
    return float(np.sqrt(np.mean(np.sum(xy**2, axis=1))))


def test_stiffer_xy_gains_hold_position_closer_in_the_shafts_gusts():
    still = dict(drift_xy_m_per_sqrt_s=0.0, drift_xy_featureless_m_per_sqrt_s=0.0, drift_xy_m_per_sqrt_m=0.0, velocity_noise_m_s=0.0)
    params = dataclasses.replace(VehicleParams(), wind_sigma_shaft_m_s2=0.15, **still)
    soft = _hover_wander_m(Quadrotor(params, seed=4, position_m=(0, 0, 2.0)))
    q = Quadrotor(params, seed=4, position_m=(0, 0, 2.0))
    q.set_xy_gains(pos_p=1.8, vel_p=4.0, vel_i=2.0, vel_d=0.2)  # what the bridge sets on connect
    stiff = _hover_wander_m(q)
    assert q.params.pos_gain_xy == 1.8 and q.params.vel_gain_xy == 4.0 and q.params.vel_int_xy == 2.0
    assert soft > 0.03, f"PX4's default gains wander visibly at 0.15 m/s² ({soft * 1000:.0f} mm)"
    assert stiff < soft / 2.5, f"stiff {stiff * 1000:.1f} mm vs default {soft * 1000:.1f} mm"


def test_stiff_xy_gains_step_response_is_damped():
    q = Quadrotor(dataclasses.replace(VehicleParams(), wind_sigma_open_m_s2=0.0), seed=0, position_m=(0, 0, 2.0))
    q.set_xy_gains(pos_p=1.8, vel_p=4.0, vel_i=2.0, vel_d=0.2)
    q.set_armed(True)
    q.set_setpoint(position_m=(0.2, 0, 2.0))
    xs = [s.position_m[0] - q.reported_state().bias_m[0] for s in fly(q, 6.0)]
    assert max(xs) < 0.2 * 1.15, f"overshoot {max(xs) - 0.2:.3f} m"
    assert abs(xs[-1] - 0.2) < 0.01


def test_set_xy_gains_validates_and_none_keeps_a_gain():
    q = Quadrotor()
    q.set_xy_gains(vel_d=0.5)
    assert q.params.vel_deriv_xy == 0.5 and q.params.pos_gain_xy == VehicleParams().pos_gain_xy
    for bad in (dict(pos_p=-1.0), dict(vel_p=float("nan")), dict(vel_i=float("inf"))):
        with pytest.raises(ValueError, match="must be finite"):
            q.set_xy_gains(**bad)
    assert q.params.vel_deriv_xy == 0.5


def test_the_vio_reports_truth_plus_drift_and_the_estimate_adds_the_fused_offset():
    from sim.vehicle import Quadrotor

    q = Quadrotor(seed=3)
    q.set_armed(True)
    q.set_setpoint(position_m=(0.0, 0.0, 1.5))
    for _ in range(300):
        q.step(0.01, featureless=True)
    truth = np.asarray(q.true_state.position_m)
    vio = np.asarray(q.vio_state().position_m)
    assert np.linalg.norm(vio - truth) > 1e-4  # it drifted
    assert np.asarray(q.reported_state().position_m) == pytest.approx(vio)  # nothing fused yet: estimate = VIO
    q.set_estimate_offset((0.1, -0.2, 0.0))
    assert np.asarray(q.reported_state().position_m) == pytest.approx(vio + (0.1, -0.2, 0.0))
    assert np.asarray(q.vio_state().position_m) == pytest.approx(vio)  # the VIO does not see the offset
    q.set_estimate_offset((0.0, 0.0, 0.0))
    assert np.asarray(q.reported_state().position_m) == pytest.approx(vio)
    with pytest.raises(ValueError, match="offset_m"):
        q.set_estimate_offset((0.0, float("nan"), 0.0))


def test_vio_drift_alone_is_the_vehicles_drift_model():
    from sim.vehicle import VehicleParams, VioDrift

    d = VioDrift(VehicleParams(), seed=1)
    for i in range(200):
        d.step((0.0, 0.0, 1.0), 0.01, still=True)
    assert d.bias_m == [0.0, 0.0, 0.0] and d.yaw_bias_rad == 0.0  # standing still: no drift
    rms = []
    for seed in range(20):
        d = VioDrift(VehicleParams(), seed=seed)
        for i in range(100):
            d.step((0.0, 0.0, 1.0), 0.01, featureless=True)
        rms.append(d.bias_m[0])
    # featureless: 0.02 m/√s → about 0.02 m after 1 s
    assert 0.008 < float(np.std(rms)) < 0.04
