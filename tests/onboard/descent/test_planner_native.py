"""The planner's C kernel (onboard/descent/native/planner.c) plans what its NumPy path plans, bit for bit.

Both paths run on frames the simulator renders (looking down and up, near the floor, with dropouts,
blocked views and too-near blobs) and every DescentResult field is compared exactly. Fails (not skips)
under CI=true when the kernel is not built (tests/conftest.py).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from onboard.descent import DescentParams, planner
from sewerdrone.cameras import tof_camera_info, top_tof_camera_info

pytestmark = pytest.mark.skipif(
    not planner.uses_native(), reason=f"C kernel onboard.descent._planner_c is not built: {planner.why_not_native()}"
)


def _same(a, b, path="result"):
    """The fields where a and b differ (exactly; NaN equals NaN), ignoring processing_ms."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        ok = a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
        return [] if ok else [path]
    if isinstance(a, (tuple, list)):
        if type(a) is not type(b) or len(a) != len(b):
            return [path]
        return [d for k, (x, y) in enumerate(zip(a, b)) for d in _same(x, y, f"{path}[{k}]")]
    if dataclasses.is_dataclass(a):
        return [d for f in dataclasses.fields(a) if f.name != "processing_ms"
                for d in _same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")]
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return []
    return [] if (type(a) is type(b) and a == b) else [f"{path}: {a!r} vs {b!r}"]


def _both(fn, depth, info, T, params):
    native = fn(depth, info, T, params=params, stamp_ns=7)
    kernel = planner._native_lib
    planner._native_lib = lambda: None  # the NumPy path
    try:
        numpy_path = fn(depth, info, T, params=params, stamp_ns=7)
    finally:
        planner._native_lib = kernel
    return native, numpy_path


def _frames(seed, info, n):
    from evaluation.bench_descent import random_frame

    rng = np.random.default_rng(seed)
    return [random_frame(rng, info)[3:] for _ in range(n)]


@pytest.fixture(scope="module")
def down_frames():
    return _frames(11, tof_camera_info(), 24)


@pytest.fixture(scope="module")
def up_frames():
    return _frames(12, top_tof_camera_info(), 16)


def _degraded(depth, k, rng):
    d = depth.copy()
    if k % 4 == 0:
        d[rng.random(d.shape) < 0.2] = np.nan  # dropouts everywhere: hundreds of invalid regions
    elif k % 4 == 1:
        d[40:90, 60:130] = 0.0  # a blocked patch
    elif k % 4 == 2:
        d[10:30, 10:40] = 0.2  # too near to measure
        d[rng.random(d.shape) < 0.05] = np.inf
    else:
        d[:, :120] = np.nan
    return d


@pytest.mark.parametrize("params", [DescentParams(), DescentParams(downsample=1), DescentParams(downsample=4),
                                    DescentParams(n_intervals=8, gate_reference="nadir")], ids=["ds2", "ds1", "ds4", "n8"])
def test_descent_plans_are_numpys_bit_for_bit(down_frames, params):
    info = tof_camera_info()
    rng = np.random.default_rng(3)
    n_ok = 0
    for k, (T, depth) in enumerate(down_frames):
        for d in (depth, _degraded(depth, k, rng), _degraded(depth, k, rng).astype(np.float64)):
            native, numpy_path = _both(planner.plan_descent, d, info, T, params)
            assert not _same(native, numpy_path), (k, _same(native, numpy_path)[:3])
            n_ok += bool(native)
    assert n_ok >= len(down_frames)  # the comparison covered successful plans, not only failures


def test_ascent_plans_are_numpys_bit_for_bit(up_frames):
    info = top_tof_camera_info()
    n_ok = 0
    for T, depth in up_frames:
        native, numpy_path = _both(planner.plan_ascent, depth, info, T, DescentParams())
        assert not _same(native, numpy_path), _same(native, numpy_path)[:3]
        n_ok += bool(native)
    assert n_ok >= len(up_frames) // 3


def test_the_camera_range_bounds_without_a_minimum_range(down_frames):
    """depth_min_m = 0: nothing is too near, zero depth is still invalid; depth_max_m = 0: no maximum."""
    info = dataclasses.replace(tof_camera_info(), depth_min_m=0.0, depth_max_m=0.0)
    T, depth = down_frames[0]
    d = depth.copy()
    d[:20] = 0.0
    d[20:30] = np.inf
    native, numpy_path = _both(planner.plan_descent, d, info, T, DescentParams())
    assert not _same(native, numpy_path)


def test_fill_kernel_refuses_labels_out_of_range():
    lib = planner._native_lib()
    known = np.full((4, 5), np.inf, np.float32)
    labels = np.zeros((4, 5), np.int32)
    labels[1, 1] = 7  # but n = 2
    out = np.empty_like(known)
    rc = lib.sd_plan_fill_invalid(labels.ctypes.data, known.ctypes.data, 4, 5, 2, 0.5, 0.6, 4, 1.0, out.ctypes.data)
    assert rc == -1


def test_kernel_chamfer_is_opencvs_below_32_75_px():
    """The bins' dilation uses the kernel's chamfer transform where only values below 32 px are
    compared (planner.py); it must be cv2.distanceTransform(DIST_L2, 5)'s there, on every kind of mask."""
    import cv2

    lib = planner._native_lib()
    rng = np.random.default_rng(21)
    n_large = 0
    for t in range(1500):
        h, w = int(rng.integers(1, 120)), int(rng.integers(1, 130))
        kind = t % 3
        if kind == 0:  # scattered obstacles
            m = (rng.random((h, w)) > rng.uniform(0.0005, 0.3)).astype(np.uint8)
        elif kind == 1:  # a ring (a wall seen at one depth)
            yy, xx = np.mgrid[:h, :w]
            r = np.hypot(yy - rng.uniform(0, h), xx - rng.uniform(0, w))
            a = rng.uniform(1, 80)
            m = (~((r > a) & (r < a + rng.uniform(0.5, 8)))).astype(np.uint8)
        else:  # one obstacle pixel: the longest paths
            m = np.ones((h, w), np.uint8)
            m[rng.integers(0, h), rng.integers(0, w)] = 0
        if m.all():
            continue
        pad = np.empty((h + 4) * (w + 4), np.float32)
        got = np.empty((h, w), np.float32)
        lib.sd_plan_chamfer(m.ctypes.data, h, w, pad.ctypes.data, got.ctypes.data)
        want = cv2.distanceTransform(m, cv2.DIST_L2, 5)
        below = (want < 32.75) | (got < 32.75)
        np.testing.assert_array_equal(got[below], want[below])
        n_large += bool((want > 20).any())
    assert n_large > 100  # long chamfer paths were compared, not only short ones



def test_kernel_peak_is_argmax_and_the_parabola():
    """sd_plan_peak: np.argmax's first maximum (ties included) and _subpixel_peak's offsets, at the
    image's edges too."""
    import cv2

    lib = planner._native_lib()
    rng = np.random.default_rng(24)
    for t in range(300):
        h, w = int(rng.integers(1, 40)), int(rng.integers(1, 40))
        free = rng.random((h, w)) < rng.uniform(0.3, 1.0)
        if t % 5 == 0:
            free[:] = True  # ties everywhere along the centre line
        pad = np.zeros((h + 2, w + 2), np.uint8)
        pad[1:-1, 1:-1] = free
        dt_pad = cv2.distanceTransform(pad, cv2.DIST_L2, 5)
        out = np.empty(5)
        lib.sd_plan_peak(dt_pad.ctypes.data, h + 2, w + 2, out.ctypes.data)
        idx = int(np.argmax(dt_pad))
        v0, u0 = divmod(idx, w + 2)
        assert (out[0], out[1], out[2]) == (float(dt_pad.flat[idx]), u0 - 1, v0 - 1)
        if out[0] >= 2.0:
            du, dv = planner._subpixel_peak(dt_pad[1:-1, 1:-1], u0 - 1, v0 - 1)
            assert (out[3], out[4]) == ((u0 - 1) + du, (v0 - 1) + dv)


def test_free_area_transform_of_its_rows_is_the_whole_images():
    """_region_centre transforms only the padded rows from the one above the first free row to the one
    below the last: OpenCV's values there must be the whole image's bit for bit, above 32.75 px too
    (cropped columns would change the last bit there: IPP's vectors), and sd_plan_peak_rows must find
    np.argmax's maximum of the whole image in them."""
    import cv2

    lib = planner._native_lib()
    rng = np.random.default_rng(25)
    n_large = 0
    for t in range(1500):
        h, w = (86, 112) if t % 2 else (int(rng.integers(8, 200)), int(rng.integers(8, 240)))
        yy, xx = np.mgrid[:h, :w]
        r = np.hypot((yy - rng.uniform(0, h)) * rng.uniform(0.7, 1.3), xx - rng.uniform(0, w))
        free = r < rng.uniform(2, 120)
        if t % 3 == 0:
            free &= rng.random((h, w)) > rng.uniform(0, 0.01)
        if t % 5 == 0:
            free &= ~(np.hypot(yy - rng.uniform(0, h), xx - rng.uniform(0, w)) < rng.uniform(2, 30))
        if not free.any():
            continue
        pad = np.zeros((h + 2, w + 2), np.uint8)
        pad[1:-1, 1:-1] = free
        full = cv2.distanceTransform(pad, cv2.DIST_L2, 5)
        rows = np.flatnonzero(free.any(axis=1))
        y0, y1 = int(rows[0]), int(rows[-1]) + 3
        part = np.full_like(full, -1.0)  # whatever the other rows hold, they are not read
        into = part[y0:y1]
        got = cv2.distanceTransform(pad[y0:y1], cv2.DIST_L2, 5, dst=into)
        assert got is into
        np.testing.assert_array_equal(part[y0:y1], full[y0:y1])
        out = np.empty(5)
        lib.sd_plan_peak_rows(part.ctypes.data, h + 2, w + 2, y0, y1, out.ctypes.data)
        want = np.empty(5)
        lib.sd_plan_peak(full.ctypes.data, h + 2, w + 2, want.ctypes.data)
        idx = int(np.argmax(full))
        assert (out[1], out[2]) == (idx % (w + 2) - 1, idx // (w + 2) - 1)
        assert out.tolist() == want.tolist()
        n_large += bool(full.max() > 33)
    assert n_large > 300  # values where IPP's last bits depend on the columns were compared


def test_kernel_path_check_is_check_segments():
    """sd_plan_check_path (in _check_segment_native) gives _check_segment's verdicts and messages."""
    rng = np.random.default_rng(26)
    lib = planner._native_lib()
    n, h, w = 5, 43, 56
    ws = {"fail": np.empty(2)}
    K = np.array([[27.5, 0.0, 27.75], [0.0, 27.5, 21.25], [0.0, 0.0, 1.0]])
    kinds = set()
    for t in range(400):
        masks = (rng.random((n, h, w)) > rng.uniform(0.0, 0.1)).astype(np.uint8)
        edges = np.maximum.accumulate(np.sort(rng.uniform(0.2, 4.0, n + 1)))
        if t % 7 == 0:
            edges[2] = edges[1]  # a repeated edge
        T_opt_map = np.eye(4)
        T_opt_map[:3, 3] = rng.normal(0, 0.2, 3)
        a, b = rng.normal(0, 0.3, 3), rng.normal(0, 0.3, 3)
        a[2], b[2] = rng.uniform(-0.5, 1.0), rng.uniform(0.0, 5.0)
        m = int(rng.integers(1, 40))
        seg = a + (b - a) * (np.arange(1, m + 1)[:, None] / m)
        want = planner._check_segment(seg, T_opt_map, K, edges, masks.astype(bool))
        ptr = {"path_masks": masks.ctypes.data, "fail": ws["fail"].ctypes.data}
        got = planner._check_segment_native(lib, seg, T_opt_map, K, edges, masks, ws, ptr)
        assert got == want, (t, got, want)
        kinds.add(want.split(" at ")[0])
    assert len(kinds) == 3  # clear, out of view, and a surface crossed


def test_depth_from_mm_is_image_to_arrays():
    """The descent node's 16UC1 decoding (planner.depth_from_mm): image_to_array's float32 metres and
    NaNs, bit for bit; the sizes it cannot decode are left to image_to_array (None)."""
    from sewerdrone import messages

    rng = np.random.default_rng(28)
    for h, w in ((172, 224), (1, 1), (3, 5), (7, 1)):
        mm = rng.integers(0, 65536, size=(h, w)).astype("<u2")
        mm.flat[:: 3] = 0
        mm.flat[0] = 65535
        data = mm.tobytes()
        img = messages.Image(messages.Header(stamp_ns=1), "tof", w, h, messages.ImageEncoding.DEPTH_MM_U16, data)
        got, want = planner.depth_from_mm(data, h, w), messages.image_to_array(img)
        assert got.dtype == want.dtype == np.float32 and got.shape == want.shape
        assert got.tobytes() == want.tobytes()
    assert planner.depth_from_mm(b"\x00" * 10, 2, 3) is None
