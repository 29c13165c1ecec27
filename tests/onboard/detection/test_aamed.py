import math

import numpy as np
import pytest

from onboard.detection.aamed import AamedParams, detect_ellipses
from sewerdrone.messages import Ellipse

from .helpers import assert_close, best_match, draw_ellipse, noisy

H, W = 480, 640


def blank(value: int = 170) -> np.ndarray:
    return np.full((H, W), value, np.uint8)


@pytest.mark.parametrize(
    "truth",
    [
        Ellipse(320.3, 240.6, 100.0, 60.0, math.radians(30)),
        Ellipse(200.7, 150.2, 40.0, 25.0, math.radians(-50)),
        Ellipse(400.1, 300.9, 150.0, 140.0, math.radians(80)),
        Ellipse(330.0, 250.0, 22.0, 12.0, math.radians(10)),
        Ellipse(300.5, 220.5, 180.0, 60.0, math.radians(-15)),
        Ellipse(310.2, 230.8, 60.0, 60.0, 0.0),
    ],
)
def test_recovers_filled_ellipses_of_several_sizes_and_angles(truth):
    img = noisy(draw_ellipse(blank(), truth, 60), 3.0, seed=1)
    res = detect_ellipses(img)
    assert res, res.reason
    e = best_match(res.ellipses, truth)
    # Canny puts the edge half a pixel inside or outside the drawn boundary.
    assert_close(e, truth, center_px=1.0, axis_frac=0.02, angle_rad=0.05)
    assert e.score > 0.77


def test_recovers_a_partial_arc_of_60_percent():
    truth = Ellipse(320.0, 240.0, 120.0, 80.0, math.radians(20))
    img = draw_ellipse(blank(), truth, 40, thickness=3, start_deg=0, end_deg=216)
    res = detect_ellipses(noisy(img, 2.0, seed=2))
    assert res, res.reason
    assert_close(best_match(res.ellipses, truth), truth, center_px=2.0, axis_frac=0.03, angle_rad=0.06)


def test_recovers_an_occluded_ellipse():
    import cv2

    truth = Ellipse(300.0, 250.0, 110.0, 70.0, math.radians(-25))
    img = draw_ellipse(blank(), truth, 70)
    cv2.rectangle(img, (360, 150), (460, 360), 120, -1)  # hides 28 % of the rim
    res = detect_ellipses(noisy(img, 2.0, seed=3))
    assert res, res.reason
    assert_close(best_match(res.ellipses, truth), truth, center_px=1.5, axis_frac=0.03, angle_rad=0.06)


def test_recovers_under_heavy_noise():
    truth = Ellipse(320.0, 240.0, 90.0, 55.0, math.radians(45))
    img = noisy(draw_ellipse(blank(), truth, 90), 12.0, seed=4)
    res = detect_ellipses(img)
    assert res, res.reason
    assert_close(best_match(res.ellipses, truth), truth, center_px=1.5, axis_frac=0.04, angle_rad=0.08)


def test_finds_several_ellipses_and_no_duplicates():
    truths = [
        Ellipse(150.0, 150.0, 60.0, 40.0, 0.3),
        Ellipse(450.0, 150.0, 70.0, 30.0, -0.6),
        Ellipse(320.0, 360.0, 80.0, 75.0, 1.0),
    ]
    img = blank()
    for t in truths:
        draw_ellipse(img, t, 50)
    res = detect_ellipses(noisy(img, 2.0, seed=5))
    assert len(res.ellipses) == 3, res.ellipses
    for t in truths:
        assert_close(best_match(res.ellipses, t), t, center_px=1.0)


def test_rejects_straight_edges_and_corners():
    import cv2

    img = blank()
    cv2.rectangle(img, (100, 100), (300, 250), 60, -1)
    cv2.line(img, (350, 50), (600, 400), 30, 3)
    res = detect_ellipses(noisy(img, 2.0, seed=6))
    assert not res
    assert res.reason


def test_all_black_gives_an_empty_result_with_reason():
    res = detect_ellipses(np.zeros((H, W), np.uint8))
    assert not res and len(res) == 0
    assert "no edge" in res.reason


@pytest.mark.parametrize(
    "bad, word",
    [
        (np.zeros((0, 0), np.uint8), "at least"),
        (np.zeros((H, W), np.float32), "uint8"),
        (np.zeros((H, W, 3), np.uint8), "2-D"),
        ([[0, 1], [2, 3]], "numpy array"),
    ],
)
def test_bad_input_raises_value_error_naming_gray(bad, word):
    with pytest.raises(ValueError, match="gray") as err:
        detect_ellipses(bad)
    assert word in str(err.value)


