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
   ``|1 − (2/π)·acos|cos ∠(gradient, ellipse normal)||`` (gradient index); samples are weighted by
   ``m/(m² cos²φ + sin²φ)``, ``m = max(b/a, 0.4)`` (weight index); ellipses refused first by the
   shape index of the paper's code: ``a·b ≥ k·√(a² + b²)`` with ``k = 2·T_dp/(√2 − 1)`` ≈ 6.83 px
   (``T_dp = √2``) and ``b/a ≥ 0.2``. Accept when the weighted mean over the samples inside the image
   exceeds ``T_val`` = 0.77. (Passes of 48, then 120 samples first drop the candidates more than 0.1,
   then 0.05 below the threshold.)
6. Duplicate suppression: by decreasing score, an accepted ellipse is dropped when it shares an arc
   with one kept before it (the paper's code lets an arc of an accepted ellipse start no further
   search), or when centre, axes and angle are within the clustering tolerances of the paper's code.
7. Sub-pixel refinement (ours, for metric use): each accepted ellipse is refitted to the gradient
   maxima along its normals, which removes Canny's half-pixel bias towards the bright side.

Coordinates: ``x`` = column (right), ``y`` = row (down), pixels; angles in radians from +x towards +y.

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
import threading
import time
from dataclasses import dataclass, fields, replace

import numpy as np

