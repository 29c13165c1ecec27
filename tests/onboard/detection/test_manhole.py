import math

import numpy as np
import pytest

from onboard.detection.conics import ellipse_from_points, ellipse_to_conic, conic_to_ellipse
from onboard.detection.manhole import (
    ManholeParams,
    detect_manholes,
    ellipse_on_ground,
    filter_manholes,
    true_center_px,
)
from evaluation.synth_images import disc_truth, marked_street, pose_T_map_optical, tracking_camera_info
from onboard.detection.undistort import Undistorter
from sewerdrone.geometry import project_points, transform_points, invert_transform
from sewerdrone.messages import Ellipse
from sim.cameras import TrackingRenderer
from sim.world import DiscMarking, RectMarking


@pytest.fixture(scope="module")
def cam():
    ci = tracking_camera_info()

    def render(markings, T, seed=0):
        """The simulator's frame of a plain street with ``markings`` seen from ``T``."""
        return TrackingRenderer(marked_street(markings, seed=seed), ci, seed=seed).render(T)

    return ci, Undistorter(ci), render


def test_conic_round_trip():
    e = Ellipse(123.4, 56.7, 40.0, 22.0, 0.7)
    back = conic_to_ellipse(ellipse_to_conic(e))
    assert back
    assert (back.cx, back.cy, back.a, back.b) == pytest.approx((123.4, 56.7, 40.0, 22.0))
    assert back.angle_rad == pytest.approx(0.7)
    assert conic_to_ellipse(-3.0 * ellipse_to_conic(e)).a == pytest.approx(40.0)


def test_hyperbola_is_not_an_ellipse():
    C = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    r = conic_to_ellipse(C)
    assert not r and "not an ellipse" in r.reason


@pytest.mark.parametrize("pos, yaw", [((-2.0, 0.3, 2.0), 0.0), ((-1.2, -1.0, 2.0), 0.4), ((-3.5, 1.4, 2.0), -0.3)])
def test_true_center_matches_the_exact_projection_and_the_ellipse_centre_does_not(cam, pos, yaw):
    ci, und, _ = cam
    T = pose_T_map_optical(ci, pos, yaw)
    K = und.K_undistorted
    # The exact ellipse: project many points of the 0.7 m circle into the pinhole image and fit.
    t = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    circle = np.column_stack((0.35 * np.cos(t), 0.35 * np.sin(t), np.zeros_like(t)))
    uv, ok = project_points(transform_points(invert_transform(T), circle), K)
    assert ok.all()
    ell = ellipse_from_points(uv)
    exact, _ = project_points(transform_points(invert_transform(T), np.zeros((1, 3))), K)
    exact = exact[0]
    g = ellipse_on_ground(ell, K, T)
    assert g
    assert math.hypot(g.center_px[0] - exact[0], g.center_px[1] - exact[1]) < 0.01  # ≪ 1 px
    pole = true_center_px(ell, K, T)
    assert math.hypot(pole[0] - exact[0], pole[1] - exact[1]) < 0.01
    assert g.center_map_m[:2] == pytest.approx((0.0, 0.0), abs=1e-6)
    assert g.diameter_m == pytest.approx(0.7, abs=1e-6)
    assert g.circularity == pytest.approx(1.0, abs=1e-6)
    # The ellipse's own centre is off by a good fraction of a pixel or more.
    assert math.hypot(ell.cx_px - exact[0], ell.cy_px - exact[1]) > 0.3


def test_synth_truth_agrees_with_projection(cam):
    ci, und, _ = cam
    T = pose_T_map_optical(ci, (-2.0, 0.0, 2.0))
    e, c = disc_truth((0.0, 0.0), 0.7, und.K_undistorted, T)
    exact, _ = project_points(transform_points(invert_transform(T), np.zeros((1, 3))), und.K_undistorted)
    assert c == pytest.approx(tuple(exact[0]), abs=1e-6)
    assert e.cy_px > c[1] + 1.0  # perspective: the near half looks bigger, the ellipse centre lies nearer (lower)


