"""The AAMED C kernel (onboard/detection/native/aamed.c) against the Python/OpenCV fallback, its
input checks, and its edge-chain tracer on hand-made and random edge maps."""

import math

import numpy as np
import pytest

from onboard.detection import aamed, aamed_native
from onboard.detection.aamed import AamedParams, detect_ellipses
from sewerdrone.messages import Ellipse

from .helpers import draw_ellipse, noisy

pytestmark = pytest.mark.skipif(aamed._native_lib() is None, reason="AAMED C kernel not built")

H, W = 480, 640
P = AamedParams()


def _blank(value: int = 170) -> np.ndarray:
    return np.full((H, W), value, np.uint8)


def _scene(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = _blank()
    for k in range(3):
        b = float(rng.uniform(15, 70))
        e = Ellipse(110.0 + 200 * k + rng.uniform(-10, 10), float(rng.uniform(130, 350)), b / float(rng.uniform(0.45, 1.0)), b,
                    float(rng.uniform(-1.5, 1.5)))
        draw_ellipse(img, e, int(rng.choice([50, 230])), thickness=-1 if k != 1 else 3)
    return noisy(img, 2.0, seed=seed)


def _sim_frame():
    pytest.importorskip("sim.cameras")
    from evaluation.synth_images import pose_T_map_optical
    from onboard.detection.undistort import Undistorter
    from sim.cameras import TrackingRenderer, tracking_camera_info
    from sim.scenario import default_scenario

    ci = tracking_camera_info()
    frame = TrackingRenderer(default_scenario(), ci, seed=3).render(pose_T_map_optical(ci, (1.2, -0.4, 2.0)))
    return Undistorter(ci).apply(frame)


def _dist(e: Ellipse, f: Ellipse) -> float:
    d_ang = abs((e.angle_rad - f.angle_rad + math.pi / 2) % math.pi - math.pi / 2) * e.a_px
    if e.b_px > 0.95 * e.a_px:
        d_ang = 0.0
    return max(math.hypot(e.cx_px - f.cx_px, e.cy_px - f.cy_px), abs(e.a_px - f.a_px), abs(e.b_px - f.b_px), d_ang)


def _assert_same(found, others, tol: float) -> None:
    """Every ellipse of ``found`` has one in ``others`` within ``tol`` px (centre, axes, angle × a)."""
    for e in found:
        d = min((_dist(e, f) for f in others), default=math.inf)
        assert d < tol, (e, others)


# -- the C kernel gives what the Python stages give ---------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_native_equals_the_python_stages_on_the_same_chains(seed):
    img = _scene(seed)
    nat = aamed._run(img, P, native=True)
    py = aamed._Detector(img, P).run(native_front=True)  # findContours replaced by the C tracer only
    assert len(nat.ellipses) == len(py.ellipses) >= 2, (nat.ellipses, py.ellipses, nat.reason)
    for e, f in zip(nat.ellipses, py.ellipses):  # same order (by score), same ellipses
        assert _dist(e, f) < 1e-4 and abs(e.score - f.score) < 1e-5, (e, f)


@pytest.mark.parametrize("t_val, k", [(0.77, 0.0), (0.55, 2.5)])
def test_native_and_python_stages_apply_the_same_validation_threshold(t_val, k):
    q = AamedParams(t_val=t_val, t_val_size_k=k)
    for seed in (0, 1):
        img = _scene(seed)
        nat = aamed._run(img, q, native=True).ellipses
        py = aamed._Detector(img, q).run(native_front=True).ellipses
        assert len(nat) == len(py) >= 1, (nat, py)
        for e, f in zip(nat, py):
            assert _dist(e, f) < 1e-4 and abs(e.score - f.score) < 1e-5, (e, f)


def test_native_equals_the_python_stages_on_a_simulator_frame():
    img = _sim_frame()
    nat = aamed._run(img, P, native=True).ellipses
    py = aamed._Detector(img, P).run(native_front=True).ellipses
    assert len(nat) == len(py) >= 2
    _assert_same(nat, py, 5e-3)
    _assert_same(py, nat, 5e-3)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_native_and_fallback_find_the_same_ellipses_in_synthesized_images(seed):
    img = _scene(seed)
    nat = aamed._run(img, P, native=True).ellipses
    fb = aamed._run(img, P, native=False).ellipses
    assert len(nat) == len(fb) >= 2, (nat, fb)
    # The chains differ (findContours + cutting vs the C tracer), the refined ellipses hardly.
    _assert_same(nat, fb, 0.1)
    _assert_same(fb, nat, 0.1)


def test_native_and_fallback_agree_on_a_simulator_frame():
    # The two paths trace different chains (the C tracer vs findContours + cutting), so on a textured
    # frame their weaker candidates differ; the clear ellipses (the shafts' rims) are the same.
    img = _sim_frame()
    nat = aamed._run(img, P, native=True).ellipses
    fb = aamed._run(img, P, native=False).ellipses
    # (the photos' graded location index scores the clear rims 0.82-0.83 here, the binary one 0.94-0.96)
    strong_nat = [e for e in nat if e.score >= 0.8]
    strong_fb = [e for e in fb if e.score >= 0.8]
    assert len(strong_nat) >= 2 and len(strong_fb) >= 2
    _assert_same(strong_nat, fb, 0.3)
    _assert_same(strong_fb, nat, 0.3)
    assert abs(len(nat) - len(fb)) <= 3


def test_detect_ellipses_uses_the_kernel_and_the_environment_forces_the_fallback(monkeypatch):
    from sewerdrone import native

    assert aamed.uses_native() and aamed.why_not_native() == ""
    img = _scene(0)
    assert detect_ellipses(img) == aamed._run(img, P, native=True)
    monkeypatch.setattr(aamed_native, "_lib_state", {})  # the loaded kernel is cached there
    monkeypatch.setattr(native, "_cache", {})
    monkeypatch.setenv("SEWERDRONE_NO_NATIVE", "1")
    assert not aamed.uses_native() and "SEWERDRONE_NO_NATIVE" in aamed.why_not_native()
    res = detect_ellipses(img)
    assert res == aamed._run(img, P, native=False)
    assert "edges" in res.timings_ms
    with pytest.raises(RuntimeError, match="unavailable"):
        aamed._run(img, P, native=True)


def test_a_stale_library_without_the_entry_points_means_the_fallback(monkeypatch):
    from sewerdrone import native

    class Stale:  # what a build of the old stub aamed.c offers
        def sd_abi_version(self):
            return native.ABI_VERSION

    monkeypatch.setattr(aamed_native, "_lib_state", {})
    monkeypatch.setattr(native, "_why", {})
    monkeypatch.setattr(native, "load", lambda module: Stale())
    assert not aamed.uses_native() and "stale" in aamed.why_not_native()
    assert detect_ellipses(_scene(0)) == aamed._run(_scene(0), P, native=False)


def test_mask_is_honoured_by_the_kernel():
    truth = [Ellipse(160.0, 240.0, 80.0, 50.0, 0.3), Ellipse(470.0, 240.0, 70.0, 60.0, -0.4)]
    img = _blank()
    for t in truth:
        draw_ellipse(img, t, 60)
    img = noisy(img, 2.0, seed=9)
    mask = np.zeros((H, W), bool)
    mask[:, : W // 2] = True
    for native in (True, False):
        found = aamed._run(img, P, mask, native=native).ellipses
        assert found and all(e.cx_px < W / 2 for e in found), found


def test_more_ellipses_than_the_output_buffer_holds():
    img = _blank()
    for r in range(6):
        for c in range(8):
            draw_ellipse(img, Ellipse(40.0 + 80 * c, 40.0 + 80 * r, 30.0, 20.0, 0.2 * c), 60)
    aamed._SCRATCH.native = None  # a fresh (256-row) buffer, then more than 256 ellipses? use a small one
    aamed._run(_scene(0), P, native=True)
    aamed._SCRATCH.native["out"] = np.zeros((4, 6))
    nat = aamed._run(noisy(img, 2.0, seed=1), P, native=True).ellipses
    fb = aamed._run(noisy(img, 2.0, seed=1), P, native=False).ellipses
    assert len(nat) >= 40 and len(fb) >= 40
    assert len(aamed._SCRATCH.native["out"]) >= len(nat)


def test_native_canny_equals_opencv():
    import cv2

    rng = np.random.default_rng(4)
    images = [cv2.GaussianBlur(_scene(s), (7, 7), 0.75) for s in range(3)] + [_sim_frame()]
    images += [rng.integers(0, 256, tuple(int(v) for v in rng.integers(8, 70, 2)), dtype=np.uint8) for _ in range(30)]
    images += [np.zeros((8, 8), np.uint8), np.full((9, 13), 255, np.uint8)]
    for img in images:
        for low, high in ((22.0, 55.0), (21.6, 54.0), (4.0, 10.0), (0.0, 0.0), (100.0, 300.0), (60.0, 20.0)):
            assert np.array_equal(aamed.canny_native(img, low, high), cv2.Canny(img, low, high)), (img.shape, low, high)
    with pytest.raises(ValueError, match="blur"):
        aamed.canny_native(np.zeros((9, 9), np.float32), 1, 2)


def test_kernel_buffers_are_released_and_regrown():
    img = _scene(2)
    first = aamed._run(img, P, native=True)
    aamed.release_native_buffers()
    assert aamed._run(img, P, native=True) == first
    big = np.tile(img, (2, 2))  # the buffers grow for a larger image, results stay right
    assert len(aamed._run(big, P, native=True).ellipses) >= 4 * len(first.ellipses) - 2
    assert aamed._run(img, P, native=True) == first


def test_threads_run_the_kernel_concurrently_with_the_same_results():
    from concurrent.futures import ThreadPoolExecutor

    imgs = [_scene(s) for s in range(4)]
    want = [aamed._run(i, P, native=True) for i in imgs]
    with ThreadPoolExecutor(4) as ex:
        got = list(ex.map(lambda i: aamed._run(i, P, native=True), imgs * 3))
    assert got == want * 3


# -- bad input never crashes ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad, word",
    [
        (np.zeros((0, 0), np.uint8), "at least"),
        (np.zeros((7, 40), np.uint8), "at least"),
        (np.zeros((H, W), np.int16), "uint8"),
        (np.zeros((H, W), bool), "uint8"),
        (np.zeros((H, W, 1), np.uint8), "2-D"),
        ("image", "numpy array"),
    ],
)
def test_bad_input_gives_a_clear_error(bad, word):
    with pytest.raises(ValueError, match="gray") as err:
        detect_ellipses(bad)
    assert word in str(err.value)


def test_non_contiguous_input_gives_the_result_of_its_copy():
    img = _scene(1)
    wide = np.zeros((H, 2 * W), np.uint8)
    wide[:, ::2] = img
    view = wide[:, ::2]
    assert not view.flags.c_contiguous
    assert detect_ellipses(view) == detect_ellipses(img)
    assert detect_ellipses(img[::-1]).ellipses  # negative strides too


@pytest.mark.parametrize(
    "img, reason",
    [
        (np.zeros((H, W), np.uint8), "no edge"),
        (np.full((H, W), 255, np.uint8), "no edge"),
        (np.zeros((8, 8), np.uint8), "no edge"),
        (np.tile(np.array([[0, 255], [255, 0]], np.uint8), (4, 4)), ""),
        (np.random.default_rng(0).integers(0, 256, (8, 8), dtype=np.uint8), ""),
        (np.random.default_rng(1).integers(0, 256, (H, W), dtype=np.uint8), ""),
    ],
)
def test_degenerate_images_give_empty_results_with_reasons(img, reason):
    res = detect_ellipses(img)
    if reason:
        assert not res and reason in res.reason
    assert res.reason or res.ellipses  # never empty without a reason
    assert all(e.a_px >= e.b_px > 0 for e in res.ellipses)


def test_tracer_checks_its_input():
    with pytest.raises(ValueError, match="edges"):
        aamed.trace_chains(np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError, match="edges"):
        aamed.trace_chains(np.zeros((0, 4), np.uint8))
    with pytest.raises(ValueError, match="dp_epsilon_px"):
        aamed.trace_chains(np.zeros((4, 4), np.uint8), dp_epsilon_px=0.0)


# -- the tracer ---------------------------------------------------------------------------------------


def _check_chains(edges, pts, bounds, vidx, min_len=0):
    """Every chain is an 8-connected path of edge pixels, each pixel in at most one chain; the DP
    vertices of each chain are increasing, inside it, and include its two ends."""
    h, w = edges.shape
    seen = np.zeros_like(edges, dtype=bool)
    assert np.all((pts[:, 0] >= 0) & (pts[:, 0] < w) & (pts[:, 1] >= 0) & (pts[:, 1] < h))
    for lo, hi in bounds:
        assert hi - lo >= max(min_len, 1)
        c = pts[lo:hi]
        assert np.all(edges[c[:, 1], c[:, 0]] > 0)
        assert not seen[c[:, 1], c[:, 0]].any()
        seen[c[:, 1], c[:, 0]] = True
        assert len(np.unique(c[:, 1] * w + c[:, 0])) == len(c)
        if len(c) > 1:
            assert np.abs(np.diff(c, axis=0)).max() <= 1
        v = vidx[(vidx >= lo) & (vidx < hi)]
        assert v[0] == lo and v[-1] == hi - 1 and np.all(np.diff(v) > 0)
    assert len(vidx) == sum(np.count_nonzero((vidx >= lo) & (vidx < hi)) for lo, hi in bounds)
    return seen


def test_tracer_edges_on_the_image_border():
    e = np.zeros((20, 30), np.uint8)
    e[0, :] = e[-1, :] = e[:, 0] = e[:, -1] = 255  # the border itself: a closed loop
    pts, bounds, vidx = aamed.trace_chains(e)
    seen = _check_chains(e, pts, bounds, vidx)
    assert seen.sum() == np.count_nonzero(e)
    lens = bounds[:, 1] - bounds[:, 0]
    # One chain round the loop; it cuts the corners diagonally (a 4-neighbour with a free diagonal
    # beside it is a staircase corner), so at most the three corners it passes stay single pixels.
    assert lens.max() >= np.count_nonzero(e) - 3 and np.all(np.sort(lens)[:-1] == 1)
    loop = pts[bounds[np.argmax(lens), 0]: bounds[np.argmax(lens), 1]]
    assert np.abs(loop[0] - loop[-1]).max() <= 1  # it closes
    n_v = np.count_nonzero((vidx >= bounds[np.argmax(lens), 0]) & (vidx < bounds[np.argmax(lens), 1]))
    assert 5 <= n_v <= 10  # the rectangle's sides (and the cut corners), not its pixels


def test_tracer_single_pixels_and_tiny_maps():
    for shape in [(1, 1), (1, 5), (5, 1), (2, 2), (3, 3)]:
        e = np.full(shape, 255, np.uint8)
        pts, bounds, vidx = aamed.trace_chains(e)
        seen = _check_chains(e, pts, bounds, vidx)
        assert seen.all()
    e = np.zeros((9, 9), np.uint8)
    e[1, 1] = e[4, 6] = e[8, 8] = 1
    pts, bounds, _ = aamed.trace_chains(e)
    assert len(bounds) == 3 and np.all(bounds[:, 1] - bounds[:, 0] == 1)
    assert len(aamed.trace_chains(e, min_len=2)[1]) == 0
    assert len(aamed.trace_chains(np.zeros((5, 5), np.uint8))[0]) == 0


def test_tracer_closed_loop_is_one_chain_with_an_ellipse_like_polygon():
    import cv2

    e = np.zeros((200, 200), np.uint8)
    cv2.ellipse(e, (100, 100), (70, 40), 30, 0, 360, 255, 1)
    pts, bounds, vidx = aamed.trace_chains(e, min_len=10)
    _check_chains(e, pts, bounds, vidx, 10)
    assert len(bounds) == 1
    assert bounds[0, 1] - bounds[0, 0] >= 0.97 * np.count_nonzero(e)  # a staircase corner or two left out
    assert np.abs(pts[0] - pts[bounds[0, 1] - 1]).max() <= 2
    assert 12 <= len(vidx) <= 60  # DP: a few vertices per quadrant, not one per pixel
    # Every pixel is within the DP tolerance (+ rounding) of the polygon.
    poly = pts[vidx].astype(float)
    for p in pts[bounds[0, 0]: bounds[0, 1]].astype(float):
        a, b = poly[:-1], poly[1:]
        t = np.clip(np.einsum("ij,ij->i", p - a, b - a) / np.maximum(np.einsum("ij,ij->i", b - a, b - a), 1e-9), 0, 1)
        assert np.min(np.hypot(*(a + t[:, None] * (b - a) - p).T)) <= 1.0 + 1e-9


def test_tracer_junctions_give_non_branching_chains():
    e = np.zeros((60, 60), np.uint8)
    e[30, 5:55] = 255  # a horizontal line
    e[5:30, 30] = 255  # a T junction on it
    e[35:55, 10] = 255
    e[np.arange(35, 55), np.arange(35, 55)] = 255  # a diagonal
    e[45, 10:45] = 255  # crossing the vertical and the diagonal (X junctions)
    pts, bounds, vidx = aamed.trace_chains(e)
    seen = _check_chains(e, pts, bounds, vidx)
    assert seen.sum() == np.count_nonzero(e)  # every pixel in one chain
    assert len(bounds) <= 8  # a chain per branch (and a pixel or two at the crossings), not per pixel
    for lo, hi in bounds:  # a chain never turns back: at a junction it takes one branch
        steps = np.diff(pts[lo:hi], axis=0)
        if len(steps) > 1:
            assert np.all(np.einsum("ij,ij->i", steps[1:], steps[:-1]) >= 0)
    # The T's stem goes on into one arm of the bar; the other arm is a chain of its own.
    arms = [b for b in bounds if np.all(pts[b[0]: b[1], 1] == 30)]
    assert len(arms) == 1 and arms[0][1] - arms[0][0] >= 24


def test_tracer_on_random_edge_maps():
    rng = np.random.default_rng(5)
    for k in range(200):
        h, w = (int(v) for v in rng.integers(1, 60, 2))
        dens = [0.05, 0.3, 0.7, 1.0][k % 4]
        e = (rng.random((h, w)) < dens).astype(np.uint8) * int(rng.choice([1, 255]))
        min_len = float(rng.integers(0, 6))
        pts, bounds, vidx = aamed.trace_chains(e, min_len=min_len)
        seen = _check_chains(e, pts, bounds, vidx, min_len)
        if min_len == 0:
            assert seen.sum() == np.count_nonzero(e)


def test_detection_on_random_edge_like_images_never_fails():
    rng = np.random.default_rng(6)
    for k in range(30):
        h, w = (int(v) for v in rng.integers(8, 120, 2))
        img = (rng.random((h, w)) < [0.1, 0.5, 0.9][k % 3]).astype(np.uint8) * 255
        res = detect_ellipses(img)
        assert res.reason or res.ellipses


@pytest.mark.parametrize("name", ["061_0043.jpg", "097_0065.jpg"])
def test_native_equals_the_python_stages_where_a_superset_fit_replaces_a_kept_one(name):
    # on these two fixture photos duplicate suppression replaces a kept fit by one on more of its arcs
    # (AamedParams.superset_margin): the kernel does as the Python stages, with and without the rule
    from pathlib import Path

    import cv2

    path = Path(__file__).resolve().parents[2] / "data" / "prasad-subset" / "images" / name
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert img is not None, path
    found = {}
    for margin in (0.05, -1.0):
        q = AamedParams(superset_margin=margin)
        nat = aamed._run(img, q, native=True).ellipses
        py = aamed._Detector(img, q).run(native_front=True).ellipses
        assert len(nat) == len(py) >= 2, (nat, py)
        for e, f in zip(nat, py):
            assert _dist(e, f) < 1e-4 and abs(e.score - f.score) < 1e-5, (e, f)
        assert [e.score for e in nat] == sorted((e.score for e in nat), reverse=True)
        found[margin] = nat
    assert found[0.05] != found[-1.0]
