"""Camera infos and the renderers, checked against the geometry they claim to render."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sewerdrone.geometry import T_map_base, back_project_many, invert_transform, matrix_to_quat_wxyz, project_points, rot_x, rot_z, transform_points
from sewerdrone.messages import DistortionModel
from sewerdrone.errors import SettingsError
from sim.cameras import SKY_GRAY, TRACKING_CALIBRATION, TofRenderer, TrackingRenderer, load_fisheye_calibration, tof_camera_info, tracking_camera_info
from sim.scenario import default_scenario
from sim.world import Ladder, Shaft, World


def _pose(info, position_m, yaw_rad=0.0, roll_rad=0.0) -> np.ndarray:
    q = matrix_to_quat_wxyz(rot_z(yaw_rad) @ rot_x(roll_rad))
    return T_map_base(position_m, q) @ info.T_base_optical_matrix()


# -- camera infos --------------------------------------------------------------------------------


def test_tracking_info_is_the_calibrated_fisheye():
    info = tracking_camera_info(stamp_ns=5)
    assert (info.width, info.height) == (640, 480)
    assert info.distortion_model == DistortionModel.EQUIDISTANT
    assert len(info.D) == 4 and info.D_array() is not None
    assert info.K_matrix()[0, 0] == pytest.approx(273.5)
    assert info.header.stamp_ns == 5
    z_axis = info.T_base_optical_matrix()[:3, 2]  # optical +z in base_link (FLU)
    np.testing.assert_allclose(z_axis, [math.cos(math.pi / 4), 0.0, -math.sin(math.pi / 4)], atol=1e-9)
    assert info.rate_hz == 30.0


def test_calibration_file_errors_name_the_field(tmp_path):
    with pytest.raises(SettingsError, match="not found"):
        load_fisheye_calibration(tmp_path / "none.yaml")
    text = TRACKING_CALIBRATION.read_text()
    broken = tmp_path / "broken.yaml"
    broken.write_text(text.replace("camera_matrix:", "camera_matrx:"))
    with pytest.raises(SettingsError) as e:
        load_fisheye_calibration(broken)
    assert e.value.field.endswith(":camera_matrix")
    cal = load_fisheye_calibration()
    cal["K"][0, 0] = 1.0  # a copy: the cached calibration is untouched
    assert load_fisheye_calibration()["K"][0, 0] == pytest.approx(273.5)


def test_tof_info_points_down():
    info = tof_camera_info(rate_hz=45.0)
    assert (info.width, info.height) == (224, 172)
    assert info.distortion_model == DistortionModel.NONE and info.D_array() is None
    np.testing.assert_allclose(info.T_base_optical_matrix()[:3, 2], [0.0, 0.0, -1.0], atol=1e-9)
    assert (info.depth_min_m, info.depth_max_m) == (0.5, 4.0)
    assert info.rate_hz == 45.0
    with pytest.raises(ValueError, match="rate_hz"):
        tof_camera_info(rate_hz=100.0)


# -- tracking camera -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def world() -> World:
    return default_scenario()


@pytest.fixture(scope="module")
def tracking(world):
    info = tracking_camera_info()
    return info, TrackingRenderer(world, info, noise=False)


def _ring_uv(info, T_map_optical, center_xy, radius_m, n=48):
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.column_stack((center_xy[0] + radius_m * np.cos(ang), center_xy[1] + radius_m * np.sin(ang), np.zeros(n)))
    p_opt = transform_points(invert_transform(T_map_optical), ring)
    uv, front = project_points(p_opt, info.K_matrix(), info.D_array())
    assert front.all()
    return uv


def _sample(img, uv):
    c = np.clip(np.rint(uv[:, 0]).astype(int), 0, img.shape[1] - 1)
    r = np.clip(np.rint(uv[:, 1]).astype(int), 0, img.shape[0] - 1)
    return img[r, c].astype(float)


@pytest.mark.parametrize(
    "position, yaw",
    [((0.0, 0.0, 2.0), 0.0), ((2.0, 0.4, 1.5), 0.2), ((3.0, -0.3, 1.2), -0.3), ((1.5, 1.5, 2.5), -0.6)],
)
def test_rim_appears_where_the_camera_model_projects_it(world, tracking, position, yaw):
    """Forward model: the bright rim of the open shaft lies on project_points(rim circle)."""
    info, renderer = tracking
    shaft = world.shafts[0]
    T = _pose(info, position, yaw)
    img = renderer.render(T)
    assert img.shape == (480, 640) and img.dtype == np.uint8
    r0, rim = shaft.opening_radius_m, shaft.rim_width_m
    on_rim = _sample(img, _ring_uv(info, T, shaft.center_xy_m, r0 + rim / 2))
    inside = _sample(img, _ring_uv(info, T, shaft.center_xy_m, 0.5 * r0))
    outside = _sample(img, _ring_uv(info, T, shaft.center_xy_m, r0 + rim + 0.07))
    assert np.all(on_rim > 150)
    assert np.all(on_rim > inside + 40)
    assert np.all(on_rim > outside + 25)
    assert np.median(inside) < 90  # the hole is dark
    # The check can fail: the same ring 8 px off (a small calibration error) misses the rim.
    off = _sample(img, _ring_uv(info, T, shaft.center_xy_m, r0 + rim / 2) + [0.0, 8.0])
    assert np.mean(off > 150) < 0.8


def test_ladder_and_wall_inside_the_opening(world, tracking):
    """Looking into the shaft from above: the ladder (at +y) is lit brighter than the wall."""
    info, renderer = tracking
    (cx, cy), T = world.shafts[0].center_xy_m, _pose(info, (3.5, 0.0, 0.8))
    img = renderer.render(T)
    pts = np.array([[cx, cy + 0.20, -0.3], [cx + 0.30, cy, -0.3], [cx, cy, -world.shafts[0].depth_m]])
    uv, front = project_points(transform_points(invert_transform(T), pts), info.K_matrix(), info.D_array())
    assert front.all() and np.all((uv >= 0) & (uv < [640, 480]))
    ladder, wall, _floor = _sample(img, uv)
    assert ladder > wall + 20
    assert wall > 30  # the upper wall is lit, not black


def test_closed_cover_is_not_a_hole(world, tracking):
    info, renderer = tracking
    cover = next(d for d in world.distractors if d.kind == "closed_cover")
    T = _pose(info, (0.5, -1.0, 1.8))
    img = renderer.render(T)
    inside = _sample(img, _ring_uv(info, T, cover.center_xy_m, 0.3 * cover.diameter_m / 2))
    assert np.median(inside) > 60  # cast iron lid, not a dark shaft


def test_sky_above_the_horizon_ground_below(tracking):
    info, renderer = tracking
    img = renderer.render(_pose(info, (0.0, 0.0, 2.0)))
    assert img[0, 0] == SKY_GRAY and img[0, 639] == SKY_GRAY
    assert abs(int(img[470, 320]) - SKY_GRAY) > 40


def test_noise_is_seeded_and_small(world):
    info = tracking_camera_info()
    T = _pose(info, (0.0, 0.0, 2.0))
    a = TrackingRenderer(world, info, seed=4).render(T)
    b = TrackingRenderer(world, info, seed=4).render(T)
    clean = TrackingRenderer(world, info, noise=False).render(T)
    np.testing.assert_array_equal(a, b)
    diff = a.astype(float) - clean
    assert 1.0 < diff.std() < 5.0
    assert abs(diff.mean()) < 0.5


def test_exposure_and_motion_blur(tracking):
    info, renderer = tracking
    T = _pose(info, (0.0, 0.0, 2.0))
    base = renderer.render(T).astype(float)
    dark = renderer.render(T, exposure=0.5).astype(float)
    assert dark.mean() == pytest.approx(0.5 * base.mean(), rel=0.03)
    blurred = renderer.render(T, motion_blur_px=9).astype(float)
    assert np.abs(np.diff(blurred, axis=1)).mean() < 0.6 * np.abs(np.diff(base, axis=1)).mean()
    with pytest.raises(ValueError, match="exposure"):
        renderer.render(T, exposure=-1.0)
    with pytest.raises(ValueError, match="T_map_optical"):
        renderer.render(np.eye(3))


def test_inside_the_shaft_sees_a_dark_wall(world, tracking):
    info, renderer = tracking
    shaft = world.shafts[0]
    img = renderer.render(_pose(info, (shaft.center_xy_m[0], shaft.center_xy_m[1], -1.5)))
    assert img.shape == (480, 640)
    assert img.mean() < 80


# -- ToF camera ----------------------------------------------------------------------------------

SHAFT_XY = (3.0, 0.0)


@pytest.fixture(scope="module")
def tof_world() -> World:
    return World(shafts=(Shaft("s", SHAFT_XY, 3.0, ((0.0, 0.30),), Ladder(bearing_rad=0.0), water_depth_m=0.05),))


@pytest.fixture(scope="module")
def tof_info():
    return tof_camera_info()


def _points_map(info, T, depth):
    """Back-project a depth image (optical z) to map points (M, 3) of its valid pixels."""
    K = info.K_matrix()
    v, u = np.nonzero(np.isfinite(depth))
    z = depth[v, u].astype(float)
    p_opt = np.column_stack(((u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z))
    return transform_points(T, p_opt)


def test_centre_depth_is_the_floor_below_the_axis(tof_world, tof_info):
    T = _pose(tof_info, (SHAFT_XY[0], SHAFT_XY[1], 0.5))
    cam_z = T[2, 3]
    expected = cam_z - (-3.0 + 0.05)
    exact = TofRenderer(tof_world, tof_info, noise=False).render(T)
    assert exact.shape == (172, 224) and exact.dtype == np.float32
    assert exact[85, 111] == pytest.approx(expected, abs=1e-3)
    assert exact[86, 112] == pytest.approx(expected, abs=1e-3)
    noisy = TofRenderer(tof_world, tof_info, seed=1).render(T)
    centre = noisy[80:92, 106:118]
    assert np.nanmedian(centre) == pytest.approx(expected, abs=0.01)
    sigma = 0.01 + 0.005 * expected
    assert 0.5 * sigma < np.nanstd(centre) < 2.0 * sigma


def test_wall_pixels_lie_at_the_shaft_radius_and_the_ladder_on_its_bearing(tof_world, tof_info):
    T = _pose(tof_info, (SHAFT_XY[0], SHAFT_XY[1], -0.4), yaw_rad=0.7)
    depth = TofRenderer(tof_world, tof_info, noise=False).render(T)
    p = _points_map(tof_info, T, depth)
    above_floor = p[:, 2] > -3.0 + 0.05 + 0.02
    dx, dy = p[:, 0] - SHAFT_XY[0], p[:, 1] - SHAFT_XY[1]
    r = np.hypot(dx, dy)
    on_wall = above_floor & (r > 0.295)
    assert on_wall.sum() > 500
    np.testing.assert_allclose(r[on_wall], 0.30, atol=2e-3)
    # Nearer than the wall: only the ladder, on its bearing (0 rad, +x) and within its slab.
    lad = above_floor & (r < 0.295)
    assert lad.sum() > 100
    bearing = np.arctan2(dy[lad], dx[lad])
    assert np.all(np.abs(bearing) < 0.5)
    assert np.all(dx[lad] >= 0.30 - 0.10 - 2e-3)
    assert np.all(np.abs(dy[lad]) <= 0.07 + 2e-3)


def test_ground_depth_matches_back_projection_when_tilted(tof_world, tof_info):
    T = _pose(tof_info, (0.0, 0.0, 1.5), yaw_rad=0.4, roll_rad=0.25)
    depth = TofRenderer(tof_world, tof_info, noise=False).render(T)
    uv = np.array([[10.0, 10.0], [111.0, 85.0], [200.0, 150.0], [50.0, 160.0]])
    hits = back_project_many(uv, tof_info.K_matrix(), T, 0.0)
    for (u, v), hit in zip(uv, hits):
        z_opt = transform_points(invert_transform(T), hit.point_map_m)[2]
        assert depth[int(v), int(u)] == pytest.approx(z_opt, abs=1e-3)


@pytest.mark.parametrize("height_m, all_invalid", [(5.0, True), (0.45, True), (2.0, False)])
def test_invalid_outside_the_range(tof_world, tof_info, height_m, all_invalid):
    depth = TofRenderer(tof_world, tof_info, seed=2).render(_pose(tof_info, (0.0, 0.0, height_m)))
    if all_invalid:
        assert np.isnan(depth).all()
    else:
        assert np.isfinite(depth).mean() > 0.99


@pytest.mark.parametrize("position", [(3.0, 0.0, 1.0), (3.05, 0.02, -1.0), (2.6, 0.1, 0.8)])
def test_noisy_depths_stay_in_range(tof_world, tof_info, position):
    depth = TofRenderer(tof_world, tof_info, seed=3).render(_pose(tof_info, position))
    finite = depth[np.isfinite(depth)]
    assert finite.size > 100
    assert finite.min() >= 0.5 and finite.max() <= 4.0


def test_flying_pixels_at_depth_edges(tof_world, tof_info):
    """Looking past the opening's edge: some edge pixels are dropped, some hold mixed depths."""
    T = _pose(tof_info, (2.6, 0.0, 0.8))
    clean = TofRenderer(tof_world, tof_info, noise=False).render(T)
    noisy = TofRenderer(tof_world, tof_info, seed=5).render(T)
    lost = np.isfinite(clean) & np.isnan(noisy)
    assert lost.sum() > 10
    street = float(np.nanmin(clean))
    between = np.isfinite(noisy) & (noisy > street + 0.3) & (np.abs(noisy - clean) > 0.3)
    assert between.sum() > 3