@pytest.mark.parametrize("diameter, keep", [(0.6, True), (0.7, True), (0.8, True), (0.3, False), (1.5, False)])
def test_metric_filter_by_diameter_on_the_ground(cam, diameter, keep):
    ci, und, _ = cam
    T = pose_T_map_optical(ci, (-2.5, 0.4, 2.0), 0.1)
    e, _ = disc_truth((0.0, 0.0), diameter, und.K_undistorted, T)
    manholes, rejections = filter_manholes([Ellipse(e.cx_px, e.cy_px, e.a_px, e.b_px, e.angle_rad, 0.9)], und.K_undistorted, T)
    assert (len(manholes) == 1) == keep, rejections
    if keep:
        m = manholes[0]
        assert m.diameter_m == pytest.approx(diameter, abs=1e-6)
        assert m.center_map_m[:2] == pytest.approx((0.0, 0.0), abs=1e-6)
        assert m.track_id == 0
    else:
        assert "diameter" in rejections[0]


def test_metric_filter_rejects_a_non_circle_and_the_sky(cam):
    ci, und, _ = cam
    T = pose_T_map_optical(ci, (-2.5, 0.0, 2.0))
    e, _ = disc_truth((0.0, 0.0), 0.7, und.K_undistorted, T)
    # Same image size, but round in the image: on the ground it is stretched along the view.
    round_img = Ellipse(e.cx_px, e.cy_px, e.a_px, e.a_px * 0.98, 0.0, 0.9)
    sky = Ellipse(320.0, 10.0, 30.0, 20.0, 0.0, 0.9)  # above the horizon
    manholes, rej = filter_manholes([round_img, sky], und.K_undistorted, T)
    assert manholes == ()
    assert "not a circle" in rej[0]
    assert "horizon" in rej[1]


def test_concentric_duplicates_keep_the_best(cam):
    ci, und, _ = cam
    T = pose_T_map_optical(ci, (-2.0, 0.0, 2.0))
    inner, _ = disc_truth((0.0, 0.0), 0.62, und.K_undistorted, T)
    outer, _ = disc_truth((0.0, 0.0), 0.76, und.K_undistorted, T)
    far, _ = disc_truth((1.2, 0.9), 0.7, und.K_undistorted, T)
    cands = [
        Ellipse(inner.cx_px, inner.cy_px, inner.a_px, inner.b_px, inner.angle_rad, 0.85),
        Ellipse(outer.cx_px, outer.cy_px, outer.a_px, outer.b_px, outer.angle_rad, 0.95),
        Ellipse(far.cx_px, far.cy_px, far.a_px, far.b_px, far.angle_rad, 0.8),
    ]
    manholes, rej = filter_manholes(cands, und.K_undistorted, T)
    assert len(manholes) == 2
    assert manholes[0].diameter_m == pytest.approx(0.76, abs=1e-6)
    assert any("duplicate" in r for r in rej)


def test_detect_manholes_end_to_end_on_a_rendered_frame(cam):
    ci, und, render = cam
    T = pose_T_map_optical(ci, (-2.2, 0.5, 2.0), 0.15)
    markings = (
        RectMarking((0.9, 0.0), (0.5, 0.3), 90.0, yaw_rad=0.3),
        DiscMarking((0.0, 0.0), 0.7, 60.0), DiscMarking((0.8, -1.3), 0.3, 70.0), DiscMarking((1.2, 1.6), 1.5, 110.0),
    )
    frame = render(markings, T, seed=0)
    for algorithm in ("aamed", "contour"):
        res = detect_manholes(frame, ci, T, algorithm=algorithm, undistorter=und)
        assert res, (algorithm, res.reason, res.rejections)
        assert len(res.manholes) == 1, res.manholes
        m = res.manholes[0]
        assert math.hypot(*m.center_map_m[:2]) < 0.03, (algorithm, m.center_map_m)
        assert m.diameter_m == pytest.approx(0.7, abs=0.05)
        _, c_exact = disc_truth((0.0, 0.0), 0.7, und.K_undistorted, T)
        assert math.hypot(m.center_px[0] - c_exact[0], m.center_px[1] - c_exact[1]) < 1.0
        assert res.K_undistorted.shape == (3, 3)


def test_detect_manholes_on_empty_ground_gives_a_reason(cam):
    ci, und, render = cam
    T = pose_T_map_optical(ci, (-2.0, 0.0, 2.0))
    frame = render((), T, seed=1)
    res = detect_manholes(frame, ci, T, undistorter=und)
    assert not res
    assert res.reason


