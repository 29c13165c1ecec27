import math

import numpy as np
import pytest

from onboard.detection.contour import ContourParams, detect_ellipses_contour
from evaluation.synth_images import tracking_camera_info
from onboard.detection.undistort import Undistorter
from sewerdrone.geometry import project_points
from sewerdrone.messages import Ellipse

from .helpers import assert_close, best_match, draw_ellipse, noisy


@pytest.mark.parametrize("truth", [Ellipse(320.0, 240.0, 100.0, 60.0, 0.5), Ellipse(200.0, 180.0, 45.0, 30.0, -1.0)])
def test_contour_recovers_a_filled_ellipse(truth):
    img = noisy(draw_ellipse(np.full((480, 640), 170, np.uint8), truth, 60), 2.0)
    res = detect_ellipses_contour(img)
    assert res, res.reason
    assert_close(best_match(res.ellipses, truth), truth, center_px=1.5, axis_frac=0.05, angle_rad=0.08)


def test_contour_empty_and_bad_inputs():
    assert "no edges" in detect_ellipses_contour(np.zeros((480, 640), np.uint8)).reason
    with pytest.raises(ValueError, match="gray"):
        detect_ellipses_contour(np.zeros((480, 640), np.int16))
    with pytest.raises(ValueError, match="min_points"):
        ContourParams(min_points=3)


def test_contour_area_range_filters():
    truth = Ellipse(320.0, 240.0, 100.0, 60.0, 0.5)
    img = draw_ellipse(np.full((480, 640), 170, np.uint8), truth, 60)
    res = detect_ellipses_contour(img, params=ContourParams(area_px=(100.0, 1000.0)))
    assert not res and "area" in res.reason


def test_undistorter_maps_fisheye_pixels_to_the_pinhole_image():
    ci = tracking_camera_info()
    und = Undistorter(ci)
    K = und.K_undistorted
    assert K[0, 0] == pytest.approx(0.7 * ci.K[0])
    # A bright dot at a known ray lands where the pinhole camera K puts that ray.
    p = np.array([[0.4, -0.2, 1.0]])
    uv_f, _ = project_points(p, ci.K_matrix(), ci.D_array())
    uv_p, _ = project_points(p, K)
    import cv2

    raw = np.zeros((480, 640), np.uint8)
    cv2.circle(raw, (int(round(uv_f[0, 0] * 16)), int(round(uv_f[0, 1] * 16))), 3 * 16, 255, -1, cv2.LINE_AA, 4)
    out = und.apply(raw)
    ys, xs = np.nonzero(out > 128)
    assert math.hypot(xs.mean() - uv_p[0, 0], ys.mean() - uv_p[0, 1]) < 1.0
    assert und.matches(ci)
    with pytest.raises(ValueError, match="gray"):
        und.apply(np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="focal_scale"):
        Undistorter(ci, focal_scale=0.0)


def test_undistorter_with_a_larger_output_keeps_the_field_of_view():
    ci = tracking_camera_info()
    small = Undistorter(ci)
    big = Undistorter(ci, focal_scale=1.0, size_wh=(914, 686))
    assert big.apply(np.zeros((480, 640), np.uint8)).shape == (686, 914)
    # The same ray lands at the same place relative to the image size.
    p = np.array([[0.5, 0.3, 1.0]])
    uv_s, _ = project_points(p, small.K_undistorted)
    uv_b, _ = project_points(p, big.K_undistorted)
    assert uv_b[0, 0] / 914 == pytest.approx(uv_s[0, 0] / 640, abs=0.01)
    with pytest.raises(ValueError, match="size_wh"):
        Undistorter(ci, size_wh=(4, 4))


@pytest.mark.parametrize("scalar", [False, True], ids=["avx2", "scalar"])
def test_undistorter_kernel_gives_opencvs_fixed_point_pixels(scalar, monkeypatch):
    """The C kernel's remap (issue 18) is cv2.remap of the same fixed-point maps, bit for bit: on the
    tracking camera's maps (also at a larger output size) and on random maps that reach past every edge;
    with its AVX2 gathers (where the CPU has them) and its scalar loop."""
    import cv2

    if scalar:
        monkeypatch.setenv("SEWERDRONE_REMAP_SCALAR", "1")

    from onboard.detection import manhole_native

    if not manhole_native.uses_native():
        pytest.skip(f"C kernel onboard.detection._manhole_c is not built: {manhole_native.why_not_native()}")
    rng = np.random.default_rng(5)
    ci = tracking_camera_info()
    frame = rng.integers(0, 256, (ci.height, ci.width)).astype(np.uint8)
    for und in (Undistorter(ci), Undistorter(ci, focal_scale=1.0, size_wh=(914, 686))):
        assert und._plan is not None
        want = cv2.remap(frame, und._m1, und._m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        np.testing.assert_array_equal(und.apply(frame), want)
    lib = manhole_native.native_lib()
    src = rng.integers(0, 256, (50, 70)).astype(np.uint8)
    mx = rng.uniform(-3, 73, (40, 90)).astype(np.float32)
    my = rng.uniform(-3, 53, (40, 90)).astype(np.float32)
    m1, m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
    plan = manhole_native.remap_plan(m1, m2, src.shape)
    assert 0 < plan.border.size < m2.size  # some pixels at or past an edge, some inside
    want = cv2.remap(src, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    np.testing.assert_array_equal(manhole_native.remap(lib, src, plan), want)
    np.testing.assert_array_equal(manhole_native.remap(lib, np.asfortranarray(src), plan), want)  # any layout
    with pytest.raises(ValueError, match="src"):
        manhole_native.remap(lib, src[:10], plan)
    assert manhole_native.remap_plan(m1, m2, (4096, 2048)) is None  # past 22-bit offsets: OpenCV's
