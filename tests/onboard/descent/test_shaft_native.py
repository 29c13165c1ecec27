"""The shaft fit's C kernel (onboard/descent/native/shaft.c) fits what its NumPy path fits.

Every frame is fitted twice, with the kernel and with NumPy alone (``_estimate_shaft(..., lib=None)``):
the same decisions (ok, every reason, every slab's points, inliers and coverage, ladder or not) and the
same numbers to rounding (1e-9 m; in practice 1e-15). Frames: the benchmark's randomized shafts
(:func:`evaluation.bench_descent.random_frame`: radius 0.3–0.4 m, necks, ladders, any yaw, 4.5–8 m
deep), the tests' shafts seen from the street, with holes punched into the depth image, and with other
parameters.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from evaluation.scenes import ShaftScene
from onboard.descent import ShaftParams
from onboard.descent import shaft

pytestmark = pytest.mark.skipif(not shaft.uses_native(), reason=f"C kernel onboard.descent._shaft_c is not built: {shaft.why_not_native()}")

TOL_M = 1e-9


def _close(a, b) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and np.array_equal(np.isnan(a), np.isnan(b)) and bool(np.all(np.abs(a - b)[~np.isnan(a)] <= TOL_M))


def _assert_same_fit(a, b, what: str) -> None:
    assert (a.ok, a.reason, a.n_points) == (b.ok, b.reason, b.n_points), what
    assert _close(a.axis_xy_m, b.axis_xy_m) and _close(a.offset_m, b.offset_m), what
    assert _close(a.radius_m, b.radius_m) and a.inlier_fraction == b.inlier_fraction, what
    assert (a.ladder_bearing_rad is None) == (b.ladder_bearing_rad is None), what
    if a.ladder_bearing_rad is not None:
        assert _close(a.ladder_bearing_rad, b.ladder_bearing_rad) and _close(a.ladder_inset_m, b.ladder_inset_m), what
    assert len(a.slabs) == len(b.slabs), what
    for sa, sb in zip(a.slabs, b.slabs):
        assert (sa.ok, sa.reason, sa.n_points, sa.inlier_fraction, sa.coverage) == (
            sb.ok, sb.reason, sb.n_points, sb.inlier_fraction, sb.coverage), what
        assert (sa.z_lo_m, sa.z_hi_m) == (sb.z_lo_m, sb.z_hi_m), what
        assert _close(sa.center_xy_m, sb.center_xy_m) and _close(sa.radius_m, sb.radius_m), what


def _both(depth, info, T, params=ShaftParams()):
    lib = shaft._native_lib()
    assert lib is not None
    return (shaft._estimate_shaft(depth, info, T, params, 0, lib), shaft._estimate_shaft(depth, info, T, params, 0, None))


@pytest.fixture(scope="module")
def bench_frames(info):
    from evaluation.bench_descent import random_frame

    rng = np.random.default_rng(0)  # the first frames of `sewerdrone bench descent`
    return [random_frame(rng, info)[3:] for _ in range(40)]


def test_the_benchmarks_frames_fit_the_same(info, bench_frames):
    fitted = 0
    for i, (T, depth) in enumerate(bench_frames):
        a, b = _both(depth, info, T)
        _assert_same_fit(a, b, f"frame {i}")
        fitted += bool(a)
        # the kernel decided the frame itself (no hand-back to NumPy: that would cost the speed)
        assert shaft._fit_frame(depth, info, T, ShaftParams(), 0, shaft._native_lib(), 0.0) is not None, f"frame {i}"
    assert fitted >= 30  # the comparison covered fits, not only refusals


@pytest.mark.parametrize("kw", [dict(stride_px=1), dict(stride_px=3), dict(tilt_min_span_m=0.0), dict(seed=5),
                                dict(max_normal_z=0.3, slab_m=0.3), dict(ransac_hypotheses=17, huber_m=0.005),
                                # refinements that diverge (ill-conditioned): handed to NumPy
                                dict(radius_range_m=(0.3, 0.5), inlier_m=0.03, ransac_hypotheses=17)])
def test_other_parameters_fit_the_same(info, bench_frames, kw):
    p = ShaftParams(**kw)
    for i, (T, depth) in enumerate(bench_frames[::2]):
        a, b = _both(depth, info, T, p)
        _assert_same_fit(a, b, f"frame {2 * i}, {kw}")


def test_holes_and_bad_pixels_fit_the_same(info, bench_frames):
    g = np.random.default_rng(3)
    for i, (T, depth) in enumerate(bench_frames[:10]):
        d = depth.copy()
        d[g.random(d.shape) < 0.1] = np.nan
        d[g.random(d.shape) < 0.02] = 0.0
        d[g.random(d.shape) < 0.01] = 9.0  # beyond the camera's range
        a, b = _both(d, info, T)
        _assert_same_fit(a, b, f"frame {i} with holes")
        # a float64 and a non-contiguous image are the same frame
        _assert_same_fit(_both(d.astype(np.float64), info, T)[0], b, f"frame {i} as float64")
        wide = np.zeros((d.shape[0], d.shape[1] * 2), np.float32)
        wide[:, ::2] = d
        _assert_same_fit(_both(wide[:, ::2], info, T)[0], b, f"frame {i} strided")


@pytest.mark.parametrize("z_m", [2.0, -1.2, -3.0])
def test_the_tests_shafts_fit_the_same(info, render, z_m):
    scene = ShaftScene(axis_xy_m=(1.5, -0.7), radius_nodes=((0.0, 0.3), (-1.0, 0.3), (-1.6, 0.5), (-6.0, 0.5)),
                       depth_m=6.0, ladder_bearing_rad=0.4)
    for seed in (11, 12):
        depth, T = render(scene, (1.55, -0.72, z_m), seed=seed, yaw_rad=0.3 * seed)
        a, b = _both(depth, info, T)
        _assert_same_fit(a, b, f"z {z_m}, seed {seed}")


def test_the_wall_points_are_numpys(info, bench_frames):
    """The back-projected wall points themselves: the same points, to an ulp (bit for bit where NumPy's
    matmul runs OpenBLAS's fused multiply-add kernel)."""
    from onboard.descent.planner import _check_inputs

    p = ShaftParams()
    for T, depth in bench_frames[:10]:
        d, K, Tm, _ = _check_inputs(depth, info, T)
        pa, na = shaft._wall_points_native(shaft._native_lib(), d, K, Tm, info.depth_min_m, info.depth_max_m, p)
        pb, nb = shaft._wall_points(d, K, Tm, info.depth_min_m, info.depth_max_m, p)
        assert na == nb and pa.shape == pb.shape and len(pa) > 100
        np.testing.assert_allclose(pa, pb, rtol=0, atol=1e-12)


def test_an_ill_conditioned_refinement_is_left_to_numpy():
    """Points on a 3° arc: the circle's centre and radius are nearly one direction in the normal
    equations (condition number far above 1e6), where the order of a sum moves the result."""
    ang = np.linspace(0.0, math.radians(3.0), 80)
    pts = np.column_stack((0.35 * np.cos(ang), 0.35 * np.sin(ang), np.full(80, -1.0)))
    p = ShaftParams()
    got = shaft._slab_circles_native(shaft._native_lib(), pts, np.zeros(80, np.int64), 1, np.zeros(2), p, np.random.default_rng(0))
    assert got is None
    ref = shaft._slab_circles_numpy(pts, np.zeros(80, np.int64), 1, np.zeros(2), p, np.random.default_rng(0))
    assert ref[0].status == shaft._ST_FITTED  # NumPy fits it (and is then the answer)


def test_a_ladder_point_on_the_inset_edge_is_left_to_numpy():
    p = ShaftParams()
    r = 0.3
    edge = r - p.ladder_min_inset_m
    pts = np.array([[edge, 0.0, -1.0], [0.0, 0.2, -1.0], [0.0, -0.05, -1.0]])
    rest = (np.array([r]), np.zeros(2), np.zeros(2), -1.0, p)
    assert shaft._ladder_points_native(shaft._native_lib(), pts, np.zeros(3, np.int64), *rest) is None
    rx, ry, ins = shaft._ladder_points_native(shaft._native_lib(), pts[1:], np.zeros(2, np.int64), *rest)
    ex, ey, eins = shaft._ladder_points_numpy(pts[1:], np.zeros(2, np.int64), *rest)
    assert np.array_equal(rx, ex) and np.array_equal(ry, ey) and np.array_equal(ins, eins) and len(rx) == 1


def test_the_kernel_refuses_a_slab_index_out_of_range():
    pts = np.random.default_rng(0).normal(size=(100, 3))
    slab_of = np.zeros(100, dtype=np.int64)
    slab_of[7] = 2  # only slabs 0 and 1 exist
    with pytest.raises(ValueError, match="refused"):
        shaft._slab_circles_native(shaft._native_lib(), pts, slab_of, 2, np.zeros(2), ShaftParams(), np.random.default_rng(0))


def test_an_empty_or_flat_frame_is_refused_alike(info, pose):
    for depth in (np.full((172, 224), np.nan, np.float32), np.full((172, 224), 1.5, np.float32)):
        a, b = _both(depth, info, pose((0, 0, 0)))
        assert not a and a.reason == b.reason and not math.isfinite(a.radius_m)


def test_the_shaft_kernel_alone_can_be_switched_off():
    """``SEWERDRONE_NO_NATIVE=onboard.descent._shaft_c`` forces only the shaft fit onto NumPy (A/B runs
    of whole missions with the same rendered frames); ``1`` still forces every kernel."""
    import os
    import subprocess
    import sys

    code = ("from onboard.descent import shaft; from sim import cameras; "
            "print(shaft.uses_native(), cameras.native_renderers(), shaft.why_not_native())")
    for value, expect in (("onboard.descent._shaft_c", "False True"), ("1", "False False")):
        env = dict(os.environ, SEWERDRONE_NO_NATIVE=value)
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120, check=True).stdout
        assert out.startswith(expect) and "SEWERDRONE_NO_NATIVE" in out, (value, out)


def test_the_weighted_median_is_numpys():
    """_weighted_median (plain floats) gives the NumPy expression's value, ties and all, for whole-number
    weights (the slabs' inlier counts)."""
    rng = np.random.default_rng(27)
    for t in range(2000):
        n = int(rng.integers(1, 9))
        values = rng.choice(rng.normal(0, 0.1, 4), n) if t % 2 else rng.normal(0, 0.1, n)  # ties, or none
        weights = rng.integers(0 if t % 3 == 0 else 1, 400, n).astype(float)
        if weights.sum() == 0:
            weights[0] = 1.0
        order = np.argsort(values)
        cw = np.cumsum(weights[order])
        want = float(values[order][np.searchsorted(cw, 0.5 * cw[-1])])
        assert shaft._weighted_median(values.tolist(), weights.tolist()) == want