def test_unknown_parameter_is_named():
    with pytest.raises(ValueError, match="t_vall"):
        detect_ellipses(blank(), t_vall=0.8)


def test_params_validate():
    with pytest.raises(ValueError, match="t_val"):
        AamedParams(t_val=1.5)


def test_threshold_controls_acceptance():
    truth = Ellipse(320.0, 240.0, 100.0, 60.0, 0.4)
    img = draw_ellipse(blank(), truth, 40, thickness=3, start_deg=0, end_deg=150)  # 42 %: too little
    assert not detect_ellipses(img)
    assert detect_ellipses(img, t_val=0.5)


@pytest.mark.parametrize("fg, bg", [(60, 170), (170, 60)])
def test_subpixel_refinement_is_unbiased_for_both_polarities(fg, bg):
    from .helpers import render_exact

    truth = Ellipse(320.3, 240.7, 100.0, 60.0, 0.5)
    img = noisy(render_exact(truth, fg, bg), 2.0, seed=7)
    e = best_match(detect_ellipses(img).ellipses, truth)
    assert_close(e, truth, center_px=0.1, axis_frac=0.0, angle_rad=0.005)
    assert abs(e.a_px - truth.a_px) < 0.15 and abs(e.b_px - truth.b_px) < 0.15


def test_scalar_and_vectorised_region_constraints_agree():
    from onboard.detection.aamed import _Detector

    truth = [Ellipse(200.0, 200.0, 80.0, 50.0, 0.4), Ellipse(450.0, 250.0, 60.0, 55.0, -0.2)]
    img = blank()
    for t in truth:
        draw_ellipse(img, t, 50, thickness=2)
    d = _Detector(noisy(img, 6.0, seed=8), AamedParams())
    d._edges()
    assert d._chains()
    d._polygons()
    assert d._arcs()
    n = len(d.S)
    rng = np.random.default_rng(0)
    i = rng.integers(0, n, 400)
    j = rng.integers(0, n, 400)
    vec = d._region_ok(i, j)
    region = d._region_scalar()
    assert [region(int(a), int(b)) for a, b in zip(i, j)] == vec.tolist()
    assert 0 < vec.sum() < len(vec)  # both outcomes occur


def test_candidates_by_stage_narrow_down_to_the_result():
    from onboard.detection.aamed import STAGES, candidates_by_stage

    truth = [Ellipse(220.0, 200.0, 90.0, 55.0, math.radians(20)), Ellipse(470.0, 260.0, 70.0, 60.0, math.radians(-40))]
    img = blank()
    for t in truth:
        draw_ellipse(img, t, 60)
    img = noisy(img, 3.0, seed=4)
    sc = candidates_by_stage(img)
    sizes = [len(sc.by_stage[s]) for s in STAGES]
    assert sizes == sorted(sizes, reverse=True) and sizes[-1] >= len(truth)  # each stage keeps a subset
    assert sc.counts["combinations"] >= sizes[0] and sc.counts["arcs"] > 0 and sc.counts["chains"] > 0
    ref = detect_ellipses(img).ellipses
    assert len(sc.result.ellipses) == len(ref)
    for e, f in zip(sc.result.ellipses, ref):
        assert abs(e.cx_px - f.cx_px) < 1e-3 and abs(e.a_px - f.a_px) < 1e-3
    for t in truth:  # every true ellipse has a validated candidate near it
        assert min(math.hypot(e.cx_px - t.cx_px, e.cy_px - t.cy_px) for e in sc.by_stage["validated"]) < 2.0
    # the evidence maps: each stage's pixels a subset of the one before, the rims' pixels in arcs
    edges, chains, arcs = (sc.pixels[k] for k in ("edges", "chains", "arcs"))
    assert edges.shape == chains.shape == arcs.shape == img.shape and edges.dtype == bool
    assert not (chains & ~edges).any() and not (arcs & ~chains).any()
    assert 0 < arcs.sum() < chains.sum() <= edges.sum()
    for t in truth:  # a rim pixel: on the major axis' end, where Canny marks the step
        x = round(t.cx_px + t.a_px * math.cos(t.angle_rad))
        y = round(t.cy_px + t.a_px * math.sin(t.angle_rad))
        assert arcs[y - 1:y + 2, x - 1:x + 2].any()


