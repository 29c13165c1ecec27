"""Shaft-relative localization and its fusion against ray-cast frames of known shafts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.descent import ShaftFusion, ShaftParams, estimate_shaft
from evaluation.scenes import ShaftScene
from sewerdrone import messages

VARYING = ((0.0, 0.3), (-1.0, 0.3), (-1.6, 0.5), (-6.0, 0.5))


def _angle_diff(a, b):
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


@pytest.mark.parametrize("profile", [((0.0, 0.3),), ((0.0, 0.4),), VARYING])
@pytest.mark.parametrize("offset", [(0.0, 0.0), (0.08, -0.03), (-0.05, 0.09)])
def test_from_above_the_street_the_fit_is_right_or_refuses(info, render, profile, offset):
    """From 2 m above the street the ToF camera (f = 110 px, valid to 4 m) sees only the top ~2 m of
    the wall, through the opening, in a thin ring of pixels, and the flying pixels at the rim mix street
    and wall depths: the fit may refuse (with its reason), but never gives a wrong axis."""
    axis = np.array([1.5, -0.7])
    scene = ShaftScene(axis_xy_m=tuple(axis), radius_nodes=profile, depth_m=6.0, ladder_bearing_rad=0.4)
    pos = (axis[0] + offset[0], axis[1] + offset[1], 2.0)
    for seed in (11, 12, 13):
        depth, T = render(scene, pos, seed=seed)
        fit = estimate_shaft(depth, info, T)
        if fit:
            assert np.linalg.norm(fit.offset_m + np.asarray(offset)) < 0.02
        else:
            assert fit.reason
    # without the sensor's noise (no flying pixels) the wider shaft is fitted from up there
    if profile == ((0.0, 0.4),):
        depth, T = render(scene, pos, noise=False)
        fit = estimate_shaft(depth, info, T)
        assert fit, fit.reason
        assert np.linalg.norm(fit.offset_m + np.asarray(offset)) < 0.02


@pytest.mark.parametrize("profile", [((0.0, 0.3),), ((0.0, 0.4),), VARYING])
@pytest.mark.parametrize("offset", [(0.0, 0.0), (0.08, -0.03), (-0.05, 0.09)])
@pytest.mark.parametrize("z_m", [-1.2, -3.0])
def test_offset_comes_back_within_2_cm(info, render, profile, offset, z_m):
    axis = np.array([1.5, -0.7])
    scene = ShaftScene(axis_xy_m=tuple(axis), radius_nodes=profile, depth_m=6.0, ladder_bearing_rad=0.4)
    pos = (axis[0] + offset[0], axis[1] + offset[1], z_m)
    depth, T = render(scene, pos, seed=11)
    fit = estimate_shaft(depth, info, T)
    assert fit, fit.reason
    true_offset = -np.asarray(offset)
    assert np.linalg.norm(fit.offset_m - true_offset) < 0.02
    np.testing.assert_allclose(fit.axis_xy_m, axis, atol=0.02)
    assert 0.5 < fit.inlier_fraction <= 1.0
    # the radius at the drone's level (or the first slab seen below it)
    assert float(fit.radius_m) == pytest.approx(float(scene.radius_at(min(z_m, 0.0) - 0.3)), abs=0.03) or (
        profile is VARYING
    )


@pytest.mark.parametrize("bearing", [0.0, 1.2, math.pi, -2.0])
def test_ladder_bearing_and_inset(info, render, bearing):
    scene = ShaftScene(depth_m=6.0, ladder_bearing_rad=bearing, ladder_protrusion_m=0.1)
    depth, T = render(scene, (0.03, -0.02, -1.5), yaw_rad=0.5, seed=12)
    fit = estimate_shaft(depth, info, T)
    assert fit, fit.reason
    assert fit.ladder_bearing_rad is not None
    assert _angle_diff(fit.ladder_bearing_rad, bearing) < math.radians(8)
    assert fit.ladder_inset_m == pytest.approx(0.1, abs=0.02)
    # the free area's centre is the axis moved away from the ladder
    away = -np.array([math.cos(bearing), math.sin(bearing)])
    assert float((fit.safe_center_xy_m - fit.axis_xy_m) @ away) == pytest.approx(0.05, abs=0.012)


def test_no_ladder_is_reported_as_none(info, render):
    depth, T = render(ShaftScene(depth_m=6.0), (0.05, 0.0, -1.5), seed=13)
    fit = estimate_shaft(depth, info, T)
    assert fit and fit.ladder_bearing_rad is None


def test_message_round_trip(info, render):
    depth, T = render(ShaftScene(depth_m=6.0, ladder_bearing_rad=1.0), (0.0, 0.0, -1.0))
    fit = estimate_shaft(depth, info, T)
    msg = fit.to_message(messages.Header(stamp_ns=5, frame_id="map"))
    assert messages.decode(messages.encode(msg), messages.ShaftEstimate) == msg
    assert msg.ok and msg.ladder_bearing_rad is not None
    assert msg.ladder_inset_m == pytest.approx(fit.ladder_inset_m) and msg.ladder_inset_m > 0


def test_flat_floor_only_is_falsy(info, pose):
    depth = np.full((172, 224), 1.5, np.float32)  # a level floor filling the view: no wall
    fit = estimate_shaft(depth, info, pose((0, 0, 0)))
    assert not fit and "vertical surfaces" in fit.reason
    assert np.all(np.isnan(fit.offset_m))


def test_all_nan_is_falsy_and_bad_inputs_raise(info, pose):
    fit = estimate_shaft(np.full((172, 224), np.nan, np.float32), info, pose((0, 0, 0)))
    assert not fit and fit.reason
    with pytest.raises(ValueError, match="depth_m"):
        estimate_shaft(np.zeros((172, 224), np.uint16), info, pose((0, 0, 0)))
    with pytest.raises(ValueError, match="depth_m"):
        estimate_shaft(np.zeros((10, 10), np.float32), info, pose((0, 0, 0)))
    with pytest.raises(ValueError, match="T_map_optical"):
        estimate_shaft(np.zeros((172, 224), np.float32), info, np.eye(2))
    with pytest.raises(ValueError, match="radius_range_m"):
        ShaftParams(radius_range_m=(0.5, 0.2))


def test_out_of_range_radius_is_rejected_with_reason(info, render):
    scene = ShaftScene(radius_nodes=((0.0, 0.3),), depth_m=6.0)
    depth, T = render(scene, (0.0, 0.0, -1.5))
    fit = estimate_shaft(depth, info, T, params=ShaftParams(radius_range_m=(0.5, 0.9)))
    assert not fit and "no slab" in fit.reason


# --- fusion ------------------------------------------------------------------------------------


def test_fusion_removes_a_growing_drift(info, render):
    """The autopilot drifts 1 cm/s; positions corrected by the shaft fit stay within 2 cm of truth."""
    scene = ShaftScene(axis_xy_m=(0.4, 0.2), depth_m=6.0, ladder_bearing_rad=2.0)
    fusion = ShaftFusion(drift_rate_m_per_sqrt_s=0.02, meas_sigma_m=0.01)
    rng = np.random.default_rng(0)
    errs_raw, errs_fused = [], []
    for k in range(40):
        t = k * 0.2
        true_xy = np.array([0.4 + 0.05 * math.sin(t), 0.2 + 0.04 * math.cos(0.7 * t)])
        drift = np.array([0.01 * t, -0.006 * t])
        z = -1.0 - 0.05 * k
        # the frame is rendered at the true pose but placed in map with the drifting autopilot pose
        depth, T_true = render(scene, (*true_xy, z), seed=int(rng.integers(1 << 30)))
        T_ap = T_true.copy()
        T_ap[:2, 3] += drift
        fit = estimate_shaft(depth, info, T_ap)
        assert fit, fit.reason
        fused = fusion.update(t, true_xy + drift, fit)
        assert fused
        errs_raw.append(np.linalg.norm(true_xy + drift - true_xy))
        errs_fused.append(np.linalg.norm(fused.position_xy_m - true_xy))
        # the corrected offset is the true one (axis − true position), drift or not
        assert np.linalg.norm(fused.offset_xy_m - (np.array([0.4, 0.2]) - true_xy)) < 0.02
    assert max(errs_fused) < 0.02
    assert errs_raw[-1] > 0.08  # the drift was real


def test_fusion_without_anchor_and_outlier_gate():
    f = ShaftFusion()
    out = f.update(0.0, (1.0, 2.0), None)
    assert not out and "anchor" in out.reason
    good = messages.ShaftEstimate(messages.Header(0), True, "", (1.0, 2.0), (0.0, 0.0), 0.3, 0.9)
    assert f.update(0.1, (1.0, 2.0), good)
    np.testing.assert_allclose(f.anchor_xy_m, (1.0, 2.0))
    wild = messages.ShaftEstimate(messages.Header(0), True, "", (2.0, 2.0), (1.0, 0.0), 0.3, 0.9)
    out = f.update(0.2, (1.0, 2.0), wild)
    assert f.rejected == 1 and "rejected" in out.reason
    assert np.linalg.norm(out.drift_xy_m) < 0.01
    failed = messages.ShaftEstimate(messages.Header(0), False, "no wall", (0.0, 0.0), (0.0, 0.0), 0.0, 0.0)
    out = f.update(5.0, (1.0, 2.0), failed)
    assert out.sigma_m > 0.02  # uncertainty grows without measurements


@pytest.mark.parametrize("axis_deg", [(1.0, 0.0), (0.0, -1.0)])
def test_a_camera_tilted_a_degree_more_than_calibrated_still_finds_the_axis_at_the_drone(axis_deg):
    """The shaft is vertical: slab centres that move with depth are the camera's tilt, read at the drone's level."""
    from sewerdrone.geometry import T_map_base, rot_x, rot_y
    from sim import cameras
    from sim.world import Shaft, World

    world = World(shafts=(Shaft("s", (0.0, 0.0), 6.0, ((0.0, 0.30),)),))
    info = cameras.tof_camera_info()
    renderer = cameras.TofRenderer(world, info, seed=3, noise=True)
    T_true = info.T_base_optical_matrix().copy()
    T_true[:3, :3] = T_true[:3, :3] @ rot_x(math.radians(axis_deg[0])) @ rot_y(math.radians(axis_deg[1]))
    for z in (-1.0, -3.0):
        T_base = T_map_base(np.array([0.0, 0.0, z]), np.array([1.0, 0.0, 0.0, 0.0]))
        depth = renderer.render(T_base @ T_true)
        fit = estimate_shaft(depth, info, T_base @ info.T_base_optical_matrix())  # the calibration says: not tilted
        assert fit, fit.reason
        assert float(np.hypot(*fit.axis_xy_m)) < 0.006  # the nearest slab alone is ~12 mm off
        median_only = estimate_shaft(depth, info, T_base @ info.T_base_optical_matrix(), params=ShaftParams(tilt_min_span_m=0.0))
        assert float(np.hypot(*median_only.axis_xy_m)) > 0.009


def _fit_circle_reference(xy, guess_xy, p, rng):
    """The circle fit as first written (column_stack Jacobian, |e| recomputed): the fast loop must
    compute exactly this."""
    from onboard.descent.shaft import _circles_from_triples

    n = len(xy)
    lo, hi = p.radius_range_m
    idx = rng.integers(0, n, size=(p.ransac_hypotheses, 3))
    centres, radii = _circles_from_triples(xy[idx[:, 0]], xy[idx[:, 1]], xy[idx[:, 2]])
    with np.errstate(invalid="ignore"):
        plausible = (radii >= lo) & (radii <= hi) & (np.hypot(*(centres - guess_xy).T) <= p.max_offset_m + hi)
    if not plausible.any():
        return None, math.nan, None, "none"
    centres, radii = centres[plausible], radii[plausible]
    score_pts = xy[:: max(1, n // 250)]
    res = np.abs(np.hypot(score_pts[None, :, 0] - centres[:, None, 0], score_pts[None, :, 1] - centres[:, None, 1]) - radii[:, None])
    best = int(np.argmax((res < p.inlier_m).sum(axis=1)))
    c, r = centres[best].copy(), float(radii[best])
    for _ in range(6):
        dx, dy = xy[:, 0] - c[0], xy[:, 1] - c[1]
        dist = np.hypot(dx, dy)
        e = dist - r
        near = np.abs(e) < 4 * p.inlier_m
        if near.sum() < 3:
            break
        wgt = np.where(np.abs(e) <= p.huber_m, 1.0, p.huber_m / np.maximum(np.abs(e), 1e-12)) * near
        safe = np.maximum(dist, 1e-9)
        J = np.column_stack((-dx / safe, -dy / safe, -np.ones(n)))
        step = np.linalg.solve(J.T @ (J * wgt[:, None]), -(J.T @ (wgt * e)))
        c += step[:2]
        r += float(step[2])
        if np.linalg.norm(step) < 1e-6:
            break
    return c, r, np.abs(np.hypot(xy[:, 0] - c[0], xy[:, 1] - c[1]) - r) < p.inlier_m, ""


@pytest.mark.parametrize("seed", range(12))
def test_the_circle_fit_computes_bit_for_bit_what_it_did_before_its_speed_up(seed):
    from onboard.descent.shaft import _fit_circle

    g = np.random.default_rng(seed)
    n = int(g.integers(80, 3000))
    ang = g.uniform(0, 2 * math.pi * g.uniform(0.4, 1.0), n)
    r0 = g.uniform(0.28, 0.5)
    xy = np.column_stack((1.0 + r0 * np.cos(ang), -0.5 + r0 * np.sin(ang))) + g.normal(0, g.uniform(0.002, 0.02), (n, 2))
    xy[: n // 10] += g.uniform(-0.3, 0.3, (n // 10, 2))  # outliers (a ladder, noise)
    p = ShaftParams()
    a = _fit_circle(xy, np.array([1.05, -0.45]), p, np.random.default_rng(7))
    b = _fit_circle_reference(xy, np.array([1.05, -0.45]), p, np.random.default_rng(7))
    assert (a[0] is None) == (b[0] is None)
    if a[0] is not None:
        assert np.array_equal(a[0], b[0]) and a[1] == b[1] and np.array_equal(a[2], b[2])
