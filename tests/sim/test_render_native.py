"""The renderers' C kernels (sim/native/render.c) draw what the NumPy/OpenCV fallback draws.

Every test renders the same pose with a native renderer and with one forced onto the fallback
(``_native = None``), on the poses that exercise each branch: above the street, over an opening,
low over it, inside a shaft near its ladder, deep down, tilted, and in the shaft of varying radius.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("cv2")

from sewerdrone.geometry import T_map_base, matrix_to_quat_wxyz, rot_x  # noqa: E402
from sim import cameras  # noqa: E402
from sim.cameras import TofRenderer, TrackingRenderer, tof_camera_info, tracking_camera_info  # noqa: E402
from sim.scenario import default_scenario, random_scenario  # noqa: E402
from sim.world import Surface  # noqa: E402

pytestmark = pytest.mark.skipif(not cameras.native_renderers(), reason="sim._render_c is not built")


def _q(yaw: float, roll: float = 0.0) -> tuple[float, float, float, float]:
    Rz = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    return tuple(matrix_to_quat_wxyz(Rz @ rot_x(roll)))


def _poses(world) -> dict[str, np.ndarray]:
    main, varying = world.shafts[0], world.shafts[1]
    cx, cy = main.center_xy_m
    lad = main.ladder.direction_xy * (main.min_radius_m - 0.25)  # 0.25 m from the wall, on the ladder's side
    vx, vy = varying.center_xy_m
    return {
        "street": T_map_base((0.0, 0.0, 2.0), _q(0.1)),
        "approach": T_map_base((cx - 1.5, cy, 1.5), _q(0.0)),
        "over_opening": T_map_base((cx, cy, 1.0), _q(0.3)),
        "low_over_opening": T_map_base((cx, cy, 0.3), _q(-0.2)),
        "in_shaft_near_ladder": T_map_base((cx + lad[0], cy + lad[1], -2.0), _q(1.2)),
        "deep": T_map_base((cx, cy, -main.depth_m + 1.0), _q(0.5)),
        "tilted": T_map_base((cx - 0.3, cy + 0.2, 1.2), _q(0.4, 0.3)),
        "varying_shaft": T_map_base((vx, vy, -1.5), _q(2.0, 0.1)),
    }


@pytest.fixture(scope="module")
def world():
    return default_scenario()


@pytest.fixture(scope="module")
def infos():
    return tracking_camera_info(), tof_camera_info()


def _pair(cls, world, info, **kw):
    native, fallback = cls(world, info, **kw), cls(world, info, **kw)
    fallback._native = None
    assert native.native and not fallback.native
    return native, fallback


@pytest.mark.parametrize("noise", [False, True])
def test_tracking_images_agree(world, infos, noise):
    info = infos[0]
    native, fallback = _pair(TrackingRenderer, world, info, noise=noise, seed=5)
    T_bo = info.T_base_optical_matrix()
    for name, T in _poses(world).items():
        a = native.render(T @ T_bo).astype(int)
        b = fallback.render(T @ T_bo).astype(int)
        d = np.abs(a - b)
        # the same street, holes, shaft shading and noise: sub-grey-level differences only (the
        # texture coordinates' float rounding moves a bilinear weight by 1/32 here and there)
        assert d.mean() < 0.3, f"{name}: mean |native − fallback| = {d.mean():.3f}"
        assert np.mean(d > 3) < 0.001, f"{name}: {np.mean(d > 3):.2%} of pixels differ by more than 3"
        assert len(np.unique(a)) > 3, f"{name}: a flat image says nothing"


def test_the_avx2_and_portable_street_passes_draw_the_same_bytes(world, infos, monkeypatch):
    """sd_track_ground's AVX2 pass (taken where the CPU has AVX2) and its portable passes
    (SD_RENDER_PORTABLE) do the same arithmetic: byte-identical images and opening labels."""
    info = infos[0]
    a_r, b_r = TrackingRenderer(world, info, noise=True, seed=3), TrackingRenderer(world, info, noise=True, seed=3)
    T_bo = info.T_base_optical_matrix()
    for name, T in _poses(world).items():
        monkeypatch.delenv("SD_RENDER_PORTABLE", raising=False)
        a = a_r.render(T @ T_bo).copy()
        la = a_r._label.copy()
        monkeypatch.setenv("SD_RENDER_PORTABLE", "1")
        b = b_r.render(T @ T_bo)
        assert np.array_equal(a, b), f"{name}: {np.count_nonzero(a != b)} pixels differ"
        assert np.array_equal(la, b_r._label), name


def test_the_noise_added_in_the_kernel_is_the_addweighted_noise(world, infos):
    """With noise at exposure 1 and no blur sd_track_ground adds the bank's noise as it draws; the frame
    equals the clean frame (holes shaded) plus the same crop through cv2.addWeighted, byte for byte."""
    import cv2

    info = infos[0]
    r = TrackingRenderer(world, info, noise=True, seed=7)
    T_bo = info.T_base_optical_matrix()
    for name, T in _poses(world).items():
        Tm = T @ T_bo
        if Tm[2, 3] <= 1e-3:
            continue  # below the street the noise is added by addWeighted anyway
        state = r._rng.bit_generator.state
        img = r.render(Tm).copy()
        r._rng.bit_generator.state = state
        crop = r._noise_crop()
        clean = r._render_above(Tm[:3, :3], Tm[:3, 3]).copy()
        expected = cv2.addWeighted(clean, 1.0, crop, 1.0, -128.0)
        assert np.array_equal(img, expected), f"{name}: {np.count_nonzero(img != expected)} pixels differ"
        assert np.count_nonzero(img != clean) > img.size // 4, name  # the noise is there


def test_the_avx2_and_portable_shaft_casts_agree_bit_for_bit(infos, monkeypatch):
    """Inside a shaft (and into an opening) the rays are cast four at a time with AVX2 where the CPU has
    it; SD_RENDER_PORTABLE casts them one by one: the same depths, surface codes and grey values."""
    tr_info, tof_info = infos
    rng = np.random.default_rng(4)
    for world, named in ((default_scenario(), True), (random_scenario(11), False)):
        tof, tr = TofRenderer(world, tof_info, noise=False), TrackingRenderer(world, tr_info, noise=False)
        poses = list(_poses(world).values()) if named else []  # the named poses need the default scene's two shafts
        for s in world.shafts:
            for _ in range(6):
                r, a = rng.uniform(0, 0.9) * s.min_radius_m, rng.uniform(0, 2 * math.pi)
                q = rng.normal(size=4)
                p = (s.center_xy_m[0] + r * math.cos(a), s.center_xy_m[1] + r * math.sin(a), -rng.uniform(0.1, s.depth_m - 0.1))
                poses.append(T_map_base(p, tuple(q / np.linalg.norm(q))))
        seen = set()
        for T in poses:
            got = {}
            for portable in (False, True):
                if portable:
                    monkeypatch.setenv("SD_RENDER_PORTABLE", "1")
                else:
                    monkeypatch.delenv("SD_RENDER_PORTABLE", raising=False)
                tof.render(T @ tof_info.T_base_optical_matrix())
                img = tr.render(T @ tr_info.T_base_optical_matrix()).copy()
                got[portable] = (tof._z.copy(), tof._code.copy(), img)
            (za, ca, ia), (zb, cb, ib) = got[False], got[True]
            assert np.array_equal(za, zb, equal_nan=True) and np.array_equal(ca, cb) and np.array_equal(ia, ib)
            seen |= set(np.unique(ca).tolist())
        assert {Surface.WALL, Surface.LADDER, Surface.FLOOR} <= seen


def test_tracking_agrees_with_exposure_and_motion_blur(world, infos):
    info = infos[0]
    native, fallback = _pair(TrackingRenderer, world, info, noise=False)
    T = _poses(world)["approach"] @ info.T_base_optical_matrix()
    for kw in ({"exposure": 1.7}, {"motion_blur_px": 6.0}, {"exposure": 0.6, "motion_blur_px": 3.0}):
        d = np.abs(native.render(T, **kw).astype(int) - fallback.render(T, **kw))
        assert d.mean() < 0.3, kw


@pytest.mark.parametrize("camera", ["tracking", "tof"])
def test_frames_held_by_the_caller_are_never_overwritten(world, infos, camera):
    """The native path reuses work buffers and released output frames: a frame (or a view of one)
    that the caller still holds must keep its pixels, and the pool of frames stays small."""
    info = infos[0] if camera == "tracking" else infos[1]
    cls = TrackingRenderer if camera == "tracking" else TofRenderer
    T_bo = info.T_base_optical_matrix()
    poses = [T @ T_bo for T in _poses(world).values()]
    for noise in (False, True):
        r = cls(world, info, noise=noise)
        held = r.render(poses[0])
        kept = held.copy()
        view = r.render(poses[1])[::4, ::4]  # only a view of the frame survives
        kept_view = view.copy()
        for T in poses[2:] * 2:
            r.render(T)  # released at once: their buffers get reused
        assert np.array_equal(held, kept, equal_nan=True)
        assert np.array_equal(view, kept_view, equal_nan=True)
        assert len(getattr(r, "_out_pool", [])) <= 4


def _surfaces_and_depths(renderer: TofRenderer, T: np.ndarray, native: bool):
    R, t = T[:3, :3], T[:3, 3]
    if native:
        renderer.render(T)
        return renderer._code.copy(), renderer._z.copy()
    d = np.dot(R.astype(np.float32), renderer._rays_3n)
    hits = renderer.world.cast_rays_xyz(t, d[0], d[1], d[2], max_range_m=renderer._max_range_m)
    z = (hits.range_m * renderer._rz).astype(np.float32)
    z[~(z <= renderer.depth_max_m * 1.5)] = np.nan
    return hits.surface.astype(np.int8), z


@pytest.mark.parametrize("scene", ["default", "random"])
def test_tof_ray_casts_hit_the_same_surfaces_at_the_same_depths(infos, scene):
    world = default_scenario() if scene == "default" else random_scenario(11)
    if len(world.shafts) < 2:
        pytest.skip("the random scene needs two shafts")
    info = infos[1]
    native = TofRenderer(world, info, noise=False)
    T_bo = info.T_base_optical_matrix()
    seen = set()
    for name, T in _poses(world).items():
        ca, za = _surfaces_and_depths(native, T @ T_bo, True)
        cb, zb = _surfaces_and_depths(native, T @ T_bo, False)
        same = ca == cb
        assert same.mean() >= 0.99, f"{name}: only {same.mean():.2%} of rays hit the same surface"
        both = same & np.isfinite(za) & np.isfinite(zb)
        assert both.mean() > 0.3, name
        err = np.abs(za[both] - zb[both])
        assert err.max() < 1e-3, f"{name}: depth differs by {err.max() * 1e3:.2f} mm"
        seen |= set(np.unique(ca[both]).tolist())
    # the poses reach every surface kind
    assert {Surface.GROUND, Surface.WALL, Surface.LADDER, Surface.FLOOR} <= seen


@pytest.mark.parametrize("noise", [False, True])
def test_tof_depth_images_agree(world, infos, noise):
    info = infos[1]
    native, fallback = _pair(TofRenderer, world, info, noise=noise, seed=9)
    T_bo = info.T_base_optical_matrix()
    for name, T in _poses(world).items():
        a, b = native.render(T @ T_bo), fallback.render(T @ T_bo)
        assert a.shape == b.shape == (info.height, info.width) and a.dtype == b.dtype == np.float32
        agree = np.isfinite(a) == np.isfinite(b)
        assert agree.mean() >= 0.99, f"{name}: valid masks agree on {agree.mean():.2%}"
        both = np.isfinite(a) & np.isfinite(b)
        # the same noise bank offsets, water drops and flying pixels (same random draws, same order)
        assert np.mean(np.abs(a[both] - b[both]) < 1e-3) >= 0.99, name
        assert np.all((a[np.isfinite(a)] >= 0.5) & (a[np.isfinite(a)] <= 4.0))


def test_the_native_flying_pixels_are_the_opencv_ones(world, infos):
    """sd_tof_edges finds the same depth edges in the same order as the cv2 passes of _flying_pixels:
    with the same random draws the same pixels become flying pixels or are dropped, bit for bit."""
    info = infos[1]
    r = TofRenderer(world, info, noise=True, seed=2)
    T_bo = info.T_base_optical_matrix()
    edges = 0
    for k, (name, T) in enumerate(_poses(world).items()):
        r.render(T @ T_bo)
        src = r._z.reshape(r.height, r.width).copy()
        a, b = src.copy(), src.copy()
        g_cv, g_c = np.random.default_rng(k), np.random.default_rng(k)
        r._flying_pixels(src, g_cv, out=a)
        r._flying_pixels_native(src, g_c, b)
        assert np.array_equal(a, b, equal_nan=True), f"{name}: {np.count_nonzero(~((a == b) | (np.isnan(a) & np.isnan(b))))} pixels differ"
        assert g_cv.random() == g_c.random(), f"{name}: not the same number of draws"
        edges += int(np.count_nonzero(~((a == src) | (np.isnan(a) & np.isnan(src)))))
    assert edges > 100  # the poses have depth edges (opening rims, the ladder, the floor)


def test_tof_dropouts_follow_the_same_draws(world, infos):
    """A frame's dropout is its first random draw, as in the fallback (later draws depend on how many
    edge pixels a frame has, which float rounding can change by one)."""
    info = infos[1]
    T = _poses(world)["over_opening"] @ info.T_base_optical_matrix()
    first = []
    for seed in range(12):
        native, fallback = _pair(TofRenderer, world, info, seed=seed, dropout_prob=0.5)
        a, b = native.render(T) is None, fallback.render(T) is None
        assert a == b, seed
        first.append(a)
    assert 0 < sum(first) < len(first)
    native = TofRenderer(world, info, seed=1, dropout_prob=0.3, noise=False)
    share = np.mean([native.render(T) is None for _ in range(300)])
    assert 0.2 < share < 0.4  # binomial(300, 0.3): ±4.5 σ


def test_bad_arrays_are_refused_before_the_kernels_run(world, infos):
    nw = cameras._NativeWorld(world)
    R, t = np.eye(3), np.array([0.0, 0.0, 2.0])
    rays = np.ascontiguousarray(np.tile(np.array([[0.0], [0.0], [-1.0]], dtype=np.float32), (1, 10)))
    ok = cameras._native_cast_shade(nw, R, t, rays, np.arange(10), 0)
    assert ok.shape == (10,) and ok.dtype == np.uint8
    with pytest.raises(ValueError, match="float32"):
        cameras._native_cast_shade(nw, R, t, rays.astype(np.float64), None, -1)
    with pytest.raises(ValueError, match="C-contiguous"):
        cameras._native_cast_shade(nw, R, t, np.asfortranarray(np.ones((3, 10), dtype=np.float32)), None, -1)
    with pytest.raises(ValueError, match="ray indices"):
        cameras._native_cast_shade(nw, R, t, rays, np.array([0, 10]), 0)
    with pytest.raises(ValueError, match="ray indices"):
        cameras._native_cast_shade(nw, R, t, rays, np.array([-1]), 0)
    with pytest.raises(ValueError, match="shaft index"):
        cameras._native_cast_shade(nw, R, t, rays, None, len(world.shafts))
    with pytest.raises(ValueError, match="finite"):
        cameras._native_cast_shade(nw, R, np.array([0.0, np.nan, 1.0]), rays, None, -1)
    # the C side refuses what the wrapper would have let through: a box outside the ground rows
    lib = cameras._native_lib()
    tr = TrackingRenderer(world, infos[0], noise=False)
    h, w = tr.height, tr.width
    th, tw = tr.texture.gray.shape
    boxes = np.array([[0, h + 8, 0, w, 0]], dtype=np.int32)
    circles = np.zeros((1, 3))
    counts = np.zeros(1, dtype=np.int32)
    rc = lib.sd_track_ground(
        tr._x.ctypes.data, tr._y.ctypes.data, w, h, 0, h, np.eye(3).ctypes.data, 1e-6, tr._tex_pairs.ctypes.data, tw, th, 232,
        tr._texgeo.ctypes.data, boxes.ctypes.data, circles.ctypes.data, 1, tr._work.ctypes.data, tr._label.ctypes.data, counts.ctypes.data,
        None, 0,
    )
    assert rc == -1
    # sd_shade_label refuses a box outside the image and a shaft index out of range
    o, Rm = np.array([0.0, 0.0, 2.0]), np.eye(3)
    for box, shaft in (((0, h + 1, 0, w), 0), ((0, h, 0, w), len(world.shafts))):
        rc = lib.sd_shade_label(
            *nw.args(), o.ctypes.data, Rm.ctypes.data, tr._rays_3n.ctypes.data, h * w, w, h, tr._label.ctypes.data, *box, shaft,
            232.0, None, 0, tr._work.ctypes.data,
        )
        assert rc == -1, (box, shaft)


def test_no_native_env_selects_the_fallback():
    env = dict(os.environ, SEWERDRONE_NO_NATIVE="1")
    code = "import sim.cameras as c; print(c.native_renderers())"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
