"""The descent planner (thesis §4.3) against ray-cast depth frames of known shafts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.descent import DescentParams, plan_descent
from evaluation.metrics import body_clearance_m, ladder_safe_zone_center
from evaluation.scenes import ShaftScene
from sewerdrone import messages
from sewerdrone.airframe import AIRFRAME


def _xy(p):
    return np.asarray(p, dtype=float)[:2]


@pytest.mark.parametrize("bearing", [0.0, math.pi / 2, math.pi, -math.pi / 2, 2.3])
@pytest.mark.parametrize("z_m", [-1.0, -2.5])
def test_centres_come_back_to_the_safe_zone_centre_with_a_ladder(info, render, bearing, z_m):
    scene = ShaftScene(depth_m=6.0, ladder_bearing_rad=bearing)
    goal = ladder_safe_zone_center(scene)
    depth, T = render(scene, (0.0, 0.0, z_m), seed=3)
    plan = plan_descent(depth, info, T)
    assert plan, plan.reason
    acc = plan.accepted
    assert len(acc) >= 3
    errs = [float(np.linalg.norm(_xy(iv.point_m) - goal)) for iv in acc]
    for iv, err in zip(acc, errs):
        # the free-area centre of the accumulated pixel masks is not exactly the metric one (the
        # layers of different depth shrink by different pixel radii, here by the airframe's 161 mm
        # circumradius + margin out of a 250 mm free disc): within 5 cm, most within 4 cm
        assert err < 0.05, (iv, goal)
        # and the airframe placed there (level, any yaw) clears wall and ladder
        if iv.point_m[2] < 0:
            for yaw in (0.0, math.pi / 4):
                assert body_clearance_m(scene, iv.point_m, (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))) > 0.02
    assert np.median(errs) < 0.04
    # the path descends monotonically in steps no larger than z_step_m
    dz = -np.diff(plan.waypoints_m[:, 2])
    assert np.all(dz > 0) and np.all(dz <= DescentParams().z_step_m + 1e-9)
    np.testing.assert_allclose(plan.waypoints_m[0], (0.0, 0.0, z_m), atol=1e-9)


@pytest.mark.parametrize("offset", [(0.06, 0.0), (0.0, -0.06), (-0.05, 0.04)])
def test_centres_without_ladder_return_to_the_axis(info, render, offset):
    scene = ShaftScene(axis_xy_m=(1.0, -2.0), depth_m=6.0)
    pos = (1.0 + offset[0], -2.0 + offset[1], -1.5)
    depth, T = render(scene, pos, seed=1)
    plan = plan_descent(depth, info, T)
    assert plan, plan.reason
    assert len(plan.accepted) >= 3
    for iv in plan.accepted:
        assert np.linalg.norm(_xy(iv.point_m) - (1.0, -2.0)) < 0.02
    # the path ends nearer the axis than it started
    assert np.linalg.norm(_xy(plan.waypoints_m[-1]) - (1.0, -2.0)) < np.hypot(*offset)


def test_yawed_drone_gives_the_same_centres(info, render):
    scene = ShaftScene(depth_m=6.0, ladder_bearing_rad=0.7)
    goal = ladder_safe_zone_center(scene)
    for yaw in (0.0, 1.1, -2.5):
        depth, T = render(scene, (0.02, -0.02, -2.0), yaw_rad=yaw, seed=5)
        plan = plan_descent(depth, info, T)
        assert plan, plan.reason
        for iv in plan.accepted:
            assert np.linalg.norm(_xy(iv.point_m) - goal) < 0.04


def test_above_the_street_the_centres_find_the_manhole(info, render):
    scene = ShaftScene(axis_xy_m=(0.15, -0.1), radius_nodes=((0.0, 0.35),), depth_m=4.5)
    depth, T = render(scene, (0.0, 0.0, 2.0), seed=2)
    plan = plan_descent(depth, info, T)
    assert plan, plan.reason
    for iv in plan.accepted:
        # the rim (street-level intervals) within 1.5 cm; the shaft seen obliquely below within 4 cm
        tol = 0.015 if iv.depth_hi_m < 2.1 else 0.04
        assert np.linalg.norm(_xy(iv.point_m) - (0.15, -0.1)) < tol
    # eq. 4.7 in ENU: every centre lies on a plane below the camera by its interval's midpoint
    z_cam = T[2, 3]
    for iv in plan.accepted:
        assert iv.point_m[2] == pytest.approx(z_cam - iv.depth_mid_m, abs=1e-9)


def test_intervals_hold_equal_counts(info, render):
    scene = ShaftScene(depth_m=6.0, ladder_bearing_rad=0.0)
    depth, T = render(scene, (0.0, 0.0, -1.0), seed=4)
    plan = plan_descent(depth, info, T, params=DescentParams(n_intervals=6))
    e = plan.edges_m
    assert len(e) == 7 and np.all(np.diff(e) >= 0)
    d = depth[np.isfinite(depth)]
    counts = np.histogram(d, bins=e)[0]
    assert counts.min() > 0.9 * counts.max()
    # near intervals are narrower than far ones (the reason for quantiles)
    assert (e[1] - e[0]) < (e[-1] - e[-2])


def test_partial_view_is_gated_not_followed(info, render):
    """Thesis figure 4.10: only part of the opening is in view, at the image border."""
    # from 2 m the ToF camera (f = 110 px, 224 px across) sees ±1.97 m along map y: ~80 % of the opening
    scene = ShaftScene(axis_xy_m=(0.0, 1.78), depth_m=6.0)
    depth, T = render(scene, (0.0, 0.0, 2.0), seed=6)
    plan = plan_descent(depth, info, T)
    assert not plan
    assert "gate" in plan.reason
    assert any("gate" in iv.reason for iv in plan.intervals)
    assert len(plan.waypoints_m) == 0


def test_near_the_wall_the_drone_is_not_pulled_off(info, render):
    scene = ShaftScene(depth_m=6.0)
    start = np.array([0.12, 0.05, -1.5])
    depth, T = render(scene, start, seed=7)
    plan = plan_descent(depth, info, T)
    for iv in plan.accepted:
        # accepted centres lie nearer the axis than the drone
        assert np.linalg.norm(_xy(iv.point_m)) < np.linalg.norm(start[:2])
    # no waypoint goes farther from the axis than the start
    if plan:
        r = np.linalg.norm(plan.waypoints_m[:, :2], axis=1)
        assert r.max() <= np.linalg.norm(start[:2]) + 1e-6
    for iv in plan.intervals:
        assert iv.accepted or iv.reason


def test_path_never_enters_the_wall_or_the_ladder(info, render):
    scene = ShaftScene(depth_m=6.0, ladder_bearing_rad=math.pi / 2)
    for k, pos in enumerate([(0.0, 0.0, -1.0), (0.03, -0.04, -2.0), (-0.05, 0.0, 1.0)]):
        depth, T = render(scene, pos, seed=10 + k)
        plan = plan_descent(depth, info, T)
        assert plan, plan.reason
        wp = plan.waypoints_m[1:]
        r = np.linalg.norm(wp[:, :2], axis=1)
        assert np.all(r < 0.3 - AIRFRAME.half_width_m), r.max()
        # the ladder's inner face is at y = 0.2: keep the drone's half-width from it
        assert np.all(wp[:, 1] < 0.2 - AIRFRAME.half_width_m + 0.005), wp[:, 1].max()
        # the airframe (at the drone's heading) never touches along the path below the street
        for w in wp:
            if w[2] < -AIRFRAME.half_height_m:
                assert body_clearance_m(scene, w) > 0.0, w


def test_floor_detection_and_at_bottom(info, render):
    scene = ShaftScene(depth_m=6.0, ladder_bearing_rad=0.0)
    p = DescentParams()
    # camera 2.0 m above the floor: seen, not yet at the bottom, waypoints stay above the hover height
    cam_offset = info.T_base_optical_matrix()[2, 3]
    depth, T = render(scene, (0.0, 0.0, -6.0 + 2.0 - cam_offset), seed=8)
    plan = plan_descent(depth, info, T)
    assert plan and not plan.at_bottom
    assert plan.floor_distance_m == pytest.approx(2.0 - scene.water_depth_m, abs=0.03)  # the water's surface
    assert np.all(plan.waypoints_m[:, 2] >= -6.0 + p.hover_height_m - 1e-9)
    # 0.8 m above the floor: AT_BOTTOM, hover where it is
    depth, T = render(scene, (0.0, 0.0, -6.0 + 0.8 - cam_offset), seed=9)
    plan = plan_descent(depth, info, T)
    assert plan and plan.at_bottom
    assert "bottom" in plan.reason
    assert plan.waypoints_m.shape == (1, 3)
    np.testing.assert_allclose(plan.waypoints_m[0], plan.drone_position_m)


def test_wire_message_round_trips(info, render):
    scene = ShaftScene(depth_m=6.0, ladder_bearing_rad=0.0)
    depth, T = render(scene, (0.0, 0.0, -1.0))
    plan = plan_descent(depth, info, T, stamp_ns=123)
    msg = plan.to_message(messages.Header(stamp_ns=123, frame_id="map"))
    back = messages.decode(messages.encode(msg), messages.DescentPlan)
    assert messages.encode(back) == messages.encode(msg)  # (NaN centres of rejected intervals ≠ themselves)
    assert back.ok and len(back.waypoints_m) == len(plan.waypoints_m)
    assert len(back.intervals) == 5 and all(0 <= iv.free_fraction <= 1 for iv in back.intervals)


# --- degenerate inputs -------------------------------------------------------------------------


def test_all_nan_and_all_zero_are_falsy_with_a_reason(info, pose):
    T = pose((0, 0, -1))
    for d in (np.full((172, 224), np.nan, np.float32), np.zeros((172, 224), np.float32)):
        plan = plan_descent(d, info, T)
        assert not plan and "no valid depth" in plan.reason
        assert plan.invalid_fraction == 1.0
        assert len(plan.waypoints_m) == 0


def test_too_many_invalid_pixels(info, render):
    scene = ShaftScene(depth_m=6.0)
    depth, T = render(scene, (0.0, 0.0, -1.0))
    rng = np.random.default_rng(0)
    depth = np.where(rng.random(depth.shape) < 0.92, np.nan, depth).astype(np.float32)
    plan = plan_descent(depth, info, T)
    assert not plan and "too many invalid" in plan.reason


def test_stale_frame(info, render):
    depth, T = render(ShaftScene(), (0.0, 0.0, -1.0))
    plan = plan_descent(depth, info, T, stamp_ns=1_000_000_000, now_ns=2_000_000_000)
    assert not plan and "stale" in plan.reason
    assert plan_descent(depth, info, T, stamp_ns=1_000_000_000, now_ns=1_100_000_000)


def test_no_free_area_is_falsy(info, pose):
    # a tilted surface filling the whole view (not a level floor): nothing is free
    v, u = np.mgrid[0:172, 0:224]
    depth = (0.6 + 0.004 * u).astype(np.float32)
    plan = plan_descent(depth, info, pose((0, 0, -1)))
    assert not plan and "no valid centre" in plan.reason
    assert all(not iv.accepted and iv.reason for iv in plan.intervals)


@pytest.mark.parametrize(
    "depth, match",
    [
        (np.zeros((172, 224), np.uint16), "depth_m"),
        (np.zeros((100, 100), np.float32), "depth_m"),
        (np.zeros((172, 224, 1), np.float32), "depth_m"),
        ([[1.0]], "depth_m"),
    ],
)
def test_contract_violations_raise_naming_the_argument(info, pose, depth, match):
    with pytest.raises(ValueError, match=match):
        plan_descent(depth, info, pose((0, 0, -1)))


def test_bad_transform_and_camera_info(info):
    d = np.ones((172, 224), np.float32)
    with pytest.raises(ValueError, match="T_map_optical"):
        plan_descent(d, info, np.eye(3))
    with pytest.raises(ValueError, match="T_map_optical"):
        plan_descent(d, info, np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="camera_info"):
        plan_descent(d, {"K": 1}, np.eye(4))


def test_params_are_validated():
    with pytest.raises(ValueError, match="hover_height_m"):
        DescentParams(hover_height_m=1.0, bottom_height_m=0.9)
    with pytest.raises(ValueError, match="n_intervals"):
        DescentParams(n_intervals=0)
    with pytest.raises(ValueError, match="gate_reference"):
        DescentParams(gate_reference="middle")


def test_bin_transform_on_its_box_is_the_whole_images_below_32_px():
    """The NumPy path runs each bin's cv2.distanceTransform on the bin's box grown by the radius; the
    thresholded masks (radius below 32 px) must be those of the whole image's transform."""
    import cv2

    rng = np.random.default_rng(22)
    for t in range(1500):
        h, w = int(rng.integers(10, 120)), int(rng.integers(10, 130))
        own = np.zeros((h, w), bool)
        if t % 2:
            own = rng.random((h, w)) < rng.uniform(0.001, 0.05)
        else:
            yy, xx = np.mgrid[:h, :w]
            r = np.hypot(yy - rng.uniform(0, h), xx - rng.uniform(0, w))
            a = rng.uniform(3, 60)
            own = (r > a) & (r < a + rng.uniform(0.5, 5))
        if not own.any():
            continue
        not_own = (~own).view(np.uint8)
        radius = float(rng.uniform(0.5, 31.99))
        bx, by, bw, bh = cv2.boundingRect(own.view(np.uint8))
        m = int(math.ceil(radius)) + 1
        y0, y1, x0, x1 = max(0, by - m), min(h, by + bh + m), max(0, bx - m), min(w, bx + bw + m)
        whole = cv2.distanceTransform(not_own, cv2.DIST_L2, 5) < radius
        boxed = np.zeros_like(whole)
        boxed[y0:y1, x0:x1] = cv2.distanceTransform(not_own[y0:y1, x0:x1], cv2.DIST_L2, 5) < radius
        np.testing.assert_array_equal(boxed, whole)