from onboard.detection.result import EllipseResult, check_gray, normalize_ellipse
from sewerdrone.messages import Ellipse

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
    t_val : float
        Validation threshold on the score.
    blur_ksize, blur_sigma : int, float
        Gaussian smoothing.
    canny_percentile, canny_low_ratio, canny_min_high : float
        Adaptive Canny as the paper's code: on a 1/10-size copy, a 64-bin histogram of |dx|+|dy|;
        the high threshold is the count of bins holding the lowest ``canny_percentile`` of the pixels,
        scaled to 0–255 (so 4–255 in Sobel units), low = ratio × high; the high threshold never goes
        below ``canny_min_high``.
    dp_epsilon_px : float
        Douglas–Peucker tolerance.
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
    """

    theta_fsa_rad: float = math.pi / 3
    length_ratio: float = 3.4
    t_val: float = 0.77
    blur_ksize: int = 7
    blur_sigma: float = 0.75
    canny_percentile: float = 0.7
    canny_low_ratio: float = 0.4
    canny_min_high: float = 0.0
    dp_epsilon_px: float = 1.0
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

    def __post_init__(self) -> None:
        if not (0 < self.theta_fsa_rad < math.pi / 2 + 1e-9):
            raise ValueError(f"theta_fsa_rad must be in (0, π/2], got {self.theta_fsa_rad}")
        if self.length_ratio < 1:
            raise ValueError(f"length_ratio must be ≥ 1, got {self.length_ratio}")
        if not (0 < self.t_val < 1):
            raise ValueError(f"t_val must be in (0, 1), got {self.t_val}")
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


# Monomials x^p y^q with p + q ≤ 4, and where each entry of the 6×6 scatter matrix of
# D = [x², xy, y², x, y, 1] finds its moment.
_D_POW = ((2, 0), (1, 1), (0, 2), (1, 0), (0, 1), (0, 0))
_MONO = [(p, q) for p in range(5) for q in range(5) if p + q <= 4]
_MONO_INDEX = {m: i for i, m in enumerate(_MONO)}
_MONO_P = np.array([m[0] for m in _MONO], dtype=np.intp)
_MONO_Q = np.array([m[1] for m in _MONO], dtype=np.intp)
_S_INDEX = np.array(
    [[_MONO_INDEX[(a[0] + b[0], a[1] + b[1])] for b in _D_POW] for a in _D_POW], dtype=np.intp
)
_CHORD_TOL_PX = 2.0  # slack of the chord-side test (pixel quantisation of arc ends)
_CL_ROUND = 0.8  # clustering: angles are not compared when either ellipse has b/a at least this
_C1_INV = np.array([[0.0, 0.0, 0.5], [0.0, -1.0, 0.0], [0.5, 0.0, 0.0]])


_SCRATCH = threading.local()


def _scratch_index_image(n: int) -> np.ndarray:
    """A per-thread int32 buffer of at least ``n`` entries, reused across frames: a fresh image-sized
    array per frame costs page faults that show in the timings. Contents are garbage."""
    buf = getattr(_SCRATCH, "buf", None)
    if buf is None or len(buf) < n:
        buf = np.empty(n, dtype=np.int32)
        _SCRATCH.buf = buf
    return buf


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


# -- the C kernel (onboard/detection/native/aamed.c) ------------------------------------------------

_MAX_ARCS_NATIVE = 8  # MAX_ARCS_NATIVE in aamed.c
# The parameter vector of sd_aamed_find, in the order of its P_* enum.
_NATIVE_PARAMS = (
    "theta_fsa_rad", "length_ratio", "t_val", "dp_epsilon_px", "min_chain_px", "gap_px", "tangent_tol_rad",
    "max_join_turn_rad", "max_arcs", "max_successors", "min_root_segments", "min_single_turn_rad",
    "max_candidates", "fit_tol_px", "min_semi_minor_px", "max_semi_major_px", "min_axis_ratio", "max_samples",
    "cluster_center_frac", "cluster_axis_frac", "cluster_angle_rad", "refine", "shape_index_px",
    "cluster_min_center_px", "cluster_min_axis_px", "gap_chord_factor",
)
_NATIVE_STATUS = ("status", "chains", "points", "arcs", "adjacent", "groups", "fitted", "validated", "found")
_NATIVE_TIMINGS = ("chains", "arcs", "grouping", "fitting", "validation", "clustering")
_NATIVE_ERRORS = {-1: "bad argument", -2: "out of memory", -3: "output buffer too small"}
_lib_state: dict = {}


def _native_lib():
    """The loaded kernel with its argument types declared, or None (see :func:`why_not_native`)."""
    if "lib" not in _lib_state:
        import ctypes

        from sewerdrone import native

        lib = native.load("onboard.detection._aamed_c")
        if lib is not None and not all(hasattr(lib, f) for f in ("sd_aamed_find", "sd_aamed_trace", "sd_canny", "sd_aamed_release")):
            # A library built from an older aamed.c (same ABI number, fewer entry points): rebuild it.
            native._why["onboard.detection._aamed_c"] = "_aamed_c lacks the AAMED entry points (stale build); reinstall"
            lib = None
        if lib is not None:
            vp, i64, dbl, cint = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double, ctypes.c_int
            lib.sd_aamed_find.argtypes = [vp, vp, vp, cint, cint, vp, cint, vp, i64, vp, vp, vp]
            lib.sd_aamed_find.restype = cint
            lib.sd_aamed_trace.argtypes = [vp, cint, cint, dbl, dbl, vp, i64, vp, i64, vp, i64, vp]
            lib.sd_aamed_trace.restype = cint
            lib.sd_canny.argtypes = [vp, vp, cint, cint, dbl, dbl, vp]
            lib.sd_canny.restype = cint
            lib.sd_aamed_release.argtypes = []
            lib.sd_aamed_release.restype = None
        _lib_state["lib"] = lib
    return _lib_state["lib"]


def release_native_buffers() -> None:
    """Free the C kernel's working memory of the calling thread (it keeps its buffers between calls,
    sized by the largest image so far; after a very large image this gives the memory back)."""
    lib = _native_lib()
    if lib is not None:
        lib.sd_aamed_release()


def uses_native() -> bool:
    """Whether :func:`detect_ellipses` runs the C kernel (with the default parameters)."""
    return _native_lib() is not None


def why_not_native() -> str:
    """Why the C kernel is not used ('' when it is)."""
    from sewerdrone import native

    return "" if _native_lib() is not None else native.why_missing("onboard.detection._aamed_c")


def _check_edges(edges: np.ndarray) -> np.ndarray:
    if not isinstance(edges, np.ndarray) or edges.ndim != 2 or edges.dtype != np.uint8:
        raise ValueError(f"edges must be a 2-D uint8 array, got {getattr(edges, 'dtype', type(edges).__name__)} "
                         f"of shape {getattr(edges, 'shape', None)}")
    if edges.shape[0] < 1 or edges.shape[1] < 1:
        raise ValueError(f"edges must not be empty, got shape {edges.shape}")
    return np.ascontiguousarray(edges)


def canny_native(blur: np.ndarray, low: float, high: float) -> np.ndarray:
    """``cv2.Canny(blur, low, high)`` (aperture 3, L1 gradient), with OpenCV's Sobel derivatives and
    the C kernel's non-maximum suppression and hysteresis (equal results, faster on textured images).
    RuntimeError when the kernel is not built."""
    import cv2

    lib = _native_lib()
    if lib is None:
        raise RuntimeError(f"the AAMED C kernel is unavailable: {why_not_native()}")
    blur = check_gray(blur, "blur")
    dx = cv2.Sobel(blur, cv2.CV_16S, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)
    dy = cv2.Sobel(blur, cv2.CV_16S, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
    out = np.empty_like(blur)
    rc = lib.sd_canny(dx.ctypes.data, dy.ctypes.data, blur.shape[0], blur.shape[1], float(low), float(high), out.ctypes.data)
    if rc < 0:
        if rc == -2:
            raise MemoryError("sd_canny: out of memory")
        raise RuntimeError(f"sd_canny failed: {_NATIVE_ERRORS.get(rc, rc)}")
    return out


def trace_chains(edges: np.ndarray, min_len: float = 0.0, dp_epsilon_px: float = 1.0):
    """The C kernel's edge chains: every edge pixel (nonzero) is walked once, 8-connected, straight on
    first; a chain is every pixel one walk reaches (both ways from its first pixel in raster order).

    Returns ``(points (N, 2) int32 x, y; chain bounds (C, 2) int64 [lo, hi) into points; DP vertex
    indices (V,) int64 into points, chain by chain)``, chains of at least ``min_len`` pixels only.
    RuntimeError when the kernel is not built."""
    lib = _native_lib()
    if lib is None:
        raise RuntimeError(f"the AAMED C kernel is unavailable: {why_not_native()}")
    edges = _check_edges(edges)
    if not (dp_epsilon_px > 0) or not (min_len >= 0):
        raise ValueError(f"need dp_epsilon_px > 0 and min_len ≥ 0, got {dp_epsilon_px}, {min_len}")
    import ctypes

    n = int(np.count_nonzero(edges))
    pts = np.empty((n + 1, 2), np.int32)
    bounds = np.empty((n + 1, 2), np.int64)
    vidx = np.empty(n + 1, np.int64)
    counts = np.zeros(3, np.int64)
    h, w = edges.shape
    rc = lib.sd_aamed_trace(edges.ctypes.data, h, w, ctypes.c_double(min_len), ctypes.c_double(dp_epsilon_px),
                            pts.ctypes.data, len(pts), bounds.ctypes.data, len(bounds), vidx.ctypes.data, len(vidx),
                            counts.ctypes.data)
    if rc < 0:
        raise RuntimeError(f"sd_aamed_trace failed: {_NATIVE_ERRORS.get(rc, rc)}")
    npts, nch, nv = (int(v) for v in counts)
    return pts[:npts].copy(), bounds[:nch].copy(), vidx[:nv].copy()


class _Detector:
    """One run of AAMED on one image (the stages share the image's arrays)."""

    def __init__(self, gray: np.ndarray, p: AamedParams, mask: np.ndarray | None = None) -> None:
        self.gray = gray
        self.mask = mask
        self.p = p
        self.h, self.w = gray.shape
        self.timings: dict[str, float] = {}

    # -- 1. arc extraction -------------------------------------------------------------------

    def _edges(self, native: bool = False) -> None:
        import cv2

        p = self.p
        blur = cv2.GaussianBlur(self.gray, (p.blur_ksize, p.blur_ksize), p.blur_sigma)
        small = cv2.resize(blur, (max(self.w // 10, 8), max(self.h // 10, 8)), interpolation=cv2.INTER_LINEAR)
        dx = cv2.Sobel(small, cv2.CV_16S, 1, 0)
        dy = cv2.Sobel(small, cv2.CV_16S, 0, 1)
        mag = (np.abs(dx.astype(np.int32)) + np.abs(dy.astype(np.int32))).ravel()
        # 64-bin histogram of |dx|+|dy| (bins of about max/64); the high threshold is the number of
        # bins holding the lowest 70 % of the pixels, scaled from 64 bins to 0–255.
        bin_size = int(math.floor(int(mag.max()) / 64.0 + 0.5)) + 1
        hist = np.bincount(np.minimum(mag // bin_size, 63), minlength=64)
        k = int(np.searchsorted(np.cumsum(hist), p.canny_percentile * mag.size)) + 1
        high = max(float(int(k * 255.0 / 64.0)), float(p.canny_min_high))
        low = p.canny_low_ratio * high
        self.canny_high = high
        self.blur = blur
        self.edges = canny_native(blur, low, high) if native else cv2.Canny(blur, low, high, L2gradient=False)
        if self.mask is not None:
            self.edges[~self.mask] = 0

    def _chains(self) -> bool:
        import cv2

        contours, _ = cv2.findContours(self.edges, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
        if not contours:
            return False
        lens = np.fromiter(map(len, contours), dtype=np.intp, count=len(contours))
        pts = np.concatenate(contours).reshape(-1, 2)
        n_pts = len(pts)
        # Contour boundaries (a walk restarts at each).
        cstart = np.zeros(n_pts, dtype=bool)
        cstart[np.cumsum(lens[:-1])] = True
        cstart[0] = True
        # findContours walks an open chain out and back: keep each pixel at its first visit only, and
        # cut the walk wherever it revisits pixels, so every run is a non-branching chain.
        lin = pts[:, 1] * self.w + pts[:, 0]  # int32 (images are far below 2³¹ pixels)
        order = np.arange(n_pts, dtype=np.int32)
        first_img = _scratch_index_image(self.h * self.w)
        # Assigning in reverse order leaves each pixel's first visit (numpy writes repeated indices in
        # order, the last one staying).
        first_img[lin[::-1]] = order[::-1]
        keep = first_img[lin] == order
        kept = np.flatnonzero(keep)
        if len(kept) == 0:
            return False
        # A kept point starts a run when the walk skipped points before it or a new contour begins.
        run_start = np.ones(len(kept), dtype=bool)
        run_start[1:] = (np.diff(kept) != 1) | cstart[kept[1:]]
        b = np.flatnonzero(run_start)
        run_len = np.diff(np.r_[b, len(kept)])
        good_run = run_len >= self.p.min_chain_px
        if not good_run.any():
            return False
        chosen = kept[np.repeat(good_run, run_len)]
        self.P = pts[chosen]
        self.P_lin = lin[chosen]  # flat pixel index of each point of P
        good_len = run_len[good_run]
        self.chain_hi = np.cumsum(good_len)  # exclusive
        self.chain_lo = self.chain_hi - good_len
        return True

    def _polygons(self) -> None:
        import cv2

        P = self.P
        # Only pixels of P are written and read back, so the scratch buffer needs no clearing.
        idx_img = _scratch_index_image(self.h * self.w)
        idx_img[self.P_lin] = np.arange(len(P), dtype=np.int32)
        eps = self.p.dp_epsilon_px
        P3 = P.reshape(-1, 1, 2)
        verts = [
            cv2.approxPolyDP(P3[lo:hi], eps, False)
            for lo, hi in zip(self.chain_lo.tolist(), self.chain_hi.tolist())
        ]
        nv = np.fromiter(map(len, verts), dtype=np.intp, count=len(verts))
        V = np.concatenate(verts).reshape(-1, 2)
        self.V_idx = idx_img[V[:, 1] * self.w + V[:, 0]].astype(np.intp)
        self.V_chain = np.repeat(np.arange(len(verts), dtype=np.int32), nv)

    def _arcs(self) -> bool:
        p = self.p
        P = self.P.astype(np.float64)
        vi, vc = self.V_idx, self.V_chain
        # Segments between consecutive DP vertices of the same chain.
        seg_ok = vc[1:] == vc[:-1]
        seg_from = np.flatnonzero(seg_ok)
        if len(seg_from) < 2:
            return False
        a = P[vi[seg_from]]
        b = P[vi[seg_from + 1]]
        vec = b - a
        length = np.hypot(vec[:, 0], vec[:, 1])
        sch = vc[seg_from]
        # Junction j joins segment j and segment j + 1 (same chain, sharing a vertex).
        jn_ok = (sch[1:] == sch[:-1]) & (seg_from[1:] == seg_from[:-1] + 1)
        v0, v1 = vec[:-1], vec[1:]
        cross = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
        dot = (v0 * v1).sum(axis=1)
        phi = np.arctan2(cross, dot)
        l0, l1 = length[:-1], length[1:]
        ratio = np.maximum(l0, l1) / np.maximum(np.minimum(l0, l1), 1e-9)
        hard = ~jn_ok | (np.abs(phi) > p.theta_fsa_rad) | (ratio > p.length_ratio)
        # Convexity: a turn against the arc's running sign (the last clear turn since the last hard
        # break) ends the arc. Tiny turns (DP noise on nearly straight runs) carry no sign.
        sgn = np.where(np.abs(phi) >= 0.02, np.sign(phi), 0.0)
        sgn[hard] = 0.0
        nj = len(phi)
        hard_run = np.cumsum(hard) - hard  # junctions after the k-th hard break share a run id
        pos = np.where(sgn != 0, np.arange(nj), -1)
        last = np.maximum.accumulate(np.r_[-1, pos[:-1]]) if nj else pos
        prev_sgn = np.where(last >= 0, sgn[np.maximum(last, 0)], 0.0)
        same_run = (last >= 0) & (hard_run[np.maximum(last, 0)] == hard_run)
        conflict = same_run & (sgn != 0) & (prev_sgn != 0) & (sgn != prev_sgn)
        brk = hard | conflict
        # Arcs are runs of segments between breaks.
        start = np.r_[True, brk]
        arc_first = np.flatnonzero(start)
        arc_last = np.r_[arc_first[1:] - 1, len(seg_from) - 1]
        nseg = arc_last - arc_first + 1
        good = nseg >= 2
        arc_first, arc_last = arc_first[good], arc_last[good]
        if len(arc_first) == 0:
            return False
        cphi = np.r_[0.0, np.cumsum(np.where(jn_ok, phi, 0.0))]
        turn = cphi[arc_last] - cphi[arc_first]  # sum of φ over junctions first..last-1
        keep = np.abs(turn) > 0.05
        arc_first, arc_last, turn = arc_first[keep], arc_last[keep], turn[keep]
        if len(arc_first) == 0:
            return False
        # Point ranges [lo, hi] of each arc in P, and its DP vertices [vlo, vhi] in V.
        vlo = seg_from[arc_first]
        vhi = seg_from[arc_last] + 1
        self.arc_lo = vi[vlo]
        self.arc_hi = vi[vhi]
        self.arc_vlo, self.arc_vhi = vlo, vhi
        ds = vec[arc_first] / np.maximum(length[arc_first], 1e-9)[:, None]
        de = vec[arc_last] / np.maximum(length[arc_last], 1e-9)[:, None]
        S = P[self.arc_lo]
        E = P[self.arc_hi]
        neg = turn < 0
        # Orient every arc to turn with a positive cross product.
        S2 = np.where(neg[:, None], E, S)
        E2 = np.where(neg[:, None], S, E)
        ds2 = np.where(neg[:, None], -de, ds)
        de2 = np.where(neg[:, None], -ds, de)
        self.S, self.E, self.ds, self.de = S2, E2, ds2, de2
        self.turn = np.abs(turn)
        return True

    # -- 2. arc adjacency matrix -------------------------------------------------------------

    def _adjacency(self) -> None:
        from scipy.spatial import cKDTree

        p = self.p
        n = len(self.S)
        S, E = self.S, self.E
        tree_s = cKDTree(S)
        tree_e = cKDTree(E)
        # A gap is bridged when it is within the L1 chords of both arcs (the paper's code searches
        # within the first arc's chord; a short arc may not jump a long gap), or within gap_px.
        chord = p.gap_chord_factor * np.abs(E - S).sum(axis=1)
        pairs = tree_e.sparse_distance_matrix(tree_s, float(max(p.gap_px, chord.max())), output_type="ndarray")
        i = pairs["i"].astype(np.intp)
        j = pairs["j"].astype(np.intp)
        gap = pairs["v"]
        ok = (i != j) & (gap <= np.maximum(p.gap_px, np.minimum(chord[i], chord[j])))
        i, j, gap = i[ok], j[ok], gap[ok]
        ok = self._pair_ok(i, j, gap)
        i, j, gap = i[ok], j[ok], gap[ok]
        order = np.lexsort((j, gap, i))  # ties in gap: the lower index first (as the C kernel)
        i, j = i[order], j[order]
        self.n_adjacent = len(i)
        # Successor lists, nearest first; only the first ``max_successors`` of each are ever followed.
        first = np.flatnonzero(np.r_[True, i[1:] != i[:-1]]) if len(i) else np.zeros(0, np.intp)
        cnt = np.diff(np.r_[first, len(i)])
        rank = np.arange(len(i)) - np.repeat(first, cnt)
        near = rank < p.max_successors
        i, j = i[near], j[near]
        succ: list[list[int]] = [[] for _ in range(n)]
        for a, b in zip(i.tolist(), j.tolist()):
            succ[a].append(b)
        self.succ = succ

    def _columns(self) -> tuple[np.ndarray, ...]:
        """Arc ends and end directions as contiguous 1-D arrays (Sx, Sy, Ex, Ey, dsx, dsy, dex, dey):
        gathering from them is cheaper than from the (n, 2) arrays."""
        cols = getattr(self, "_cols", None)
        if cols is None:
            cols = tuple(np.ascontiguousarray(v[:, k]) for v in (self.S, self.E, self.ds, self.de) for k in (0, 1))
            self._cols = cols
        return cols

    def _pair_ok(self, i: np.ndarray, j: np.ndarray, gap: np.ndarray) -> np.ndarray:
        """Region and curvature constraints for ``j`` following ``i`` (vectorised over pairs). The
        tests run cheapest first, each on the pairs the previous ones left."""
        p = self.p
        Sx, Sy, Ex, Ey, dsx, dsy, dex, dey = self._columns()
        sin_tol = math.sin(p.tangent_tol_rad)
        out = np.zeros(len(i), dtype=bool)
        # Curvature: the junction turns the arcs' way (convex) and by a bounded angle, and the two arcs
        # with the junction turn at most once around.
        dxi, dyi = dex[i], dey[i]
        psi = np.arctan2(dxi * dsy[j] - dyi * dsx[j], dxi * dsx[j] + dyi * dsy[j])
        ok = (psi >= -p.tangent_tol_rad) & (psi <= p.max_join_turn_rad)
        ok &= self.turn[i] + self.turn[j] + np.maximum(psi, 0) <= 2 * math.pi + p.tangent_tol_rad
        k = np.flatnonzero(ok)
        i, j, gap = i[k], j[k], gap[k]
        # The gap leaves arc i on its inner side.
        gx, gy = Sx[j] - Ex[i], Sy[j] - Ey[i]
        gn = np.maximum(np.hypot(gx, gy), 1e-9)
        m = (gap < 3.0) | ((dex[i] * gy - dey[i] * gx) / gn >= -sin_tol)
        k, i, j = k[m], i[m], j[m]
        # Region constraint, both ways (the costlier test).
        m = self._region_ok(i, j)
        k, i, j = k[m], i[m], j[m]
        m = self._region_ok(j, i)
        out[k[m]] = True
        return out

    def _region_ok(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Arc ``j``'s ends lie on the inner side of arc ``i``'s chord and of its two end tangents.
        Each of the six tests runs on the pairs the previous ones left."""
        Sx, Sy, Ex, Ey, dsx, dsy, dex, dey = self._columns()
        sin_tol = math.sin(self.p.tangent_tol_rad)
        out = np.zeros(len(i), dtype=bool)
        k = np.arange(len(i))
        # Chord side, for both ends of j.
        chx, chy = Ex[i] - Sx[i], Ey[i] - Sy[i]
        chn = np.maximum(np.hypot(chx, chy), 1e-9)
        for Xs, Ys in ((Sx, Sy), (Ex, Ey)):
            X, Y = Xs[j], Ys[j]
            m = (chx * (Y - Sy[i]) - chy * (X - Sx[i])) / chn >= -_CHORD_TOL_PX
            k, i, j, chx, chy, chn = k[m], i[m], j[m], chx[m], chy[m], chn[m]
        # End tangents of i (at its end, then at its start), for both ends of j.
        for Xs, Ys in ((Sx, Sy), (Ex, Ey)):
            for Tx, Ty, Qx, Qy in ((dex, dey, Ex, Ey), (dsx, dsy, Sx, Sy)):
                rx, ry = Xs[j] - Qx[i], Ys[j] - Qy[i]
                rn = np.hypot(rx, ry)
                m = (rn < 3.0) | (Tx[i] * ry - Ty[i] * rx >= -sin_tol * rn)
                k, i, j = k[m], i[m], j[m]
        out[k] = True
        return out

    def _region_scalar(self):
        """``region(i, j)``: :meth:`_region_ok` for one pair, in pure Python (numpy's per-call cost
        dwarfs one pair's arithmetic in the candidate search). Kept equal to it by a test."""
        Sx, Sy = self.S[:, 0].tolist(), self.S[:, 1].tolist()
        Ex, Ey = self.E[:, 0].tolist(), self.E[:, 1].tolist()
        dsx, dsy = self.ds[:, 0].tolist(), self.ds[:, 1].tolist()
        dex, dey = self.de[:, 0].tolist(), self.de[:, 1].tolist()
        sin_tol = math.sin(self.p.tangent_tol_rad)
        hypot = math.hypot

        def region(i: int, j: int) -> bool:
            cx, cy = Ex[i] - Sx[i], Ey[i] - Sy[i]
            cn = hypot(cx, cy) or 1e-9
            for X, Y in ((Sx[j], Sy[j]), (Ex[j], Ey[j])):
                if (cx * (Y - Sy[i]) - cy * (X - Sx[i])) / cn < -_CHORD_TOL_PX:
                    return False
                rx, ry = X - Ex[i], Y - Ey[i]
                rn = hypot(rx, ry)
                if rn >= 3.0 and dex[i] * ry - dey[i] * rx < -sin_tol * rn:
                    return False
                rx, ry = X - Sx[i], Y - Sy[i]
                rn = hypot(rx, ry)
                if rn >= 3.0 and dsx[i] * ry - dsy[i] * rx < -sin_tol * rn:
                    return False
            return True

        return region

    # -- 3. candidates: posterior/anterior arc search with bidirectional verification ------

    def _candidates(self) -> list[tuple[int, ...]]:
        p = self.p
        n = len(self.S)
        memo: dict[tuple[int, int], bool] = {}
        region = self._region_scalar()

        def compat(a: int, b: int) -> bool:
            k = (a, b) if a < b else (b, a)
            v = memo.get(k)
            if v is None:
                v = region(a, b) and region(b, a)
                memo[k] = v
            return v

        turn = self.turn.tolist()
        limit = p.max_candidates
        max_turn = 2 * math.pi + p.tangent_tol_rad
        min_turn = p.min_single_turn_rad  # too flat a combination cannot pin down an ellipse
        max_arcs = p.max_arcs
        succ = self.succ  # already cut to the nearest max_successors
        # As the paper's code: arcs of fewer than three DP segments do not start a search (nor stand
        # alone), they only join one; most texture arcs are that short.
        root_ok = ((self.arc_vhi - self.arc_vlo) >= p.min_root_segments).tolist()
        out: list[tuple[int, ...]] = [(a,) for a in range(n) if turn[a] >= min_turn and root_ok[a]]
        seen: set[frozenset] = set()
        # Posterior arc search from every arc (depth first, explicit stack). Starting at every arc
        # also yields every anterior combination: the anterior search from an arc is the posterior
        # search from the combination's first arc. A combination reached twice is expanded once.
        for a in range(n):
            if not succ[a] or not root_ok[a]:
                continue
            stack = [((a,), turn[a])]
            while stack:
                group, total = stack.pop()
                if len(group) >= 2:
                    key = frozenset(group)
                    if key in seen:
                        continue
                    seen.add(key)
                    if total >= min_turn:
                        out.append(group)
                        if len(out) >= limit:
                            return out
                if len(group) >= max_arcs:
                    continue
                for c in succ[group[-1]]:
                    if c in group:
                        continue
                    t = total + turn[c]
                    if t > max_turn:
                        continue
                    # Bidirectional verification: the new arc against every arc of the combination,
                    # both ways (each on the inner side of the other's chord and end tangents).
                    ok = True
                    for g in group[:-1]:
                        if not compat(c, g):
                            ok = False
                            break
                    if ok:
                        stack.append((group + (c,), t))
        return out

    # -- 4. fitting with the cumulative matrices ----------------------------------------------

    def _prefix_moments(self) -> None:
        """Cumulative moments of the edge pixels, at the arc ends only: ``self.cum[:, k]`` holds the
        15 moments of the pixels before ``self.cum_at[k]`` (the sorted starts and ends + 1 of all arcs)."""
        s = max(self.w, self.h) / 2.0
        self.norm = (self.w / 2.0, self.h / 2.0, s)
        n = len(self.P)
        x = (self.P[:, 0] - self.norm[0]) / s
        y = (self.P[:, 1] - self.norm[1]) / s
        xp = [None, x, x * x, None, None]
        xp[3] = xp[2] * x
        xp[4] = xp[2] * xp[2]
        yp = [None, y, y * y, None, None]
        yp[3] = yp[2] * y
        yp[4] = yp[2] * yp[2]
        buf = getattr(_SCRATCH, "mono", None)
        if buf is None or buf.shape[1] < n:
            buf = np.empty((len(_MONO), max(n, 4096)))
            _SCRATCH.mono = buf
        m = buf[:, :n]
        for k, (pp, qq) in enumerate(_MONO):
            if pp == 0 and qq == 0:
                m[k] = 1.0
            elif qq == 0:
                m[k] = xp[pp]
            elif pp == 0:
                m[k] = yp[qq]
            else:
                np.multiply(xp[pp], yp[qq], out=m[k])
        # Block sums between consecutive arc ends (one pass of summing), then their running sum: the
        # prefix sums only where arcs start or end.
        at = np.unique(np.r_[0, self.arc_lo, self.arc_hi + 1])
        inner = at[at < n]
        blocks = np.add.reduceat(m, inner, axis=1)
        cum = np.zeros((len(_MONO), len(at)))
        np.cumsum(blocks[:, : len(at) - 1], axis=1, out=cum[:, 1:])
        self.cum = cum
        self.cum_at = at

    def _fit(self, groups: list[tuple[int, ...]]) -> dict[str, np.ndarray]:
        lens = np.fromiter((len(g) for g in groups), dtype=np.intp, count=len(groups))
        flat = np.fromiter((a for g in groups for a in g), dtype=np.intp, count=int(lens.sum()))
        lo, hi = self.arc_lo[flat], self.arc_hi[flat]
        ka = np.searchsorted(self.cum_at, lo)
        kb = np.searchsorted(self.cum_at, hi + 1)
        mom_arc = (self.cum[:, kb] - self.cum[:, ka]).T  # prefix-sum difference: the arc's moments
        starts = np.r_[0, np.cumsum(lens)[:-1]]
        mom = np.add.reduceat(mom_arc, starts, axis=0)
        conic, ok = _direct_fit_fast(mom[:, _S_INDEX])  # (K, 6, 6) scatter matrices
        ell = _conic_to_params(conic, self.norm)
        ell["ok"] = ok & ell["ok"]
        ell["group_len"] = lens
        ell["flat"] = flat
        ell["starts"] = starts
        return ell

    def _fit_error(self, ell: dict[str, np.ndarray]) -> np.ndarray:
        """Mean distance (px) of each combination's DP vertices from its fitted ellipse."""
        flat, lens = ell["flat"], ell["group_len"]
        cand_of_arc = np.repeat(np.arange(len(lens)), lens)
        nv = self.arc_vhi[flat] - self.arc_vlo[flat] + 1
        cand_of_v = np.repeat(cand_of_arc, nv)
        offs = np.arange(int(nv.sum())) - np.repeat(np.cumsum(nv) - nv, nv)
        v_idx = self.V_idx[np.repeat(self.arc_vlo[flat], nv) + offs]
        pts = self.P[v_idx].astype(np.float64)
        d = _ellipse_distance(pts, ell, cand_of_v)
        tot = np.bincount(cand_of_v, weights=d, minlength=len(lens))
        cnt = np.bincount(cand_of_v, minlength=len(lens))
        return tot / np.maximum(cnt, 1)

    # -- 5. validation --------------------------------------------------------------------------

    def _validate(self, ell: dict[str, np.ndarray], sel: np.ndarray, max_samples: int | None = None) -> np.ndarray:
        import cv2

        p = self.p
        cx, cy, a, b, th = (ell[k][sel] for k in ("cx", "cy", "a", "b", "angle"))
        perim = np.pi * (3 * (a + b) - np.sqrt((3 * a + b) * (a + 3 * b)))  # Ramanujan
        ns = np.clip(np.round(perim), 16, max_samples or p.max_samples).astype(np.intp)
        cand = np.repeat(np.arange(len(sel)), ns)
        k = np.arange(int(ns.sum())) - np.repeat(np.cumsum(ns) - ns, ns)
        t = 2 * np.pi * k / ns[cand]
        ct, st = np.cos(t), np.sin(t)
        c, s = np.cos(th)[cand], np.sin(th)[cand]
        A, B = a[cand], b[cand]
        ex, ey = A * ct, B * st
        x = cx[cand] + c * ex - s * ey
        y = cy[cand] + s * ex + c * ey
        # Ellipse normal (gradient of the implicit function): R · (cos t / a, sin t / b).
        nx0, ny0 = ct / A, st / B
        nx = c * nx0 - s * ny0
        ny = s * nx0 + c * ny0
        m = np.maximum(B / A, 0.4)
        wgt = m / (m * m * ct * ct + st * st)  # weight index
        xi = np.rint(x).astype(np.intp)
        yi = np.rint(y).astype(np.intp)
        inside = (xi >= 1) & (xi < self.w - 1) & (yi >= 1) & (yi < self.h - 1)
        if self.mask is not None:
            inside &= self.mask[np.clip(yi, 0, self.h - 1), np.clip(xi, 0, self.w - 1)]
        if not hasattr(self, "_edge_dil"):
            self._edge_dil = self._chain_map()
        # Flat indices (one gather per lookup is cheaper than a 2-D fancy index); outside → pixel (1, 1).
        w = self.w
        lin = np.where(inside, yi * w + xi, w + 1)
        near_edge = self._edge_dil.ravel()[lin] > 0  # location index
        bf = self.blur.ravel()
        gx = bf[lin + 1].astype(np.float32) - bf[lin - 1]
        gy = bf[lin + w].astype(np.float32) - bf[lin - w]
        gn = np.hypot(gx, gy) * np.hypot(nx, ny)
        cosang = np.abs(gx * nx + gy * ny) / np.maximum(gn, 1e-9)
        gi = (2 / np.pi) * np.arcsin(np.minimum(cosang, 1.0))  # gradient index |1 − (2/π)·acos|cos||
        score_s = np.where(near_edge, gi, 0.5)
        w_in = np.where(inside, wgt, 0.0)
        num = np.bincount(cand, weights=w_in * score_s, minlength=len(sel))
        den = np.bincount(cand, weights=w_in, minlength=len(sel))
        frac_in = np.bincount(cand, weights=inside.astype(float), minlength=len(sel)) / ns
        score = num / np.maximum(den, 1e-9)
        # An ellipse mostly outside the image cannot be verified.
        return np.where(frac_in >= 0.25, score, 0.0)

    def _chain_map(self) -> np.ndarray:
        """The location index's map: the pixels of the edge chains (those of at least
        ``min_chain_px``), dilated by a 3×3 square. Edge fragments too short to be a chain (texture)
        give no location credit, as in the paper's code (its map holds only the kept contours)."""
        import cv2

        em = np.zeros(self.edges.shape, np.uint8)
        em.ravel()[self.P_lin] = 1
        return cv2.dilate(em, np.ones((3, 3), np.uint8))

    # -- the pipeline ------------------------------------------------------------------------------

    def _native_front(self) -> bool:
        """Chains and DP vertices from the C tracer instead of findContours + approxPolyDP (tests run
        the Python stages on them to check the C port of the later stages)."""
        pts, bounds, vidx = trace_chains(self.edges, self.p.min_chain_px, self.p.dp_epsilon_px)
        if len(bounds) == 0:
            return False
        self.P = pts
        self.P_lin = pts[:, 1] * self.w + pts[:, 0]
        self.chain_lo, self.chain_hi = bounds[:, 0], bounds[:, 1]
        self.V_idx = vidx.astype(np.intp)
        self.V_chain = (np.searchsorted(self.chain_hi, vidx, side="right")).astype(np.int32)
        return True

    def run_native(self, lib) -> EllipseResult:
        """Blur, derivatives and thresholds with OpenCV, Canny's suppression and hysteresis in C (the
        same edges as cv2.Canny), every later stage in one call of the C kernel (the same stages as
        :meth:`run`, with the C tracer's chains)."""
        p = self.p
        tm = self.timings
        t0 = time.perf_counter()
        self._edges(native=True)
        t1 = time.perf_counter()
        tm["edges"] = (t1 - t0) * 1e3
        sc = getattr(_SCRATCH, "native", None)
        if sc is None:
            sc = {"params": np.zeros(len(_NATIVE_PARAMS)), "out": np.zeros((256, 6)), "stats": np.zeros(len(_NATIVE_STATUS), np.int64),
                  "timings": np.zeros(len(_NATIVE_TIMINGS)), "best": np.zeros(1)}
            _SCRATCH.native = sc
        par = sc["params"]
        for k, name in enumerate(_NATIVE_PARAMS):
            par[k] = float(getattr(p, name))
        mask_ptr = None
        if self.mask is not None:
            mask_u8 = np.ascontiguousarray(self.mask, dtype=np.uint8)
            mask_ptr = mask_u8.ctypes.data
        blur = np.ascontiguousarray(self.blur)
        edges = np.ascontiguousarray(self.edges)
        while True:
            out = sc["out"]
            rc = lib.sd_aamed_find(blur.ctypes.data, edges.ctypes.data, mask_ptr, self.h, self.w, par.ctypes.data, len(par),
                                   out.ctypes.data, len(out), sc["stats"].ctypes.data, sc["timings"].ctypes.data, sc["best"].ctypes.data)
            if rc < 0:
                if rc == -2:
                    raise MemoryError("AAMED C kernel: out of memory")
                raise RuntimeError(f"AAMED C kernel failed: {_NATIVE_ERRORS.get(rc, rc)}")
            found = int(sc["stats"][_NATIVE_STATUS.index("found")])
            if found <= len(out):
                break
            sc["out"] = np.zeros((2 * found, 6))  # more ellipses than the buffer holds: again, larger
        st = dict(zip(_NATIVE_STATUS, sc["stats"].tolist()))
        for name, v in zip(_NATIVE_TIMINGS, sc["timings"].tolist()):
            if v > 0 or name == "chains":
                tm[name] = v
        status = st["status"]
        if status != 0 or rc == 0:
            if status == 1 or status == 0:
                return self._empty("no edge chains in the image (flat or too smooth)")
            if status == 2:
                return self._empty("no curved arcs among the edges")
            if status == 3:
                return self._empty(f"no arc combination among {st['arcs']} arcs")
            if status == 4:
                return self._empty(f"none of {st['groups']} arc combinations fits an ellipse")
            best_v = float(sc["best"][0])
            best = f"best score {best_v:.2f}" if best_v >= 0 else "none close"
            return self._empty(f"no ellipse passed validation ({best} ≤ T_val {p.t_val:.2f})")
        found_e = [normalize_ellipse(*row) for row in out[:rc].tolist()]
        tm["total"] = (time.perf_counter() - t0) * 1e3
        return EllipseResult(tuple(found_e), "", dict(tm))

    def run(self, *, native_front: bool = False) -> EllipseResult:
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
        ok = ell["ok"]
        ok &= (ell["b"] >= p.min_semi_minor_px) & (ell["a"] <= p.max_semi_major_px)
        ok &= ell["b"] >= p.min_axis_ratio * ell["a"]  # shape index
        ok &= ell["a"] * ell["b"] >= p.shape_index_px * np.hypot(ell["a"], ell["b"])
        ok &= (ell["cx"] > -ell["a"]) & (ell["cx"] < self.w + ell["a"])
        ok &= (ell["cy"] > -ell["a"]) & (ell["cy"] < self.h + ell["a"])
        idx = np.flatnonzero(ok)
        if len(idx):
            err = self._fit_error(_subset(ell, idx))
            good_fit = err <= p.fit_tol_px
            idx, err = idx[good_fit], err[good_fit]
            idx = _dedupe_fits(ell, idx, err)
        t5 = time.perf_counter()
        tm["fitting"] = (t5 - t4) * 1e3
        if len(idx) == 0:
            return self._empty(f"none of {len(groups)} arc combinations fits an ellipse")
        # Coarse passes first (48, then 120 samples, with margins of 0.1 and 0.05 under T_val): most
        # candidates from texture fail them by far, and only the promising ones get every sample.
        if len(idx) > 8:
            coarse = self._validate(ell, idx, 48)
            idx = idx[coarse > p.t_val - 0.1]
        if len(idx) > 8 and p.max_samples > 120:
            coarse = self._validate(ell, idx, 120)
            idx = idx[coarse > p.t_val - 0.05]
        score = self._validate(ell, idx) if len(idx) else np.zeros(0)
        good = score > p.t_val
        t6 = time.perf_counter()
        tm["validation"] = (t6 - t5) * 1e3
        if not good.any():
            best = f"best score {score.max():.2f}" if len(score) else "none close"
            return self._empty(f"no ellipse passed validation ({best} ≤ T_val {p.t_val:.2f})")
        idx, score = idx[good], score[good]
        found = _select(ell, idx, score, p)
        if p.refine:
            found = self._refine_all(found)
        tm["clustering"] = (time.perf_counter() - t6) * 1e3
        tm["total"] = (time.perf_counter() - t0) * 1e3
        return EllipseResult(tuple(found), "", dict(tm))

    def _refine_all(self, found: list[Ellipse]) -> list[Ellipse]:
        """Sub-pixel refit of the accepted ellipses, all at once (see ``AamedParams.refine``): at each
        sample the gradient maximum along the normal (±2.5 px, parabolic interpolation), then a direct
        least-squares fit per ellipse. An ellipse whose refit fails or moves too far is kept as it was."""
        import cv2

        if not found:
            return found
        K = len(found)
        cx = np.array([e.cx_px for e in found])
        cy = np.array([e.cy_px for e in found])
        a = np.array([e.a_px for e in found])
        b = np.array([e.b_px for e in found])
        th = np.array([e.angle_rad for e in found])
        perim = np.pi * (3 * (a + b) - np.sqrt((3 * a + b) * (a + 3 * b)))
        ns = np.clip(np.round(perim), 32, self.p.max_samples).astype(np.intp)
        cand = np.repeat(np.arange(K), ns)
        t = 2 * np.pi * (np.arange(int(ns.sum())) - np.repeat(np.cumsum(ns) - ns, ns)) / ns[cand]
        ct, st = np.cos(t), np.sin(t)
        c, s = np.cos(th)[cand], np.sin(th)[cand]
        A, B = a[cand], b[cand]
        px = cx[cand] + c * A * ct - s * B * st
        py = cy[cand] + s * A * ct + c * B * st
        nx0, ny0 = ct / A, st / B
        nx, ny = c * nx0 - s * ny0, s * nx0 + c * ny0
        nn = np.hypot(nx, ny)
        nx, ny = nx / nn, ny / nn
        offs = np.arange(-2.5, 2.51, 0.5)
        mx = (px[:, None] + offs[None, :] * nx[:, None]).astype(np.float32)
        my = (py[:, None] + offs[None, :] * ny[:, None]).astype(np.float32)
        buf = getattr(_SCRATCH, "blur_f", None)
        if buf is None or buf.shape != self.blur.shape:
            buf = np.empty(self.blur.shape, np.float32)
            _SCRATCH.blur_f = buf
        np.copyto(buf, self.blur, casting="unsafe")
        prof = np.empty(mx.shape, np.float32)
        for lo in range(0, len(mx), 30000):  # remap maps must stay below 32767 rows
            hi = lo + 30000
            prof[lo:hi] = cv2.remap(buf, mx[lo:hi], my[lo:hi], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        d = np.diff(prof, axis=1)  # derivative at offs[:-1] + 0.25
        pol = np.sign(np.bincount(cand, weights=d[:, 4] + d[:, 5], minlength=K))  # edge polarity per ellipse
        g = d * pol[cand][:, None]
        k = np.argmax(g, axis=1)
        rows = np.arange(len(k))
        kc = np.clip(k, 1, g.shape[1] - 2)
        g0, g1, g2 = g[rows, kc - 1], g[rows, kc], g[rows, kc + 1]
        den = g0 - 2 * g1 + g2
        frac = np.where(den < 0, 0.5 * (g0 - g2) / np.where(den < 0, den, -1.0), 0.0)
        s_star = offs[kc] + 0.25 + 0.5 * np.clip(frac, -0.5, 0.5)
        xi = np.clip(np.rint(px).astype(np.intp), 0, self.w - 1)
        yi = np.clip(np.rint(py).astype(np.intp), 0, self.h - 1)
        ok = (k > 0) & (k < g.shape[1] - 1) & (g1 > 2.0) & (self._edge_dil[yi, xi] > 0)
        n_ok = np.bincount(cand, weights=ok.astype(float), minlength=K)
        # Scatter matrices of the sub-pixel points, in coordinates centred and scaled per ellipse.
        qc = cand[ok]
        sc = a[qc]
        qx = (px[ok] + s_star[ok] * nx[ok] - cx[qc]) / sc
        qy = (py[ok] + s_star[ok] * ny[ok] - cy[qc]) / sc
        D = np.column_stack((qx * qx, qx * qy, qy * qy, qx, qy, np.ones_like(qx)))
        outer = (D[:, :, None] * D[:, None, :]).reshape(-1, 36)
        Smat = np.zeros((K, 36))
        if len(qc):
            # qc is sorted (samples are grouped by ellipse), so each ellipse's rows are contiguous.
            starts = np.flatnonzero(np.r_[True, qc[1:] != qc[:-1]])
            Smat[qc[starts]] = np.add.reduceat(outer, starts, axis=0)
        good = n_ok >= np.maximum(12, 0.3 * ns)
        if not good.any():
            return found
        Smat[~good] = np.eye(6).ravel()  # placeholder keeps the batch solvable
        conic, fit_ok = _direct_fit(Smat.reshape(K, 6, 6))
        par = _conic_to_params(conic, (cx, cy, a))
        out = []
        for i, e in enumerate(found):
            if not (good[i] and fit_ok[i] and par["ok"][i]):
                out.append(e)
                continue
            f_cx, f_cy, f_a, f_b = par["cx"][i], par["cy"][i], par["a"][i], par["b"][i]
            if math.hypot(f_cx - e.cx_px, f_cy - e.cy_px) > 2.0 or abs(f_a - e.a_px) > 0.1 * e.a_px + 1 or abs(f_b - e.b_px) > 0.1 * e.b_px + 1:
                out.append(e)
                continue
            out.append(normalize_ellipse(f_cx, f_cy, f_a, f_b, par["angle"][i], e.score))
        return out

    def _empty(self, reason: str) -> EllipseResult:
        return EllipseResult((), reason, dict(self.timings))


def _direct_fit(Smat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Direct least-squares ellipse fits (Fitzgibbon et al., Halíř–Flusser's stable form) of scatter
    matrices (K, 6, 6) of ``[x², xy, y², x, y, 1]``: conics (K, 6) and which are ellipses (K,)."""
    S1, S2, S3 = Smat[:, :3, :3], Smat[:, :3, 3:], Smat[:, 3:, 3:]
    reg = 1e-12 * np.trace(S3, axis1=1, axis2=2)[:, None, None] * np.eye(3)
    T = -np.linalg.solve(S3 + reg, np.transpose(S2, (0, 2, 1)))
    M = _C1_INV @ (S1 + S2 @ T)
    with np.errstate(all="ignore"):
        w, v = np.linalg.eig(M)
    v = np.real(v)
    cond = 4 * v[:, 0, :] * v[:, 2, :] - v[:, 1, :] ** 2  # (K, 3): the ellipse constraint per eigenvector
    cond = np.where(np.abs(np.imag(w)) > 1e-9, -np.inf, cond)
    best = np.argmax(cond, axis=1)
    rows = np.arange(len(best))
    ok = cond[rows, best] > 0
    a1 = v[rows, :, best]
    a2 = np.einsum("kij,kj->ki", T, a1)
    return np.concatenate([a1, a2], axis=1), ok


def _direct_fit_fast(Smat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_direct_fit` without a general eigen-solver, for the many candidate fits.

    The reduced scatter matrix ``S_r = S1 − S2 S3⁻¹ S2ᵀ`` is symmetric positive definite, so the
    eigenvalues of ``M = C1⁻¹ S_r`` are real and exactly one is positive (``C1⁻¹`` has one positive
    and two negative eigenvalues, Sylvester's law of inertia): that one belongs to the ellipse
    (``4ac − b² > 0``). It is the largest root of M's characteristic cubic (trigonometric form, one
    Newton step), and its eigenvector is the largest cross product of two rows of ``M − λI``."""
    S1, S2, S3 = Smat[:, :3, :3], Smat[:, :3, 3:], Smat[:, 3:, 3:]
    reg = 1e-12 * np.trace(S3, axis1=1, axis2=2)[:, None, None] * np.eye(3)
    T = -np.linalg.solve(S3 + reg, np.transpose(S2, (0, 2, 1)))
    M = _C1_INV @ (S1 + S2 @ T)
    m = M.reshape(-1, 9)
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m.T
    tr = m00 + m11 + m22
    c2 = m00 * m11 - m01 * m10 + m00 * m22 - m02 * m20 + m11 * m22 - m12 * m21
    det = m00 * (m11 * m22 - m12 * m21) - m01 * (m10 * m22 - m12 * m20) + m02 * (m10 * m21 - m11 * m20)
    with np.errstate(all="ignore"):
        # λ³ − tr λ² + c2 λ − det = 0; λ = t + tr/3 gives t³ + p t + q = 0.
        p = c2 - tr * tr / 3.0
        q = -2.0 * tr**3 / 27.0 + tr * c2 / 3.0 - det
        r = np.sqrt(np.maximum(-p / 3.0, 0.0))
        arg = np.clip(np.where(r > 0, -q / (2.0 * r**3), 0.0), -1.0, 1.0)
        lam = 2.0 * r * np.cos(np.arccos(arg) / 3.0) + tr / 3.0  # the largest real root
        f = ((lam - tr) * lam + c2) * lam - det
        fp = (3.0 * lam - 2.0 * tr) * lam + c2
        lam = np.where(np.abs(fp) > 0, lam - f / fp, lam)
    a00, a11, a22 = m00 - lam, m11 - lam, m22 - lam
    # Cross products of the row pairs (0, 1), (0, 2), (1, 2) of M − λI, as (3 candidates, 3, K).
    cands = np.array(
        [
            [m01 * m12 - m02 * a11, m02 * m10 - a00 * m12, a00 * a11 - m01 * m10],
            [m01 * a22 - m02 * m21, m02 * m20 - a00 * a22, a00 * m21 - m01 * m20],
            [a11 * a22 - m12 * m21, m12 * m20 - m10 * a22, m10 * m21 - a11 * m20],
        ]
    )
    nrm = (cands * cands).sum(axis=1)  # (3, K)
    best = np.argmax(nrm, axis=0)
    cols = np.arange(len(M))
    a1 = cands[best, :, cols] / np.sqrt(np.maximum(nrm[best, cols], 1e-300))[:, None]  # (K, 3)
    cond = 4 * a1[:, 0] * a1[:, 2] - a1[:, 1] ** 2
    ok = np.isfinite(cond) & (cond > 0) & (lam > 0)
    a1 = np.nan_to_num(a1)
    a2 = np.einsum("kij,kj->ki", T, a1)
    return np.concatenate([a1, a2], axis=1), ok


def fit_ellipse_points(uv: np.ndarray) -> Ellipse | None:
    """Direct least-squares ellipse (Fitzgibbon / Halíř–Flusser) through points (N ≥ 6, 2); None when
    the points define no ellipse."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if len(uv) < 6:
        return None
    x0, y0 = uv.mean(axis=0)
    s = max(float(np.abs(uv - (x0, y0)).max()), 1e-9)
    x, y = (uv[:, 0] - x0) / s, (uv[:, 1] - y0) / s
    D = np.column_stack((x * x, x * y, y * y, x, y, np.ones_like(x)))
    S = (D.T @ D)[None]
    S1, S2, S3 = S[:, :3, :3], S[:, :3, 3:], S[:, 3:, 3:]
    try:
        T = -np.linalg.solve(S3, np.transpose(S2, (0, 2, 1)))
    except np.linalg.LinAlgError:
        return None
    M = _C1_INV @ (S1 + S2 @ T)
    w, v = np.linalg.eig(M[0])
    v = np.real(v)
    cond = 4 * v[0] * v[2] - v[1] ** 2
    cond = np.where(np.abs(np.imag(w)) > 1e-9, -np.inf, cond)
    k = int(np.argmax(cond))
    if cond[k] <= 0:
        return None
    a1 = v[:, k]
    conic = np.concatenate([a1, T[0] @ a1])[None]
    par = _conic_to_params(conic, (x0, y0, s))
    if not par["ok"][0]:
        return None
    return normalize_ellipse(par["cx"][0], par["cy"][0], par["a"][0], par["b"][0], par["angle"][0], 1.0)


def _dedupe_fits(ell: dict[str, np.ndarray], idx: np.ndarray, err: np.ndarray) -> np.ndarray:
    """Keep one fit per cell of (centre, axes, angle) space, the one with the most arcs and least
    error: the sub-combinations of one ellipse's arcs fit nearly the same ellipse, and validating each
    of them would only cost time (the final clustering still merges neighbours across cells)."""
    if len(idx) <= 1:
        return idx
    q = 3.0  # px
    cell = np.stack(
        [
            np.floor(ell["cx"][idx] / q),
            np.floor(ell["cy"][idx] / q),
            np.floor(ell["a"][idx] / q),
            np.floor(ell["b"][idx] / q),
            np.where(ell["b"][idx] < 0.9 * ell["a"][idx], np.floor(ell["angle"][idx] / 0.15), 0.0),
        ],
        axis=1,
    )
    order = np.lexsort((err, -ell["group_len"][idx]))
    _, first = np.unique(cell[order], axis=0, return_index=True)
    return idx[np.sort(order[first])]


def _subset(ell: dict[str, np.ndarray], idx: np.ndarray) -> dict[str, np.ndarray]:
    """The fitted ellipses ``idx`` with their arcs (re-indexed ``flat``/``group_len``)."""
    lens = ell["group_len"]
    starts = ell["starts"]
    out = {k: ell[k][idx] for k in ("cx", "cy", "a", "b", "angle")}
    sub_lens = lens[idx]
    pos = np.repeat(starts[idx], sub_lens) + (np.arange(int(sub_lens.sum())) - np.repeat(np.cumsum(sub_lens) - sub_lens, sub_lens))
    out["flat"] = ell["flat"][pos]
    out["group_len"] = sub_lens
    out["starts"] = np.r_[0, np.cumsum(sub_lens)[:-1]]
    return out


def _conic_to_params(conic: np.ndarray, norm: tuple[float, float, float]) -> dict[str, np.ndarray]:
    """Centre, semi-axes and angle (pixels) of conics (K, 6) fitted in normalised coordinates."""
    A, B, C, D, E, F = conic.T
    det = 4 * A * C - B * B
    with np.errstate(all="ignore"):
        xc = (B * E - 2 * C * D) / det
        yc = (B * D - 2 * A * E) / det
        F0 = F + 0.5 * (D * xc + E * yc)
        root = np.sqrt(((A - C) / 2) ** 2 + (B / 2) ** 2)
        lam_big = (A + C) / 2 + root
        lam_small = (A + C) / 2 - root
        # Direction θ = ½ atan2(B, A − C) carries the eigenvalue lam_big (see the docstring maths).
        theta = 0.5 * np.arctan2(B, A - C)
        ax_theta = np.sqrt(-F0 / lam_big)
        ax_perp = np.sqrt(-F0 / lam_small)
    ok = (det > 0) & np.isfinite(ax_theta) & np.isfinite(ax_perp) & (ax_theta > 0) & (ax_perp > 0)
    # Make a the major semi-axis.
    swap = ax_theta < ax_perp
    a = np.where(swap, ax_perp, ax_theta)
    b = np.where(swap, ax_theta, ax_perp)
    ang = np.where(swap, theta + np.pi / 2, theta)
    ang = (ang + np.pi / 2) % np.pi - np.pi / 2
    x0, y0, s = norm
    return {
        "cx": xc * s + x0,
        "cy": yc * s + y0,
        "a": np.nan_to_num(a * s, nan=0.0),
        "b": np.nan_to_num(b * s, nan=0.0),
        "angle": np.nan_to_num(ang),
        "ok": ok,
    }


def _ellipse_distance(pts: np.ndarray, ell: dict[str, np.ndarray], cand: np.ndarray) -> np.ndarray:
    """Approximate distance (px) of points (N, 2) from ellipse ``cand[n]`` (radial approximation)."""
    c, s = np.cos(ell["angle"][cand]), np.sin(ell["angle"][cand])
    dx = pts[:, 0] - ell["cx"][cand]
    dy = pts[:, 1] - ell["cy"][cand]
    u = c * dx + s * dy
    v = -s * dx + c * dy
    a, b = ell["a"][cand], ell["b"][cand]
    rho = np.sqrt((u / a) ** 2 + (v / b) ** 2)
    r = np.hypot(u, v)
    return np.abs(rho - 1) * r / np.maximum(rho, 1e-9)


def _same_ellipse(e: tuple, k: tuple, p: AamedParams) -> bool:
    """Whether two ellipses ``(cx, cy, a, b, angle, …)`` are one (the clustering tolerances)."""
    if math.hypot(e[0] - k[0], e[1] - k[1]) > max(p.cluster_min_center_px, p.cluster_center_frac * min(e[3], k[3])):
        return False
    if abs(e[2] - k[2]) > max(p.cluster_min_axis_px, p.cluster_axis_frac * max(e[2], k[2])):
        return False
    if abs(e[3] - k[3]) > max(p.cluster_min_axis_px, p.cluster_axis_frac * min(e[3], k[3])):
        return False
    dang = abs((e[4] - k[4] + np.pi / 2) % np.pi - np.pi / 2)
    return dang <= p.cluster_angle_rad or max(e[3] / e[2], k[3] / k[2]) >= _CL_ROUND


def _select(ell: dict[str, np.ndarray], idx: np.ndarray, score: np.ndarray, p: AamedParams) -> list[Ellipse]:
    """Duplicate suppression (best first): by decreasing score, an accepted ellipse is dropped when it
    shares an arc with one kept before it (its edge pixels are already explained) or is the same
    ellipse by the clustering tolerances (:func:`_same_ellipse`)."""
    order = np.argsort(-score, kind="stable")
    flat, starts, lens = ell["flat"], ell["starts"], ell["group_len"]
    used: set[int] = set()
    kept: list[tuple[float, float, float, float, float, float]] = []
    for o in order.tolist():
        i = int(idx[o])
        arcs = flat[starts[i]: starts[i] + lens[i]].tolist()
        if any(a in used for a in arcs):
            continue
        e = (float(ell["cx"][i]), float(ell["cy"][i]), float(ell["a"][i]), float(ell["b"][i]), float(ell["angle"][i]), float(score[o]))
        if any(_same_ellipse(e, k, p) for k in kept):
            continue
        used.update(arcs)
        kept.append(e)
    return [normalize_ellipse(*k) for k in kept]
