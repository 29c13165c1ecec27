"""bench identify: the sequence's figures, the fit recovering a known vehicle, recordings, and the flight
itself against the PX4 stand-in (``sewerdrone sim --autopilot-only``) in another process."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from evaluation import identify as ident


def _setpoint_recording() -> ident.Recording:
    """The sequence's setpoints at 50 Hz, from a hover point, with the truth still to be filled in."""
    hover = np.array([1.0, -2.0, 2.0])
    rows, starts, t = [], [], 0.0
    for i, seg in enumerate(ident.SEGMENTS):
        starts.append(t)
        for _ in range(int(seg.duration_s * ident.RATE_HZ)):
            p = ident._segment_target(seg, hover) if seg.kind != "velocity" else (np.nan,) * 3
            v = seg.value if seg.kind == "velocity" else (np.nan,) * 3
            rows.append((t, *hover, *hover, *p, *v, 1.0 if seg.kind == "velocity" else 0.0, i))
            t += 1.0 / ident.RATE_HZ
    gains = {"MPC_XY_P": 1.8, "MPC_XY_VEL_P_ACC": 4.0, "MPC_XY_VEL_I_ACC": 2.0, "MPC_XY_VEL_D_ACC": 0.2}
    return ident.Recording(np.array(rows, dtype=float), tuple(hover), starts, 1.5, gains, "synthetic")


def _flown_by(rec: ident.Recording, **params: float) -> ident.Recording:
    true = ident.simulate(rec, ident.model_params(rec, **params))
    true[: np.argmax(np.isfinite(true[:, 0]))] = rec.rows[0, 1:4]
    rows = rec.rows.copy()
    rows[:, 1:4] = true
    rows[:, 4:7] = true  # a perfect estimate
    return ident.Recording(rows, rec.hover_m, rec.starts_s, rec.land_s, rec.gains, rec.autopilot)


def test_the_fit_recovers_a_vehicle_slower_than_our_defaults():
    truth = {"attitude_tau_s": 0.22, "drag_per_s": 0.5, "vel_gain_xy": 2.6, "estimate_delay_s": 0.12, "xy_acc_max_m_s2": 2.2}
    rec = _flown_by(_setpoint_recording(), **truth)
    f = ident.fit(rec)
    for name, value in truth.items():
        assert f["params"][name] == pytest.approx(value, rel=0.15), (name, f)
    assert f["rms_after_m"] < f["rms_before_m"] / 5
    # the responses' figures: the fitted model's are the vehicle's, our defaults' differ
    slow = ident.response_figures(rec)
    fitted = ident.response_figures(rec, ident.simulate(rec, ident.model_params(rec, **f["params"])))
    ours = ident.response_figures(rec, ident.simulate(rec, ident.model_params(rec)))
    for step in ("step 0.2 m", "step 1 m"):
        assert fitted[step]["overshoot_pct"] == pytest.approx(slow[step]["overshoot_pct"], abs=1.5)
        assert abs(ours[step]["overshoot_pct"] - slow[step]["overshoot_pct"]) > 3
    assert slow["velocity 0.3 m/s"]["speed_end_m_s"] == pytest.approx(0.3, abs=0.05)
    assert slow["hover"]["wander_rms_mm"] < 1.0  # no disturbance in the model flown
    assert f["disturbance"] is None  # and none fitted to a still hover


def test_an_estimate_delay_makes_the_steps_overshoot_and_zero_is_our_model():
    rec = _setpoint_recording()
    prompt = ident.response_figures(rec, ident.simulate(rec, ident.model_params(rec)))
    late = ident.response_figures(rec, ident.simulate(rec, ident.model_params(rec, estimate_delay_s=0.15)))
    for step in ("step 0.2 m", "step 1 m"):
        assert late[step]["overshoot_pct"] > prompt[step]["overshoot_pct"] + 3, (step, prompt[step], late[step])
    same = ident.simulate(rec, ident.model_params(rec, estimate_delay_s=0.0, wind_body_x_ratio=1.0))
    assert np.array_equal(same, ident.simulate(rec, ident.model_params(rec)), equal_nan=True)


def test_the_disturbance_along_the_body_axes_follows_the_heading():
    from sim.vehicle import Quadrotor

    p = ident.model_params(_setpoint_recording(), wind_body_x_ratio=0.3, wind_sigma_open_m_s2=0.3)
    for yaw, major in ((0.0, 1), (np.pi / 2, 0)):  # the body's y is the map's y at yaw 0, its x at 90°
        q = Quadrotor(p, seed=4, position_m=(0.0, 0.0, 2.0), yaw_rad=yaw)
        q.set_armed(True)
        q.set_setpoint(position_m=(0.0, 0.0, 2.0), yaw_rad=yaw)
        xy = []
        for k in range(6000):
            q.step(0.02)
            if k > 500:
                xy.append(q.true_state.position_m[:2])
        sd = np.std(np.asarray(xy), axis=0)
        assert sd[1 - major] / sd[major] == pytest.approx(0.3, rel=0.3), (yaw, sd)