def test_detect_manholes_all_black(cam):
    ci, und, _ = cam
    res = detect_manholes(np.zeros((480, 640), np.uint8), ci, np.eye(4), undistorter=und)
    assert not res and "no ellipse" in res.reason


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"frame": np.zeros((480, 640), np.float32)}, "frame"),
        ({"frame": np.zeros((240, 320), np.uint8)}, "frame"),
        ({"T_map_optical": np.eye(3)}, "T_map_optical"),
        ({"algorithm": "hough"}, "algorithm"),
        ({"camera_info": "tracking"}, "camera_info"),
    ],
)
def test_detect_manholes_bad_arguments(cam, kwargs, word):
    ci, und, _ = cam
    args = {"frame": np.zeros((480, 640), np.uint8), "camera_info": ci, "T_map_optical": np.eye(4)}
    algorithm = kwargs.pop("algorithm", "aamed")
    args.update(kwargs)
    with pytest.raises(ValueError, match=word):
        detect_manholes(args["frame"], args["camera_info"], args["T_map_optical"], algorithm=algorithm, undistorter=und)


def test_params_validate():
    with pytest.raises(ValueError, match="diameter_m"):
        ManholeParams(diameter_m=(0.8, 0.6))


def test_ground_mask_and_aamed_mask(cam):
    from onboard.detection.aamed import detect_ellipses
    from onboard.detection.manhole import ground_mask

    ci, und, render = cam
    T = pose_T_map_optical(ci, (-2.2, 0.0, 2.0))
    mask = ground_mask(und, T, 6.0)
    assert mask.shape == (480, 640)
    assert mask[470, 320] and not mask[5, 320]  # near ground in, sky out
    e, _ = disc_truth((0.0, 0.0), 0.7, und.K_undistorted, T)
    assert mask[int(e.cy_px), int(e.cx_px)]
    frame = render((DiscMarking((0.0, 0.0), 0.7, 60.0),), T, seed=2)
    img = und.apply(frame)
    assert detect_ellipses(img, mask=mask)
    assert not detect_ellipses(img, mask=np.zeros_like(mask))
    with pytest.raises(ValueError, match="mask"):
        detect_ellipses(img, mask=mask[:10])
    res = detect_manholes(frame, ci, T, undistorter=und, params=ManholeParams(max_range_m=6.0))
    assert len(res.manholes) == 1


# -- the manhole filter's cheaper forms give the definitions' results (issue 18) ----------------------


def _interior_ratio_by_definition(image, e):
    """The darkness ratio as its docstring defines it, one region at a time with np.median."""
    h, w = image.shape
    t = np.linspace(0, 2 * np.pi, 64, endpoint=False)[None, :]
    c, s = math.cos(e.angle_rad), math.sin(e.angle_rad)

    def median(rho):
        x = rho[:, None] * e.a_px * np.cos(t)
        y = rho[:, None] * e.b_px * np.sin(t)
        u = np.rint(e.cx_px + c * x - s * y).astype(np.intp).ravel()
        v = np.rint(e.cy_px + s * x + c * y).astype(np.intp).ravel()
        ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        return math.nan if ok.sum() < 0.5 * len(u) else float(np.median(image[v[ok], u[ok]]))

    inside = median(np.sqrt(np.linspace(0.0, 0.36, 8)))
    band = max(median(np.linspace(0.8, 0.95, 4)), median(np.linspace(1.05, 1.25, 4)))
    return inside / max(band, 1.0)


def _ratio_cases(seed=7):
    """A noisy image with dark-filled ellipses, and ellipses inside it, across its border and outside."""
    import cv2

    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (480, 640)).astype(np.uint8)
    ellipses = []
    for k in range(300):  # inside, across the border (some regions off the image: NaN), wholly outside
        a = float(rng.uniform(2, 150))
        e = Ellipse(float(rng.uniform(-100, 740)), float(rng.uniform(-100, 580)), a, a * float(rng.uniform(0.1, 1.0)),
                    float(rng.uniform(-3.2, 3.2)), 0.5)
        ellipses.append(e)
        if k % 3 == 0:  # dark inside like a shaft: ratios well below 1 as well as near it
            cv2.ellipse(image, (round(e.cx_px), round(e.cy_px)), (round(0.7 * e.a_px), round(0.7 * e.b_px)),
                        math.degrees(e.angle_rad), 0, 360, int(rng.integers(0, 40)), -1)
    ellipses.append(Ellipse(320.0, 240.0, 0.4, 0.3, 0.0, 0.5))  # sub-pixel: every sample on one pixel
    return image, ellipses


def _geo(ellipses):
    return np.array([(e.cx_px, e.cy_px, e.a_px, e.b_px, math.cos(e.angle_rad), math.sin(e.angle_rad)) for e in ellipses])


