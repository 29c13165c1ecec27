"""The field ToF effects through the C kernels (sim.sensor_effects.TofEffects) give the depths of the
NumPy functions bit for bit (multipath, wet_floor, the valid range), with the same random draws."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("cv2")

from sewerdrone.geometry import T_map_base  # noqa: E402
from sim import sensor_effects  # noqa: E402
from sim.cameras import TofRenderer, tof_camera_info  # noqa: E402
from sim.scenario import default_scenario  # noqa: E402
from sim.sensor_effects import TofEffects, multipath, wet_floor  # noqa: E402

pytestmark = pytest.mark.skipif(sensor_effects._effects_lib() is None, reason="sim._render_c is not built (C kernels)")

LO, HI = 0.5, 4.0


def _reference(d: np.ndarray, rng: np.random.Generator | None, wet: bool) -> np.ndarray:
    out = multipath(d)
    if wet:
        out = wet_floor(out, rng)
    with np.errstate(invalid="ignore"):
        out[~((out >= LO) & (out <= HI))] = np.nan
    return out


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def _frames() -> list[np.ndarray]:
    """Rendered frames over the street, over the opening and down the shaft (the floor in view)."""
    world = default_scenario()
    info = tof_camera_info()
    tof = TofRenderer(world, info, seed=3)
    s = world.shafts[0]
    cx, cy = s.center_xy_m
    T_bo = info.T_base_optical_matrix()
    out = []
    for p in ((0.0, 0.0, 1.5), (cx, cy, 1.0), (cx + 0.1, cy, -1.0), (cx, cy - 0.2, -0.5 * s.depth_m), (cx, cy, 0.8 - s.depth_m)):
        for yaw in (0.0, 0.7):
            q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
            out.append(tof.render(T_map_base(p, q) @ T_bo).copy())
    return out


@pytest.mark.parametrize("wet", [True, False])
def test_rendered_frames_match_the_numpy_effects(wet):
    fx = TofEffects((172, 224), (LO, HI), wet=wet)
    assert fx.native
    floors = 0
    for i, d in enumerate(_frames()):
        r1, r2 = np.random.default_rng(i), np.random.default_rng(i)
        ref = _reference(d.copy(), r1, wet)
        got = d.copy()
        out = fx.apply(got, r2 if wet else None)
        assert out is got  # in place
        assert _same(ref, out), f"frame {i} differs in {int(np.sum(~((ref == out) | (np.isnan(ref) & np.isnan(out)))))} pixels"
        assert r1.random() == r2.random()  # the same draws
        floors += wet and bool(np.isnan(ref).sum() > np.isnan(d).sum() + 500)
    assert not wet or floors > 0  # some frames saw a wet floor (drops)


def test_synthetic_frames_match():
    """Frames with many NaNs, ties, too few valid pixels, negative and out-of-range depths."""
    rs = np.random.default_rng(5)
    fx = {w: TofEffects((40, 56), (LO, HI), wet=w) for w in (True, False)}
    for i in range(200):
        d = rs.uniform(-0.5, 5.0, (40, 56)).astype(np.float32)
        if i % 2:
            d[rs.random(d.shape) < rs.random()] = np.nan
        if i % 5 == 0:
            d[rs.random(d.shape) < 0.98] = np.nan  # fewer than 50 valid pixels now and then
        if i % 3 == 0:
            d = np.round(d, 1).astype(np.float32)  # ties
        if i % 7 == 0:
            d[:, :20] = 3.9  # a flat floor
        for wet in (True, False):
            r1, r2 = np.random.default_rng(i), np.random.default_rng(i)
            assert _same(_reference(d.copy(), r1, wet), fx[wet].apply(d.copy(), r2)), (i, wet)
            assert r1.random() == r2.random()


def test_select_is_np_partition():
    lib = sensor_effects._effects_lib()
    rs = np.random.default_rng(1)
    for n in (1, 2, 3, 10, 257, 5000):
        for kind in ("uniform", "ties", "signed"):
            v = rs.uniform(0.5, 4.5, n) if kind == "uniform" else np.round(rs.uniform(0, 3, n), 0) if kind == "ties" else rs.normal(0, 1e3, n)
            v = v.astype(np.float32)
            ks = np.unique(rs.integers(0, n, 4)).astype(np.int64)
            out = np.empty(len(ks), dtype=np.float32)
            scratch = np.empty(2 * n, dtype=np.uint32)
            assert lib.sd_select_f32(v.ctypes.data, n, ks.ctypes.data, len(ks), scratch.ctypes.data, out.ctypes.data) == 0
            assert _same(out, np.partition(v, ks)[ks]), (n, kind)


def test_percentile_lerp_is_numpys():
    rs = np.random.default_rng(2)
    for n in (50, 51, 99, 38528, 12345):
        v = rs.uniform(0.5, 4.5, n).astype(np.float32)
        virtual = (n - 1) * sensor_effects._WET_Q
        below = np.floor(virtual)
        s = np.sort(v)
        got = sensor_effects._percentile_lerp(s[below.astype(int)], s[below.astype(int) + 1], virtual - below)
        assert [float(x) for x in got] == [float(x) for x in np.percentile(v, [5, 98])]


def test_bad_arguments():
    fx = TofEffects((4, 5), (LO, HI), wet=True)
    with pytest.raises(ValueError, match="rng"):
        fx.apply(np.ones((4, 5), np.float32))
    with pytest.raises(ValueError, match="depth"):
        fx.apply(np.ones((4, 6), np.float32), np.random.default_rng(0))
    with pytest.raises(ValueError, match="depth"):
        fx.apply(np.ones((4, 5), np.float64), np.random.default_rng(0))
    with pytest.raises(ValueError, match="shape"):
        TofEffects((0, 5), (LO, HI), wet=False)
    with pytest.raises(ValueError, match="depth_range_m"):
        TofEffects((4, 5), (HI, LO), wet=False)