def test_threshold_rises_as_the_ellipse_has_fewer_samples():
    from onboard.detection.aamed import _thresholds

    ell = {"a": np.array([200.0, 40.0, 12.0, 3.0]), "b": np.array([150.0, 30.0, 10.0, 2.0])}
    idx = np.arange(4)
    fixed = _thresholds(ell, idx, AamedParams(t_val=0.77, t_val_size_k=0.0))
    assert np.all(fixed == 0.77)
    p = AamedParams(t_val=0.65, t_val_size_k=1.6)
    t = _thresholds(ell, idx, p)
    n_small = np.pi * (3 * 22 - math.sqrt(46 * 42))  # the 12×10 ellipse's perimeter, ≈ 69 samples
    assert t[0] == pytest.approx(0.65 + 1.6 / math.sqrt(360))  # samples capped at max_samples
    assert t[2] == pytest.approx(0.65 + 1.6 / math.sqrt(round(n_small)))
    assert t[3] == pytest.approx(0.65 + 1.6 / 4)  # at least 16 samples
    assert np.all(np.diff(t) > 0)
    with pytest.raises(ValueError, match="t_val_size_k"):
        AamedParams(t_val_size_k=-1.0)


def test_size_dependent_threshold_refuses_what_a_fixed_one_accepts():
    truth = Ellipse(320.0, 240.0, 14.0, 12.0, 0.3)
    img = draw_ellipse(blank(), truth, 40, thickness=3, start_deg=0, end_deg=250)  # 69 % of a small rim
    assert detect_ellipses(img, t_val=0.65, t_val_size_k=0.0)
    assert not detect_ellipses(img, t_val=0.65, t_val_size_k=3.0)  # 0.65 + 3/√79 ≈ 0.99


def _dotted_rim(truth: Ellipse, step_deg: float = 2.0, seed: int = 0) -> np.ndarray:
    """A rim drawn as dark dots (radius 1.5 px) about 5 px apart: no edge chain at full resolution
    is long enough to be an arc; averaged down by 2 the dots merge into one ring."""
    import cv2

    img = blank()
    rng = np.random.default_rng(seed)
    c, s = math.cos(truth.angle_rad), math.sin(truth.angle_rad)
    for t in np.radians(np.arange(0.0, 360.0, step_deg)):
        x, y = truth.a_px * math.cos(t), truth.b_px * math.sin(t)
        u, v = truth.cx_px + c * x - s * y, truth.cy_px + s * x + c * y
        cv2.circle(img, (int(round(u * 4)), int(round(v * 4))), 6, 60, -1, cv2.LINE_AA, shift=2)
    return np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("native", [True, False])
def test_half_scale_pass_finds_a_rim_broken_at_full_resolution(native):
    from onboard.detection import aamed

    if native and aamed._native_lib() is None:
        pytest.skip("AAMED C kernel not built")
    truth = Ellipse(320.4, 240.7, 150.0, 110.0, 0.4)
    img = _dotted_rim(truth)
    big = lambda res: [e for e in res.ellipses if e.a_px > 50]  # noqa: E731
    assert not big(aamed._run(img, AamedParams(half_scale_pass=False), native=native))
    found = big(aamed._run(img, AamedParams(), native=native))
    assert len(found) == 1, found
    e = found[0]  # in full-resolution pixels: the dots' inner or outer boundary
    assert math.hypot(e.cx_px - truth.cx_px, e.cy_px - truth.cy_px) < 1.0
    assert abs(e.a_px - truth.a_px) < 3.0 and abs(e.b_px - truth.b_px) < 3.0


def test_half_scale_pass_adds_no_second_copy_of_an_ellipse_found_at_full_resolution():
    truth = [Ellipse(220.0, 200.0, 90.0, 55.0, math.radians(20)), Ellipse(470.0, 260.0, 70.0, 60.0, math.radians(-40))]
    img = blank()
    for t in truth:
        draw_ellipse(img, t, 60)
    img = noisy(img, 3.0, seed=4)
    with_half = detect_ellipses(img).ellipses
    without = detect_ellipses(img, half_scale_pass=False).ellipses
    assert len(with_half) == len(without) >= len(truth)
    for t in truth:
        assert sum(math.hypot(e.cx_px - t.cx_px, e.cy_px - t.cy_px) < 5 for e in with_half) == 1


def test_manhole_frames_have_no_half_scale_pass():
    from onboard.detection.manhole import ManholeParams

    assert ManholeParams().aamed.half_scale_pass is False
    with pytest.raises(ValueError, match="half_scale_merge_iou"):
        AamedParams(half_scale_merge_iou=1.5)