def test_written_out_statistics_are_numpys_bit_for_bit():
    """The planner's quantiles, median, percentile and min-pooling (NumPy's own arithmetic, written out
    to skip its per-call overhead) give NumPy's values and dtypes exactly, ties and odd sizes included."""
    from onboard.descent import planner

    rng = np.random.default_rng(23)
    for t in range(400):
        n = int(rng.integers(1, 600))
        a32 = rng.uniform(0.5, 4.0, n).astype(np.float32)
        if t % 3 == 0:
            a32 = np.round(a32, 1)  # many ties
        q = np.linspace(0.0, 1.0, int(rng.integers(2, 10)))
        np.testing.assert_array_equal(planner._quantiles(a32, q), np.quantile(a32.astype(np.float64), q))
        a64 = a32.astype(np.float64) * 1.37
        assert planner._median(a64) == float(np.median(a64))
        got, want = planner._percentile(a32, 95), np.percentile(a32, 95)
        assert got == want and np.asarray(got).dtype == np.asarray(want).dtype
    for ds in (2, 4):
        h, w = int(rng.integers(8, 60)), int(rng.integers(8, 60))
        a = rng.uniform(0.5, 4.0, (h, w)).astype(np.float32)
        a[rng.random((h, w)) < 0.3] = np.inf
        hp, wp = h // ds, w // ds
        want = a[: hp * ds, : wp * ds].reshape(hp, ds, wp, ds).min(axis=(1, 3))
        np.testing.assert_array_equal(planner._pool_min(a, ds, hp, wp), want)
