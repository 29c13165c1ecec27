"""AAMED: arc adjacency matrix-based fast ellipse detection (Meng, Li et al., IEEE TIP 2020), our own
numpy implementation (thesis §4.2.2.2 steps 1–5).

Stages (the paper's section in brackets):

1. Arc extraction [III-A]: 7×7 Gaussian blur (σ 0.75); Canny with the paper code's adaptive thresholds
   (a 64-bin histogram of |dx|+|dy| on a 1/10-size copy, high = the bins holding 70 % of the pixels
   scaled to 0–255, low = 0.4·high); non-branching edge chains (OpenCV's ``findContours`` walks an
   open chain out and back: we keep each pixel's first visit and cut where the walk revisits pixels);
   Douglas–Peucker polygons; arc segmentation by convexity and curvature: a DP vertex continues an arc
   when the next segment turns the same way as the arc by at most θ_fsa and their lengths differ by at
   most a factor λ.
2. Arc adjacency matrix [III-B]: every arc is oriented so that it turns with a positive cross product
   (x right, y down); arc ``j`` may follow arc ``i`` when ``j``'s start is within the L1 chords of both
   arcs (or ``gap_px``) of ``i``'s end (scipy ``cKDTree`` over arc ends), the pair meets the region constraint (each arc lies on the
   inner side of the other's chord and end tangents) and the curvature constraint (the turn across the
   junction is convex and bounded). The matrix is kept as successor lists (nearest first).
3. Candidates [III-C]: posterior arc search along the adjacency from every arc of at least three DP
   segments (which also yields every anterior combination: the anterior search from an arc is the
   posterior search from the combination's first arc), with bidirectional verification of every new
   arc against every arc already in the combination.
4. Fitting [III-D]: prefix sums of the 15 moments ``x^p y^q`` (p + q ≤ 4) of the conic design vector
   ``[x², xy, y², x, y, 1]`` along the edge pixels, kept at the arc ends (the cumulative matrices), so the
   6×6 scatter matrix of any arc or combination is a sum of differences of two prefix rows; all candidates are then fitted at
   once by the direct least-squares ellipse fit (Fitzgibbon et al., in Halíř and Flusser's stable form;
   the one positive eigenvalue as the largest root of the 3×3 cubic, no general eigen-solver).
5. Validation [III-E]: up to 360 samples on each fitted ellipse; a sample scores 0.5 when no pixel of
   an edge chain is within 1 px (location index; edge fragments shorter than a chain give no credit,
   as in the paper's code, whose map holds only the kept contours), else
   ``|1 − (2/π)·acos|cos ∠(gradient, ellipse normal)||`` (gradient index) ``g``; on photos (ours,
   ``location_radius_px``) the location credit is graded, ``0.5 + (g − 0.5)·max(0, 1 − d/1.5)`` with ``d``
   the sample's distance from the nearest chain pixel's centre, so that a fit one pixel off its edge
   earns a third of the credit of one on it; samples are weighted by
   ``m/(m² cos²φ + sin²φ)``, ``m = max(b/a, 0.4)`` (weight index); ellipses refused first by the
   shape index of the paper's code: ``a·b ≥ k·√(a² + b²)`` with ``k = 2·T_dp/(√2 − 1)`` ≈ 6.83 px
   (``T_dp = √2``) and ``b/a ≥ 0.2``. Accept when the weighted mean over the samples inside the image
   exceeds ``T_val + k/√n`` for its ``n`` samples (ours; the paper's fixed ``T_val`` = 0.77 is ``k`` = 0, which
   the manhole frames keep; photos: 0.545 + 1.6/√n, so 0.63 for the largest ellipses, 0.75 at r ≈ 10 px,
   on the graded scores: a mean of fewer samples passes by chance more easily). (Passes of 48, then 120 samples first drop the
   candidates more than 0.1, then 0.05 below the threshold.)
6. Duplicate suppression: by decreasing score, an accepted ellipse is dropped when it shares an arc
   with one kept before it (the paper's code lets an arc of an accepted ellipse start no further
   search), or when centre, axes and angle are within the clustering tolerances of the paper's code.
   Ours (``AamedParams.superset_margin``): one in conflict with a single kept ellipse that holds all of
   its arcs and more, scoring at most the margin below it, replaces it.
7. Sub-pixel refinement (ours, for metric use): each accepted ellipse is refitted to the gradient
   maxima along its normals, which removes Canny's half-pixel bias towards the bright side.
8. Half-scale pass (ours, ``AamedParams.half_scale_pass``): stages 1–7 again on the image downscaled by 2
   (pixel areas averaged); the rim of a large ellipse whose edges break into pieces at full resolution
   (texture, highlights, low contrast) is often one arc there. Its ellipses, scaled back, are added where
   no full-resolution ellipse covers them (filled-area overlap IoU ≤ 0.5).

Coordinates: ``x`` = column (right), ``y`` = row (down), pixels; angles in radians from +x towards +y.

Parts: this module holds the parameters, the entry point and ``_Detector``, which runs the stages of
``aamed_arcs`` (1), ``aamed_grouping`` (2–3), ``aamed_fitting`` (4) and ``aamed_validation`` (5–7) on one
image; ``aamed_native`` wraps the C kernel.

Two implementations of the same stages: the C kernel (``onboard/detection/native/aamed.c``, used
when built) and this module's numpy/OpenCV code (the fallback; ``SEWERDRONE_NO_NATIVE=1`` forces it).
They differ in one place, the edge chains of stage 1: the kernel walks the Canny map itself (each
edge pixel once, 8-connected, straight on first, a staircase corner's diagonal preferred, both ways
from the first pixel of a chain in raster order) instead of cutting findContours' out-and-back walks,
and its Douglas–Peucker measures distances to the segment rather than the line. Every later stage
gives the same result on the same chains (``_Detector.run(native_front=True)`` runs the Python stages
on the kernel's chains; the tests compare them), and the kernel's Canny suppression and hysteresis give
cv2.Canny's edges.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields, replace

import numpy as np

from onboard.detection.aamed_arcs import ArcStage
from onboard.detection.aamed_common import _SCRATCH, _scratch_index_image  # noqa: F401  (tests reach the buffers here)
from onboard.detection.aamed_fitting import (  # noqa: F401  (the fits, also for callers of this module)
    FittingStage, _conic_to_params, _dedupe_fits, _direct_fit, _direct_fit_fast, _ellipse_distance, _subset,
    fit_ellipse_points,
)
from onboard.detection.aamed_grouping import GroupingStage
from onboard.detection.aamed_native import (  # noqa: F401  (the kernel's entry points, re-exported)
    _MAX_ARCS_NATIVE, _NATIVE_PARAMS, KernelStage, _native_lib, canny_native, release_native_buffers, trace_chains,
    uses_native, why_not_native,
)
from onboard.detection.aamed_validation import ValidationStage, _same_ellipse, _select  # noqa: F401
from onboard.detection.result import EllipseResult, check_gray, normalize_ellipse

__all__ = ["AamedParams", "detect_ellipses"]


@dataclass(frozen=True)
class AamedParams:
    """Tunables of AAMED; the first three are the paper's defaults used by all its demos.

    Attributes
    ----------
    theta_fsa_rad : float
        Largest turn between two consecutive DP segments of one arc (θ_fsa).
    length_ratio : float
        Largest length ratio of two consecutive DP segments of one arc (λ).
    t_val, t_val_size_k : float
        Validation threshold on the score of an ellipse with ``n`` samples (about its perimeter in px,
        16 to ``max_samples``): ``t_val + t_val_size_k / √n``. The paper uses a fixed 0.77
        (``t_val_size_k`` 0). The score is a mean over the samples, whose spread on edges that are not
        an ellipse shrinks as 1/√n: a fixed threshold lets a small ellipse pass by chance more easily
        than a large one, and refuses partly covered large ones whose visible part fits well. Defaults
        0.545 and 1.6 (for the graded location index, ``location_radius_px``; with the binary one it
        was 0.65 and 1.6): 0.63 at 360 samples, 0.705 at 100 (r ≈ 16 px), 0.75 at 63 (r ≈ 10 px); on
        prasad-dev the size term took F 0.511 → 0.519, P 0.728 → 0.765 at the same recall. The manhole
        frames keep 0.77 and 0 (``MANHOLE_AAMED_RULES``): their far rims are small and their clutter is
        the manhole filter's job.
    blur_ksize, blur_sigma : int, float
        Gaussian smoothing.
    canny_percentile, canny_low_ratio, canny_min_high : float
        Adaptive Canny as the paper's code: on a 1/10-size copy, a 64-bin histogram of |dx|+|dy|;
        the high threshold is the count of bins holding the lowest ``canny_percentile`` of the pixels,
        scaled to 0–255 (so 4–255 in Sobel units), low = ratio × high; the high threshold never goes
        below ``canny_min_high``.
    dp_epsilon_px : float
        Douglas–Peucker tolerance, ``T_dp = √2`` as the paper's code (its fixed-tolerance polygons, and the
        value its shape index ``2·T_dp/(√2 − 1)`` is derived from; its adaptive polygons allow 1–1.9 px by
        segment length and direction). A tighter polygon follows the pixel staircase, whose false turns
        break arcs by convexity and the length ratio.
    min_chain_px : float
        Edge chains with fewer pixels are noise (2·θ_fsa / (1 − cos(θ_fsa/2)) ≈ 15.6 with the defaults).
    gap_px, gap_chord_factor : float
        Largest gap between the end of one arc and the start of the next in one combination:
        ``max(gap_px, gap_chord_factor × the shorter of the two arcs' chords)``, chords in L1 (the
        paper's code searches the next arc within the first arc's L1 chord, so that larger arcs bridge
        larger gaps; the shorter chord keeps an 8-pixel fragment from jumping a 100-pixel gap).
    tangent_tol_rad : float
        Slack of the region and curvature constraints (DP segment directions are not tangents).
    max_join_turn_rad : float
        Largest turn from one arc's end direction to the next arc's start direction.
    max_arcs : int
        Most arcs in one combination.
    max_successors : int
        Only the nearest adjacent arcs after each arc are followed.
    min_root_segments : int
        Arcs with fewer DP segments neither start a combination nor stand alone as a candidate.
    min_single_turn_rad : float
        A single arc is a candidate by itself when it turns at least this much.
    max_candidates : int
        Bound on the combinations fitted per image (keeps the worst case bounded).
    fit_tol_px : float
        Largest mean distance of a combination's DP vertices from its fitted ellipse.
    min_semi_minor_px, max_semi_major_px, min_axis_ratio : float
        Plausible sizes and b/a (the paper code's shape index refuses b/a < 0.2).
    shape_index_px : float
        The paper code's shape index on the semi-axes: refuse ``a·b < k·√(a² + b²)`` with
        ``k = 2·T_dp/(√2 − 1)``, ``T_dp = √2`` its polygon tolerance, so ≈ 6.83 px: circles of radius
        below ≈ 9.7 px and ellipses with ``b`` below ≈ 6.8 px are too small for their DP polygon to tell
        them from a corner (0 turns it off).
    max_samples : int
        Validation samples per ellipse (fewer on small ellipses: about one per pixel of perimeter).
    cluster_center_frac, cluster_axis_frac, cluster_angle_rad, cluster_min_center_px, cluster_min_axis_px : float
        Two accepted ellipses are duplicates when they share an arc (the same edge pixels cannot lie
        on two ellipses), or when their centres differ by at most ``cluster_center_frac`` of the
        smaller semi-minor axis (at least ``cluster_min_center_px``), their axes by at most
        ``cluster_axis_frac`` of the axis (at least ``cluster_min_axis_px``) and their angles by at
        most ``cluster_angle_rad`` (not compared when either has b/a ≥ 0.8). The defaults are the
        paper code's clustering (it states them on full axes: 12 % of the minor axis or 3.6 px for the
        centre, 12 % or 10 px for the axes, 30°); the higher score stays.
    refine : bool
        Refit each accepted ellipse to sub-pixel edge points (the gradient maximum along the normal
        at each sample, parabolic interpolation): removes Canny's half-pixel bias towards the bright
        side. An addition to the paper, for metric accuracy.
    location_radius_px : float
        The location index graded by distance (ours): a sample with a chain pixel in its 3×3 earns
        ``max(0, 1 − d / location_radius_px)`` of its gradient index's credit above 0.5, ``d`` the distance
        (px) from the sample to the nearest chain pixel's centre (at most 1.5: the 3×3 around the rounded
        sample holds every centre that near); 0 is the paper's binary index (full credit anywhere in the
        3×3). The binary index scores a fit 1 px off its edge as one on it, so rough fits of an ellipse,
        which miss the IoU > 0.8 rule, pass as easily as good ones. On prasad-dev, with ``t_val`` 0.545
        for the lower scores: F 0.532 → 0.546 (P 0.757 → 0.764, R 0.410 → 0.425; with the half-scale
        pass). The manhole frames keep the binary index (``MANHOLE_AAMED_RULES``).
    half_scale_pass : bool
        Also detect on the image downscaled by 2 (``cv2.INTER_AREA``; images of at least 32 px a side)
        and add its ellipses, scaled back, that overlap no full-resolution one by more than
        ``half_scale_merge_iou`` (filled-area IoU). Large rims broken at full resolution are often whole
        there; small ellipses fall under the shape index at half scale, so it adds large ones only. On
        prasad-dev F 0.519 → 0.532 (R 0.392 → 0.410, P 0.765 → 0.757) for about a quarter more time.
        Off for the manhole frames (``MANHOLE_AAMED_RULES``): their rims are continuous and their time
        budget is the camera's.
    half_scale_merge_iou : float
        See ``half_scale_pass``.
    superset_margin : float
        Duplicate suppression (ours): an accepted ellipse in conflict with a single kept one (sharing
        arcs with it, or the same by the clustering tolerances) that holds every arc of the kept one and
        more replaces it when it scores at least this much below it; the ellipses stay by decreasing
        score. The kept one was the better score on less of the outline: among the selection misses on
        prasad-dev, the ellipse kept instead of a label's fit was nearly always a rougher fit of the same
        label (IoU 0.57–0.89 with it). On prasad-dev F 0.546 → 0.550 (P 0.764 → 0.771, R 0.425 → 0.427;
        both halves: even 0.506 → 0.511, odd 0.579 → 0.582); 0.05 and 0.1 give the same. Negative turns
        it off, as the manhole frames do (``MANHOLE_AAMED_RULES``: it cost one rim on the simulator frames).
    """

    theta_fsa_rad: float = math.pi / 3
    length_ratio: float = 3.4
    t_val: float = 0.545
    t_val_size_k: float = 1.6
    blur_ksize: int = 7
    blur_sigma: float = 0.75
    canny_percentile: float = 0.7
    canny_low_ratio: float = 0.4
    canny_min_high: float = 0.0
    dp_epsilon_px: float = math.sqrt(2.0)
    min_chain_px: float = 2 * (math.pi / 3) / (1 - math.cos(math.pi / 6))
    gap_px: float = 0.0
    gap_chord_factor: float = 1.0
    tangent_tol_rad: float = 0.35
    max_join_turn_rad: float = 2.0
    max_arcs: int = 6
    max_successors: int = 4
    min_root_segments: int = 3
    min_single_turn_rad: float = math.pi / 2  # also the least total turn of a combination
    max_candidates: int = 3000
    fit_tol_px: float = 1.5
    min_semi_minor_px: float = 4.0
    max_semi_major_px: float = 2000.0
    min_axis_ratio: float = 0.2
    shape_index_px: float = 2 * math.sqrt(2) / (math.sqrt(2) - 1)
    max_samples: int = 360
    cluster_center_frac: float = 0.24
    cluster_axis_frac: float = 0.12
    cluster_angle_rad: float = math.pi / 6
    cluster_min_center_px: float = 3.6
    cluster_min_axis_px: float = 5.0
    refine: bool = True
    location_radius_px: float = 1.5
    half_scale_pass: bool = True
    half_scale_merge_iou: float = 0.5
    superset_margin: float = 0.05

    def __post_init__(self) -> None:
        if not (0 < self.theta_fsa_rad < math.pi / 2 + 1e-9):
            raise ValueError(f"theta_fsa_rad must be in (0, π/2], got {self.theta_fsa_rad}")
        if self.length_ratio < 1:
            raise ValueError(f"length_ratio must be ≥ 1, got {self.length_ratio}")
        if not (0 < self.t_val < 1):
            raise ValueError(f"t_val must be in (0, 1), got {self.t_val}")
        if not (self.t_val_size_k >= 0):
            raise ValueError(f"t_val_size_k must be ≥ 0, got {self.t_val_size_k}")
        if self.blur_ksize < 1 or self.blur_ksize % 2 == 0:
            raise ValueError(f"blur_ksize must be odd and ≥ 1, got {self.blur_ksize}")
        if not (0 < self.canny_percentile < 1):
            raise ValueError(f"canny_percentile must be in (0, 1), got {self.canny_percentile}")
        if self.dp_epsilon_px <= 0:
            raise ValueError(f"dp_epsilon_px must be positive, got {self.dp_epsilon_px}")
        if self.max_arcs < 1:
            raise ValueError(f"max_arcs must be ≥ 1, got {self.max_arcs}")
        if self.max_samples < 8:
            raise ValueError(f"max_samples must be ≥ 8, got {self.max_samples}")
        if not (self.gap_px >= 0 and self.gap_chord_factor >= 0) or self.gap_px + self.gap_chord_factor <= 0:
            raise ValueError(f"gap_px and gap_chord_factor must be ≥ 0, not both 0, got {self.gap_px}, {self.gap_chord_factor}")
        if not (self.shape_index_px >= 0):
            raise ValueError(f"shape_index_px must be ≥ 0, got {self.shape_index_px}")
        if not (0 <= self.location_radius_px <= 1.5):
            raise ValueError(f"location_radius_px must be in [0, 1.5], got {self.location_radius_px}")
        if not math.isfinite(self.superset_margin):
            raise ValueError(f"superset_margin must be finite, got {self.superset_margin}")
        if not (0 <= self.half_scale_merge_iou <= 1):
            raise ValueError(f"half_scale_merge_iou must be in [0, 1], got {self.half_scale_merge_iou}")

def detect_ellipses(
    gray: np.ndarray, params: AamedParams | None = None, *, mask: np.ndarray | None = None, **overrides
) -> EllipseResult:
    """Detect ellipses in a grayscale image with AAMED.

    Parameters
    ----------
    gray : (H, W) uint8
        Grayscale (undistorted) image.
    params : AamedParams, optional
        Tunables; keyword ``overrides`` replace single fields (``detect_ellipses(g, t_val=0.8)``).
    mask : (H, W) bool or uint8, optional
        Where to look: edges outside it are dropped, and validation ignores samples outside it (as
        samples outside the image).

    Returns
    -------
    EllipseResult
        Ellipses (``sewerdrone.messages.Ellipse``: centre x right / y down in px, semi-axes a ≥ b,
        angle in radians, score in [0, 1]) by decreasing score; falsy with the reason when none.
    """
    gray = check_gray(gray)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != gray.shape:
            raise ValueError(f"mask must have the shape of gray {gray.shape}, got {mask.shape}")
        mask = mask.astype(bool, copy=False)
    p = params if params is not None else AamedParams()
    if overrides:
        names = {f.name for f in fields(AamedParams)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(f"unknown AAMED parameter(s) {unknown}; known: {sorted(names)}")
        p = replace(p, **overrides)
    return _run(gray, p, mask)


def _run(gray: np.ndarray, p: AamedParams, mask: np.ndarray | None = None, *, native: bool | None = None) -> EllipseResult:
    """One detection on a checked image: the C kernel when it is built and can take ``p`` (``native``
    None), or forced either way (``native=True`` raises when the kernel is unavailable)."""
    lib = _native_lib()
    if native is None:
        native = lib is not None and p.max_arcs <= _MAX_ARCS_NATIVE
    elif native and lib is None:
        raise RuntimeError(f"the AAMED C kernel is unavailable: {why_not_native()}")
    elif native and p.max_arcs > _MAX_ARCS_NATIVE:
        raise ValueError(f"the AAMED C kernel takes max_arcs ≤ {_MAX_ARCS_NATIVE}, got {p.max_arcs}")
    d = _Detector(gray, p, mask)
    return d.run_native(lib) if native else d.run()


_POLY_COS, _POLY_SIN = np.cos(np.arange(72) * (2 * np.pi / 72)), np.sin(np.arange(72) * (2 * np.pi / 72))


def _polygon(e) -> np.ndarray:
    """The 72-gon inscribed in ellipse ``e`` (float32 (72, 2) x, y)."""
    c, s = math.cos(e.angle_rad), math.sin(e.angle_rad)
    x, y = e.a_px * _POLY_COS, e.b_px * _POLY_SIN
    out = np.empty((72, 2), np.float32)
    out[:, 0] = e.cx_px + c * x - s * y
    out[:, 1] = e.cy_px + s * x + c * y
    return out


def _filled_iou(e, f) -> float:
    """Intersection over union of two filled ellipses (their 72-gons; 0 when their bounding circles
    are apart)."""
    import cv2

    if math.hypot(e.cx_px - f.cx_px, e.cy_px - f.cy_px) >= e.a_px + f.a_px:
        return 0.0
    inter, _ = cv2.intersectConvexConvex(_polygon(e), _polygon(f))
    area = math.pi * (e.a_px * e.b_px + f.a_px * f.b_px) * (72 / (2 * math.pi)) * math.sin(2 * math.pi / 72)
    union = area - inter
    return float(inter / union) if union > 0 else 0.0


def _thresholds(ell: dict[str, np.ndarray], idx: np.ndarray, p: AamedParams) -> np.ndarray:
    """The acceptance threshold of each fitted ellipse ``idx``: ``t_val + t_val_size_k / √n``, ``n`` the
    sample count of its full validation (its perimeter in px, 16 to ``max_samples``)."""
    if not p.t_val_size_k > 0:
        return np.full(len(idx), p.t_val)
    a, b = ell["a"][idx], ell["b"][idx]
    n = np.clip(np.rint(np.pi * (3 * (a + b) - np.sqrt((3 * a + b) * (a + 3 * b)))), 16, p.max_samples)
    return p.t_val + p.t_val_size_k / np.sqrt(n)


#: The stages whose surviving candidates :func:`candidates_by_stage` reports, in pipeline order.
STAGES = ("fitted", "shape", "fit_tol", "deduped", "validated")


@dataclass(frozen=True)
class StageCandidates:
    """The candidates of one detection after each stage (for diagnosis: where a true ellipse was lost).

    Attributes
    ----------
    by_stage : dict[str, tuple[Ellipse, ...]]
        For each name of :data:`STAGES`: the fitted ellipses (px, unrefined, score 1) still in the run
        after it: ``fitted`` (every arc combination with an ellipse of plausible size), ``shape``
        (the shape index, b/a and centre rules), ``fit_tol`` (DP vertices within ``fit_tol_px``),
        ``deduped`` (one fit per cell), ``validated`` (score > ``t_val``; duplicates not yet removed).
    counts : dict[str, int]
        Edge chains, arcs, adjacent arc pairs and arc combinations of the run.
    result : EllipseResult
        The detection itself (the Python stages on the C tracer's chains when the kernel is built,
        which give the kernel's result to rounding, else the fallback).
    pixels : dict[str, (H, W) bool]
        The full-resolution pass's evidence, each a subset of the one before: ``edges`` (the Canny
        map), ``chains`` (the pixels of the edge chains kept, at least ``min_chain_px`` long) and
        ``arcs`` (the pixels of the arcs cut from them); all False where a stage found nothing.
    """

    by_stage: dict
    counts: dict
    result: EllipseResult
    pixels: dict


def candidates_by_stage(gray: np.ndarray, params: AamedParams | None = None) -> StageCandidates:
    """Run AAMED on ``gray`` and keep the candidates after every stage (:class:`StageCandidates`); slower
    than :func:`detect_ellipses` (Python stages), for diagnosis and benchmarks only."""
    from onboard.detection.result import normalize_ellipse

    gray = check_gray(gray)
    p = params if params is not None else AamedParams()
    d = _Detector(gray, p)
    result = d.run(native_front=_native_lib() is not None)
    ell = getattr(d, "ell", None)
    by_stage = {}
    for name in STAGES:
        idx = d.stages.get(name, np.zeros(0, np.intp)) if ell is not None else ()
        by_stage[name] = tuple(normalize_ellipse(float(ell["cx"][i]), float(ell["cy"][i]), float(ell["a"][i]), float(ell["b"][i]),
                                                 float(ell["angle"][i]), 1.0) for i in idx)
    counts = {"chains": len(getattr(d, "chain_lo", ())), "arcs": len(getattr(d, "turn", ())),
              "adjacent": int(getattr(d, "n_adjacent", 0)), "combinations": len(ell["a"]) if ell is not None else 0}
    return StageCandidates(by_stage, counts, result, _stage_pixels(d))


def _stage_pixels(d: _Detector) -> dict:
    """The edge, chain and arc pixels of a run of ``d`` (:attr:`StageCandidates.pixels`)."""
    edges = np.asarray(d.edges) > 0
    chains = np.zeros_like(edges)
    arcs = np.zeros_like(edges)
    P = getattr(d, "P", None)
    if P is not None and len(P):
        chains[P[:, 1], P[:, 0]] = True
        lo, hi = getattr(d, "arc_lo", ()), getattr(d, "arc_hi", ())
        if len(lo):
            # an arc is the run P[lo..hi] of one chain: mark the runs with a difference array
            run = np.zeros(len(P) + 1, np.int64)
            np.add.at(run, np.minimum(lo, hi), 1)
            np.add.at(run, np.maximum(lo, hi) + 1, -1)
            on = np.cumsum(run[:-1]) > 0
            arcs[P[on, 1], P[on, 0]] = True
    return {"edges": edges, "chains": chains, "arcs": arcs}


class _Detector(ArcStage, GroupingStage, FittingStage, ValidationStage, KernelStage):
    """One run of AAMED on one image: the stages (their modules ``aamed_arcs``, ``aamed_grouping``,
    ``aamed_fitting``, ``aamed_validation``, ``aamed_native``) share the image's arrays on ``self``."""

    def __init__(self, gray: np.ndarray, p: AamedParams, mask: np.ndarray | None = None) -> None:
        self.gray = gray
        self.mask = mask
        self.p = p
        self.h, self.w = gray.shape
        self.timings: dict[str, float] = {}
        self.stages: dict[str, np.ndarray] = {}  # candidate indices into self.ell after each stage (run())

    def run(self, *, native_front: bool = False) -> EllipseResult:
        """The Python stages (on the C tracer's chains with ``native_front``), and the half-scale pass."""
        return self._with_half_scale(self._run_stages(native_front=native_front),
                                     lambda d: d._run_stages(native_front=native_front))

    def run_native(self, lib) -> EllipseResult:
        """The C kernel (:meth:`KernelStage._run_kernel`), and the half-scale pass."""
        return self._with_half_scale(self._run_kernel(lib), lambda d: d._run_kernel(lib))

    def _with_half_scale(self, full: EllipseResult, detect) -> EllipseResult:
        """``full`` with the ellipses of ``detect`` on a detector of the image downscaled by 2 added, scaled
        back, where they overlap none of ``full``'s by more than ``half_scale_merge_iou`` (stage 8)."""
        import cv2

        p = self.p
        if not p.half_scale_pass or min(self.h, self.w) < 32:
            return full
        t0 = time.perf_counter()
        hw, hh = self.w // 2, self.h // 2
        small = cv2.resize(self.gray, (hw, hh), interpolation=cv2.INTER_AREA)
        mask = None
        if self.mask is not None:
            mask = cv2.resize(self.mask.astype(np.uint8), (hw, hh), interpolation=cv2.INTER_NEAREST).astype(bool)
        half = detect(_Detector(small, p, mask))
        sx, sy = self.w / hw, self.h / hh
        found = list(full.ellipses)
        added = []
        iou = p.half_scale_merge_iou
        for e in half.ellipses:
            # pixel centres: x_full + 0.5 = (x_half + 0.5)·sx
            f = normalize_ellipse((e.cx_px + 0.5) * sx - 0.5, (e.cy_px + 0.5) * sy - 0.5, e.a_px * sx, e.b_px * sy,
                                  e.angle_rad, e.score)
            af = f.a_px * f.b_px
            # IoU ≤ the ratio of the areas, and 0 when the bounding circles are apart: most pairs need no polygons
            near = [k for k in found if min(af, k.a_px * k.b_px) > iou * max(af, k.a_px * k.b_px)
                    and math.hypot(f.cx_px - k.cx_px, f.cy_px - k.cy_px) < f.a_px + k.a_px]
            if all(_filled_iou(f, k) <= iou for k in near):
                added.append(f)
        tm = dict(full.timings_ms)
        tm["half_scale"] = (time.perf_counter() - t0) * 1e3
        if "total" in tm:
            tm["total"] += tm["half_scale"]
        if not added:
            return EllipseResult(full.ellipses, full.reason, tm)
        out = sorted(found + added, key=lambda e: -e.score)
        return EllipseResult(tuple(out), "", tm)

    def _run_stages(self, *, native_front: bool = False) -> EllipseResult:
        p = self.p
        tm = self.timings
        t0 = time.perf_counter()
        self._edges()
        t1 = time.perf_counter()
        tm["edges"] = (t1 - t0) * 1e3
        if native_front:
            if not self._native_front():
                return self._empty("no edge chains in the image (flat or too smooth)")
        elif not self._chains():
            return self._empty("no edge chains in the image (flat or too smooth)")
        else:
            self._polygons()
        t2 = time.perf_counter()
        tm["chains"] = (t2 - t1) * 1e3
        if not self._arcs():
            return self._empty("no curved arcs among the edges")
        t3 = time.perf_counter()
        tm["arcs"] = (t3 - t2) * 1e3
        self._adjacency()
        groups = self._candidates()
        t4 = time.perf_counter()
        tm["grouping"] = (t4 - t3) * 1e3
        if not groups:
            return self._empty(f"no arc combination among {len(self.S)} arcs")
        self._prefix_moments()
        ell = self._fit(groups)
        self.ell = ell
        ok = ell["ok"]
        ok &= (ell["b"] >= p.min_semi_minor_px) & (ell["a"] <= p.max_semi_major_px)
        self.stages["fitted"] = np.flatnonzero(ok)
        ok &= ell["b"] >= p.min_axis_ratio * ell["a"]  # shape index
        ok &= ell["a"] * ell["b"] >= p.shape_index_px * np.hypot(ell["a"], ell["b"])
        ok &= (ell["cx"] > -ell["a"]) & (ell["cx"] < self.w + ell["a"])
        ok &= (ell["cy"] > -ell["a"]) & (ell["cy"] < self.h + ell["a"])
        idx = np.flatnonzero(ok)
        self.stages["shape"] = idx
        if len(idx):
            err = self._fit_error(_subset(ell, idx))
            good_fit = err <= p.fit_tol_px
            idx, err = idx[good_fit], err[good_fit]
            self.stages["fit_tol"] = idx
            idx = _dedupe_fits(ell, idx, err)
        self.stages["deduped"] = idx
        t5 = time.perf_counter()
        tm["fitting"] = (t5 - t4) * 1e3
        if len(idx) == 0:
            return self._empty(f"none of {len(groups)} arc combinations fits an ellipse")
        # Coarse passes first (48, then 120 samples, with margins of 0.1 and 0.05 under T_val): most
        # candidates from texture fail them by far, and only the promising ones get every sample.
        if len(idx) > 8:
            coarse = self._validate(ell, idx, 48)
            idx = idx[coarse > _thresholds(ell, idx, p) - 0.1]
        if len(idx) > 8 and p.max_samples > 120:
            coarse = self._validate(ell, idx, 120)
            idx = idx[coarse > _thresholds(ell, idx, p) - 0.05]
        score = self._validate(ell, idx) if len(idx) else np.zeros(0)
        good = score > _thresholds(ell, idx, p)
        t6 = time.perf_counter()
        tm["validation"] = (t6 - t5) * 1e3
        if not good.any():
            best = f"best score {score.max():.2f}" if len(score) else "none close"
            return self._empty(f"no ellipse passed validation ({best} ≤ T_val {p.t_val:.2f})")
        idx, score = idx[good], score[good]
        self.stages["validated"] = idx
        found = _select(ell, idx, score, p)
        if p.refine:
            found = self._refine_all(found)
        tm["clustering"] = (time.perf_counter() - t6) * 1e3
        tm["total"] = (time.perf_counter() - t0) * 1e3
        return EllipseResult(tuple(found), "", dict(tm))

    def _empty(self, reason: str) -> EllipseResult:
        return EllipseResult((), reason, dict(self.timings))