def test_graded_location_index_scores_a_fit_off_its_edge_lower():
    from onboard.detection import aamed

    from .helpers import render_exact

    truth = Ellipse(320.3, 240.7, 100.0, 60.0, 0.5)
    img = noisy(render_exact(truth, 60, 170), 2.0, seed=3)
    scores = {}
    for r in (0.0, 1.5):
        d = aamed._Detector(img, AamedParams(location_radius_px=r))
        e = d.run().ellipses[0]
        ell = {k: np.array([v, v + (1.0 if k in "ab" else 0.0)]) for k, v in
               dict(cx=e.cx_px, cy=e.cy_px, a=e.a_px, b=e.b_px, angle=e.angle_rad).items()}
        scores[r] = d._validate(ell, np.array([0, 1]))  # the fit, and the fit with both axes 1 px longer
    assert scores[0.0][1] > scores[0.0][0] - 0.01  # the paper's binary index cannot tell them apart
    assert scores[1.5][1] < scores[1.5][0] - 0.12
    with pytest.raises(ValueError, match="location_radius_px"):
        AamedParams(location_radius_px=2.0)


def _fits(rows):
    """A fitted-candidate table as ``aamed_validation._select`` takes it: rows of
    ``(cx, cy, a, b, angle, arcs)``."""
    lens = np.array([len(r[5]) for r in rows])
    ell = {k: np.array([r[n] for r in rows], float) for n, k in enumerate(("cx", "cy", "a", "b", "angle"))}
    ell["flat"] = np.array([a for r in rows for a in r[5]], np.intp)
    ell["group_len"] = lens
    ell["starts"] = np.r_[0, np.cumsum(lens)[:-1]]
    return ell


@pytest.mark.parametrize("margin, drop, kept_b", [
    (0.05, 0.03, 40.8),   # the fit on arcs {0, 1, 2} replaces the one on {0, 1}: it holds all of them and more
    (0.05, 0.08, 40.0),   # scores more than the margin below it: the first stays
    (-1.0, 0.03, 40.0),   # replacement off (the manhole frames' rule)
])
def test_a_fit_on_a_superset_of_arcs_replaces_a_kept_one_scoring_within_the_margin(margin, drop, kept_b):
    from onboard.detection.aamed_validation import _select

    ell = _fits([(100.0, 80.0, 50.0, 40.0, 0.3, (0, 1)),        # the best score, two arcs
                 (100.5, 80.2, 50.9, 40.8, 0.3, (0, 1, 2)),     # the same ellipse on three arcs
                 (300.0, 80.0, 30.0, 20.0, 0.0, (5,))])         # another ellipse, last
    score = np.array([0.80, 0.80 - drop, 0.70])
    out = _select(ell, np.arange(3), score, AamedParams(superset_margin=margin))
    assert [round(e.b_px, 1) for e in out] == [kept_b, 20.0]
    assert [e.score for e in out] == sorted((e.score for e in out), reverse=True)


def test_a_superset_fit_in_conflict_with_two_kept_ones_or_sharing_no_arc_replaces_none():
    from onboard.detection.aamed_validation import _select

    p = AamedParams()
    # arcs {0, 1, 2, 3} hold both kept fits' arcs: two conflicts, dropped
    ell = _fits([(100.0, 80.0, 50.0, 40.0, 0.3, (0, 1)), (160.0, 80.0, 20.0, 15.0, 0.0, (2, 3)),
                 (100.5, 80.2, 50.9, 40.8, 0.3, (0, 1, 2, 3))])
    out = _select(ell, np.arange(3), np.array([0.80, 0.79, 0.78]), p)
    assert sorted(round(e.b_px, 1) for e in out) == [15.0, 40.0]
    # the same ellipse by the clustering rule on other arcs (4, 5, 6) is not a superset: dropped
    ell = _fits([(100.0, 80.0, 50.0, 40.0, 0.3, (0, 1)), (100.5, 80.2, 50.9, 40.8, 0.3, (4, 5, 6))])
    out = _select(ell, np.arange(2), np.array([0.80, 0.79]), p)
    assert [round(e.b_px, 1) for e in out] == [40.0]
    with pytest.raises(ValueError, match="superset_margin"):
        AamedParams(superset_margin=math.nan)


def test_manhole_frames_keep_the_higher_score_among_duplicates():
    from onboard.detection.manhole import ManholeParams

    assert ManholeParams().aamed.superset_margin < 0