def test_the_disturbance_fit_recovers_its_correlation_time_and_sigma():
    p = ident.model_params(_setpoint_recording(), estimate_delay_s=0.1)
    taus = (0.3, 0.65, 1.3, 2.6, 5.0)
    for tau, sigma in ((0.5, 0.3), (2.0, 0.15)):
        xy = ident.hover_track(p, sigma, seconds=400.0, seed=11, tau_s=tau)
        n = 850  # 17 s windows, as a recorded hover's
        corr = float(np.median([ident.correlation_time(xy[i:i + n], 0.02) for i in range(0, len(xy) - n + 1, n)]))
        rms = float(np.sqrt(np.mean(np.sum((xy - xy.mean(axis=0)) ** 2, axis=1))))
        f = ident.fit_disturbance(p, ident.HoverStats(rms, corr, 17.0, 0.02), taus_s=taus, seconds=400.0, seed=3)
        assert f["tau_s"] == pytest.approx(tau, rel=0.3), f
        assert f["sigma_m_s2"] == pytest.approx(sigma, rel=0.15), f
    with pytest.raises(ValueError, match="hover"):
        ident.fit_disturbance(p, ident.HoverStats(0.0, float("nan"), 17.0, 0.02))


def test_the_recorded_hover_leaves_out_the_settling_and_measures_a_known_oscillation():
    rec = _setpoint_recording()
    t = rec.col("t")
    w = 2 * np.pi / 8.5  # two periods in the 17 s kept; cos(w·s) falls to 1/e at s = acos(1/e)/w
    rows = rec.rows.copy()
    rows[:, 1] = rec.hover_m[0] + np.where(t < 3.0, 1.0, 0.03 * np.cos(w * t))
    rows[:, 2] = rec.hover_m[1] + np.where(t < 3.0, -1.0, 0.04 * np.sin(w * t))
    h = ident.recorded_hover(ident.Recording(rows, rec.hover_m, rec.starts_s, rec.land_s, rec.gains, rec.autopilot))
    assert h.rms_m == pytest.approx(0.05 / np.sqrt(2), rel=0.05)  # the first 3 s (1 m off) left out
    assert h.corr_s == pytest.approx(np.arccos(np.exp(-1)) / w, abs=0.1)
    assert h.duration_s == pytest.approx(17.0, abs=0.05)
    assert h.axis_ratio == pytest.approx(0.75, rel=0.05)  # 30 mm along x, 40 mm along y


def test_step_figures_of_a_first_order_response():
    t = np.arange(0, 6, 0.02)
    x = 1.0 - np.exp(-t / 0.5)  # rise 10→90 %: 0.5·ln 9 = 1.10 s; settles within 5 %: 0.5·ln 20 = 1.50 s
    f = ident._step_figures(t, x, 0.0, 1.0)
    assert f["rise_s"] == pytest.approx(1.10, abs=0.03)
    assert f["settling_s"] == pytest.approx(1.50, abs=0.03)
    assert f["overshoot_pct"] == 0.0
    # underdamped: 1 − e^(−at)·cos(ωt) peaks where tan(ωt) = −a/ω, at t* = (π − atan(a/ω))/ω
    a, w = 1 / 0.3, 4.0
    t_peak = (np.pi - np.arctan(a / w)) / w
    f = ident._step_figures(t, 1.0 - np.exp(-a * t) * np.cos(w * t), 0.0, 1.0)
    assert f["overshoot_pct"] == pytest.approx(-100 * np.exp(-a * t_peak) * np.cos(w * t_peak), abs=0.3)


def test_a_recording_round_trips_and_a_wrong_file_is_named(tmp_path):
    rec = _setpoint_recording()
    rec.save(tmp_path / "r.npz")
    back = ident.Recording.load(tmp_path / "r.npz")
    assert np.array_equal(back.rows, rec.rows, equal_nan=True) and back.gains == rec.gains and back.starts_s == rec.starts_s
    (tmp_path / "bad.npz").write_bytes(b"not a recording")
    with pytest.raises(ValueError, match="bad.npz"):
        ident.Recording.load(tmp_path / "bad.npz")
    p = argparse.ArgumentParser()
    ident.configure(p)
    assert ident.run(p.parse_args(["--recording", str(tmp_path / "bad.npz"), "--out", str(tmp_path)])) == 2