def test_dropout(tof_world, tof_info):
    T = _pose(tof_info, (0.0, 0.0, 2.0))
    assert TofRenderer(tof_world, tof_info, dropout_prob=1.0).render(T) is None
    never = TofRenderer(tof_world, tof_info, dropout_prob=0.0)
    assert all(never.render(T) is not None for _ in range(20))
    a = TofRenderer(tof_world, tof_info, seed=9, dropout_prob=0.5)
    b = TofRenderer(tof_world, tof_info, seed=9, dropout_prob=0.5)
    da = [a.render(T) is None for _ in range(60)]
    db = [b.render(T) is None for _ in range(60)]
    assert da == db
    assert 15 < sum(da) < 45
    with pytest.raises(ValueError, match="dropout_prob"):
        TofRenderer(tof_world, tof_info, dropout_prob=2.0)


# -- tracking camera: the shortcuts of the fast path give the exact image --------------------------


@pytest.mark.parametrize(
    "position, yaw, roll",
    [((0.0, 0.0, 2.0), 0.0, 0.0), ((2.5, 0.3, 1.0), 0.1, 0.0), ((3.6, -0.2, 0.6), 0.0, 0.3), ((1.0, 2.0, 2.5), -0.8, -0.4), ((4.0, 0.0, 0.4), 0.0, 0.0)],
)
def test_hole_boxes_hold_every_pixel_of_the_opening(world, tracking, position, yaw, roll):
    """Examining only the projected box of each opening renders what examining every pixel does."""
    info, renderer = tracking
    T = _pose(info, position, yaw, roll)
    boxed = renderer.render(T)
    full = TrackingRenderer(world, info, noise=False)
    full._hole_box_list = lambda R, t, r0, r1: [(r0, r1, 0, full.width)] * len(world.shafts)  # the whole ground band
    everything = full.render(T)
    assert np.count_nonzero(boxed != everything) == 0
    # and the check can fail: a box that misses part of the opening changes the image
    cx, cy = world.shafts[0].center_xy_m
    if math.dist(position[:2], (cx, cy)) < 1.5:
        cut = TrackingRenderer(world, info, noise=False)
        real = cut._hole_box_list
        cut._hole_box_list = lambda R, t, r0, r1: [None if b is None else (b[0], (b[0] + b[1]) // 2, b[2], b[3]) for b in real(R, t, r0, r1)]
        assert np.count_nonzero(cut.render(T) != everything) > 100


def test_the_boxes_of_all_openings_at_once_are_those_of_one_at_a_time(world, tracking):
    """One projection of every opening's ring per frame gives each opening's own box."""
    info, renderer = tracking
    rng = np.random.default_rng(3)
    kinds = set()
    for _ in range(400):
        p = (rng.uniform(-2, 9), rng.uniform(-4, 5), rng.uniform(0.1, 4.0))
        T = _pose(info, p, rng.uniform(-math.pi, math.pi), rng.uniform(-0.3, 0.3))
        R, t = T[:3, :3], T[:3, 3]
        one = [renderer._hole_box(i, R, t, 8, 472) for i in range(len(world.shafts))]
        assert renderer._hole_box_list(R, t, 8, 472) == one
        kinds.update("none" if b is None else ("band" if b == (8, 472, 0, 640) else "box") for b in one)
    assert kinds == {"none", "band", "box"}  # every branch was compared


@pytest.mark.parametrize("pitch_up_rad, roll_rad", [(0.0, 0.0), (0.9, 0.0), (0.6, 1.0), (0.3, -1.4)])
def test_sky_exactly_where_rays_point_above_the_horizon(tracking, pitch_up_rad, roll_rad):
    """Rows without ground are skipped: pixels whose ray rises are sky, the others see the street."""
    info, renderer = tracking
    q = matrix_to_quat_wxyz(rot_x(roll_rad) @ np.array([[math.cos(pitch_up_rad), 0, -math.sin(pitch_up_rad)], [0, 1, 0], [math.sin(pitch_up_rad), 0, math.cos(pitch_up_rad)]]))
    T = T_map_base((0.0, 0.0, 2.0), q) @ info.T_base_optical_matrix()
    img = renderer.render(T)
    u, v = np.meshgrid(np.arange(640.0), np.arange(480.0))
    from sewerdrone.geometry import pixel_rays

    rays = pixel_rays(np.column_stack((u.ravel(), v.ravel())), info.K_matrix(), info.D_array())
    z_map = (rays @ T[:3, :3].T)[:, 2].reshape(480, 640)
    up, down = z_map > 1e-3, z_map < -0.05
    assert up.any() and down.any()
    assert np.all(img[up] == SKY_GRAY)
    assert np.mean(img[down] != SKY_GRAY) > 0.99


def test_looking_straight_up_is_all_sky(tracking):
    _, renderer = tracking
    T = np.eye(4)
    T[2, 3] = 2.0  # optical z = map z: every ray rises
    assert np.all(renderer.render(T) == SKY_GRAY)
    T[:3, :3] = rot_x(math.pi)  # straight down: no sky at all
    assert np.mean(renderer.render(T) == SKY_GRAY) < 0.01