def test_interior_ratios_in_one_pass_equal_the_per_region_medians():
    from onboard.detection import manhole
    from onboard.detection.manhole import interior_ratio, interior_ratios

    image, ellipses = _ratio_cases()
    want = np.array([_interior_ratio_by_definition(image, e) for e in ellipses])
    assert np.isnan(want).sum() > 10 and (want < 0.5).sum() > 10  # the set covers both cases
    # bit for bit, NaN where the definition gives NaN: as called (the kernel when built), and the NumPy path
    np.testing.assert_array_equal(interior_ratios(image, ellipses), want)
    np.testing.assert_array_equal(manhole._interior_ratios_numpy(image, _geo(ellipses)), want)
    for e, r in zip(ellipses[:20], want[:20]):
        assert interior_ratio(image, e) == r or (math.isnan(r) and math.isnan(interior_ratio(image, e)))
    assert interior_ratios(image, []).shape == (0,)
    with pytest.raises(ValueError, match="image"):
        interior_ratios(image.astype(float), ellipses[:1])


def test_interior_ratios_kernel_reads_what_numpy_reads():
    from onboard.detection import manhole, manhole_native

    if not manhole.uses_native():
        pytest.skip(f"C kernel onboard.detection._manhole_c is not built: {manhole.why_not_native()}")
    lib = manhole_native.native_lib()

    def kernel(image, geo):
        return manhole_native.interior_ratios(lib, image, geo, manhole._RING_RHO, *manhole._RING_RADII, manhole._RING_COS, manhole._RING_SIN)

    for seed in (1, 2):
        image, ellipses = _ratio_cases(seed)
        geo = _geo(ellipses)
        np.testing.assert_array_equal(kernel(image, geo), manhole._interior_ratios_numpy(image, geo))
        # a view with a row stride (a crop) reads the crop's pixels
        crop = image[40:400, 30:600]
        np.testing.assert_array_equal(kernel(crop, geo), manhole._interior_ratios_numpy(np.ascontiguousarray(crop), geo))


def test_closed_form_conic_parameters_match_an_eigendecomposition():
    rng = np.random.default_rng(3)
    for _ in range(500):
        a = float(rng.uniform(0.5, 300))
        e = Ellipse(float(rng.uniform(-500, 1000)), float(rng.uniform(-500, 1000)), a, a * float(rng.uniform(0.002, 1.0)),
                    float(rng.uniform(-3, 3)), 1.0)
        C = ellipse_to_conic(e)
        C = C / np.abs(C).max() * float(rng.choice([-1.0, 1.0]))  # as the ground test scales it, either sign
        g = conic_to_ellipse(C)
        # the reference: LAPACK's solve and eigh
        M = C[:2, :2] * np.sign(np.trace(C[:2, :2]))
        d = C[:2, 2] * np.sign(np.trace(C[:2, :2]))
        centre = np.linalg.solve(M, -d)
        f0 = C[2, 2] * np.sign(np.trace(C[:2, :2])) + d @ centre
        w = np.linalg.eigh(M)[0]
        assert (g.cx, g.cy) == pytest.approx(tuple(centre), rel=1e-9, abs=1e-9)
        assert (g.a, g.b) == pytest.approx((math.sqrt(-f0 / w[0]), math.sqrt(-f0 / w[1])), rel=1e-6)
        assert (g.a, g.b) == pytest.approx((e.a_px, e.b_px), rel=1e-6)  # and the ellipse it came from
        if e.b_px < 0.99 * e.a_px:
            assert abs((g.angle_rad - e.angle_rad + math.pi / 2) % math.pi - math.pi / 2) < 1e-6


def test_plane_homography_is_K_times_the_inverse_pose(cam):
    from onboard.detection.conics import plane_homography

    ci, und, _ = cam
    for pos, yaw, z in (((-2.0, 0.3, 2.0), 0.0, 0.0), ((4.0, -1.0, 1.2), 2.5, 0.3)):
        T = pose_T_map_optical(ci, pos, yaw)
        Ti = invert_transform(T)
        want = und.K_undistorted @ np.column_stack((Ti[:3, 0], Ti[:3, 1], z * Ti[:3, 2] + Ti[:3, 3]))
        np.testing.assert_allclose(plane_homography(und.K_undistorted, T, z), want, rtol=1e-12, atol=1e-9)
    with pytest.raises(ValueError, match="T_map_optical"):
        plane_homography(und.K_undistorted, np.eye(3))