@pytest.mark.timeout(240)
def test_a_short_sequence_flown_against_the_px4_stand_in_and_fitted(px4_stand_in):
    a, b = px4_stand_in
    short = (ident.Segment("hover", "position", (0.0, 0.0, 0.0), 3.0),
             ident.Segment("step 0.05 m", "position", (0.05, 0.0, 0.0), 3.0),
             ident.Segment("step 0.2 m", "position", (0.25, 0.0, 0.0), 4.0))
    rec = ident.fly(f"udpin:127.0.0.1:{a}", f"udpin:127.0.0.1:{b}", segments=short)
    assert rec.autopilot.startswith("PX4 system 1")
    assert rec.gains["MPC_XY_P"] == pytest.approx(1.8)  # what the bridge set and read back
    seg = rec.col("segment")
    assert {0, 1, 2} <= set(seg.tolist())
    moved = rec.rows[seg == 2, 1] - rec.hover_m[0]
    assert moved.max() == pytest.approx(0.25, abs=0.05)  # the step was flown
    assert rec.land_s < 60
    # the stand-in is our own model: fitted from its truth, the response is ours again
    f = ident.fit(rec)
    assert f["rms_after_m"] < 0.02


def test_the_hover_wander_maps_to_the_disturbance_that_makes_it():
    p = ident.model_params(_setpoint_recording())
    w = ident.hover_wander(p, 0.27, seconds=60.0, seed=5)
    assert 0.01 < w < 0.1
    assert ident.equivalent_disturbance(p, w) == pytest.approx(0.27, rel=0.2)


def test_vehicle_params_from_an_identification_reach_the_lockstep_vehicle(tmp_path, capsys):
    import json

    from evaluation import evaluate

    good = {"fit": {"params": {"attitude_tau_s": 0.12, "drag_per_s": 0.4, "vel_gain_xy": 3.0}, "equivalent_disturbance_m_s2": 0.27}}
    (tmp_path / "identify.json").write_text(json.dumps(good))
    over = ident.vehicle_overrides(tmp_path / "identify.json")
    assert over == {"attitude_tau_s": 0.12, "drag_per_s": 0.4, "vel_gain_xy": 3.0,
                    "wind_sigma_open_m_s2": 0.27, "wind_sigma_shaft_m_s2": 0.27}
    # a fit with the delay and the disturbance's own correlation time: those reach the vehicle too
    newer = {"fit": {"params": {**good["fit"]["params"], "estimate_delay_s": 0.15}, "equivalent_disturbance_m_s2": 0.27,
                     "disturbance": {"tau_s": 0.6, "sigma_m_s2": 0.22, "body_x_ratio": 0.4}}}
    (tmp_path / "newer.json").write_text(json.dumps(newer))
    assert ident.vehicle_overrides(tmp_path / "newer.json") == {
        "attitude_tau_s": 0.12, "drag_per_s": 0.4, "vel_gain_xy": 3.0, "estimate_delay_s": 0.15,
        "wind_sigma_open_m_s2": 0.22, "wind_sigma_shaft_m_s2": 0.22, "wind_tau_s": 0.6, "wind_body_x_ratio": 0.4}
    h2 = evaluate.MissionHarness(7, evaluate.EvalSettings(vehicle=tuple(ident.vehicle_overrides(tmp_path / "newer.json").items()),
                                                         prop_wash=False))
    try:
        assert (h2.runner.vehicle.params.estimate_delay_s, h2.runner.vehicle.params.wind_tau_s) == (0.15, 0.6)
    finally:
        h2._close()
    s = evaluate.EvalSettings(vehicle=tuple(over.items()), prop_wash=False)
    h = evaluate.MissionHarness(7, s)
    try:
        vp = h.runner.vehicle.params
        assert (vp.attitude_tau_s, vp.drag_per_s, vp.wind_sigma_shaft_m_s2) == (0.12, 0.4, 0.27)
        assert getattr(h, "propwash", None) is None
    finally:
        h._close()
    with pytest.raises(ValueError, match="VehicleParams field"):
        evaluate.EvalSettings(vehicle=(("no_such_field", 1.0),))
    (tmp_path / "bad.json").write_text(json.dumps({"fit": {"params": {"attitude_tau_s": 0.1}}}))
    with pytest.raises(ValueError, match="bad.json"):
        ident.vehicle_overrides(tmp_path / "bad.json")
    p = argparse.ArgumentParser()
    evaluate.configure(p)
    assert evaluate.run(p.parse_args(["--vehicle-params", str(tmp_path / "bad.json"), "--out", str(tmp_path)])) == 2
    assert "--vehicle-params" in capsys.readouterr().err


@pytest.mark.timeout(240)
def test_an_interrupted_sequence_lands_the_vehicle(px4_stand_in, monkeypatch):
    a, b = px4_stand_in
    from onboard.mavlink_bridge import MavlinkBridge

    seen = {}
    real_land = MavlinkBridge.land

    def land(self):
        seen["armed_at_land"] = self.armed
        return real_land(self)

    monkeypatch.setattr(MavlinkBridge, "land", land)
    boom = (ident.Segment("hover", "position", (0.0, 0.0, 0.0), 2.0), ident.Segment("bad", "velocity", (float("nan"), 0.0, 0.0), 1.0))
    with pytest.raises(ValueError, match="vel_map_m_s"):
        ident.fly(f"udpin:127.0.0.1:{a}", f"udpin:127.0.0.1:{b}", segments=boom)
    assert seen == {"armed_at_land": True}  # flying when the error came: landed before the link closed
