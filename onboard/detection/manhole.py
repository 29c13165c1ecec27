"""From a raw fisheye frame to manholes: undistort, detect ellipses, keep the metric 600–800 mm circles
on the ground, drop duplicates, and find each circle's true centre (thesis §4.2.2.2 steps 6–7, §4.2.3).

The ground test is metric: each ellipse's conic is carried onto the ground plane ``z = plane_z_m`` of
``map`` through the plane homography (see :mod:`onboard.detection.conics`), where it must be a circle
(both axes, and their ratio) of a manhole's size. The centre of that ground conic is the circle's true
centre; its image is the true centre in pixels (not the ellipse centre, which perspective shifts).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import numpy as np

from onboard.detection import manhole_native
from onboard.detection.aamed import AamedParams
from onboard.detection.conics import coefficients_to_ellipse, conic_through, ellipse_coefficients, ellipse_to_conic, plane_homography
from onboard.detection.contour import ContourParams
from onboard.detection.result import EllipseResult
from onboard.detection.undistort import Undistorter
from sewerdrone.messages import CameraInfo, Ellipse, Manhole

ALGORITHMS = ("aamed", "contour")

#: Floor of AAMED's adaptive Canny high threshold for manhole frames: a shaft's rim is a strong edge,
#: and street texture with sensor noise otherwise turns a quarter of the pixels into edges (5× slower).
MANHOLE_CANNY_MIN_HIGH = 80.0

#: AAMED's size, gap and duplicate rules for manhole frames: far rims are small and seen flat (the paper
#: code's shape index and b/a ≥ 0.2 would drop them; the metric filter judges size on the ground), their
#: short arcs still bridge 30 px gaps (near rims bridge their chord), and a shaft's opening and its frame
#: ring are concentric ellipses a few pixels apart that must not merge. Their polygons keep a 1 px
#: tolerance: on a far, flat rim the paper's √2 makes segments whose turns at the rim's ends exceed θ_fsa.
#: Validation keeps the paper's fixed T_val 0.77: a far rim has few samples, and the photos' size-dependent
#: threshold would ask it for 0.82–0.9 (the manhole filter, not the score, removes the frames' clutter).
#: No half-scale pass (the rims are continuous and the frame's time is the camera's), and the paper's binary
#: location index (the 0.77 above is a threshold on its scores). Duplicate suppression keeps the higher score
#: (no superset replacement: on the simulator frames it cost one rim, F 0.930 -> 0.926).
MANHOLE_AAMED_RULES = dict(shape_index_px=0.0, min_axis_ratio=0.1, gap_px=30.0, cluster_center_frac=0.1, cluster_axis_frac=0.1,
                           cluster_angle_rad=0.2, cluster_min_center_px=2.0, cluster_min_axis_px=2.0, dp_epsilon_px=1.0,
                           t_val=0.77, t_val_size_k=0.0, location_radius_px=0.0, half_scale_pass=False,
                           superset_margin=-1.0)


@dataclass(frozen=True)
class ManholeParams:
    """Tunables of the manhole steps (the detectors' own are ``aamed`` and ``contour``).

    Attributes
    ----------
    diameter_m : (float, float)
        Manhole diameters (600–800 mm).
    diameter_tol_m : float
        Slack on both ends of ``diameter_m`` for fitting and pose errors.
    min_circularity : float
        Least minor/major axis ratio of the back-projected ellipse on the ground.
    plane_z_m : float
        Height of the ground in ``map``.
    focal_scale : float
        Focal length of the undistorted image relative to the raw one (for an undistorter built here).
    frame_allowance_m : float
        A manhole's frame (the bright ring around the opening) may be what is seen as the ellipse: its
        outer diameter may exceed the opening's by up to this much.
    max_interior_ratio : float or None
        An open shaft looks dark: the median grey inside the ellipse (within 0.6 of its size) must be
        at most this fraction of the brighter of two bands, just inside (0.8–0.95) and just outside
        (1.05–1.25) the ellipse, one of which is the frame (see :func:`interior_ratio`). Rejects
        closed covers, grates, round shadows and painted circles of a manhole's size (in the
        simulator: shafts ≤ 0.51 in 95 % of views, shadows ≥ 0.52, covers ≥ 0.66). None disables it.
    max_range_m : float or None
        AAMED looks only at ground within this horizontal distance of the camera (farther manholes
        are below its size limit, and the far street's compressed texture is most of the edges).
        None (the default) looks everywhere: on the simulator the saving was within the noise.
    aamed, contour : AamedParams, ContourParams
        The detectors' tunables (AAMED with ``canny_min_high`` = :data:`MANHOLE_CANNY_MIN_HIGH`,
        short arcs allowed to start combinations: far manholes are small, and the metric filter
        takes care of the extra false ellipses; and :data:`MANHOLE_AAMED_RULES`).
    """

    diameter_m: tuple[float, float] = (0.6, 0.8)
    diameter_tol_m: float = 0.05
    min_circularity: float = 0.8
    plane_z_m: float = 0.0
    focal_scale: float = 0.7
    frame_allowance_m: float = 0.17
    max_interior_ratio: float | None = 0.5
    max_range_m: float | None = None
    aamed: AamedParams = field(default_factory=lambda: AamedParams(canny_min_high=MANHOLE_CANNY_MIN_HIGH, min_root_segments=2, **MANHOLE_AAMED_RULES))
    contour: ContourParams = field(default_factory=ContourParams)

    def __post_init__(self) -> None:
        lo, hi = self.diameter_m
        if not (0 < lo <= hi):
            raise ValueError(f"diameter_m must be an increasing positive range, got {self.diameter_m}")
        if not (0 < self.min_circularity <= 1):
            raise ValueError(f"min_circularity must be in (0, 1], got {self.min_circularity}")
        if self.diameter_tol_m < 0:
            raise ValueError(f"diameter_tol_m must be ≥ 0, got {self.diameter_tol_m}")


@dataclass(frozen=True)
class GroundCircle:
    """An image ellipse carried onto the ground plane; falsy with a reason when it is no ground ellipse.

    ``center_map_m`` is the centre of the ground ellipse (the circle's true centre) in ``map``;
    ``center_px`` its image; ``axes_m`` the ground semi-axes (major, minor).
    """

    center_map_m: tuple[float, float, float]
    center_px: tuple[float, float]
    axes_m: tuple[float, float]
    reason: str = ""

    def __bool__(self) -> bool:
        return not self.reason

    @property
    def diameter_m(self) -> float:
        return float(self.axes_m[0] + self.axes_m[1])

    @property
    def circularity(self) -> float:
        return float(self.axes_m[1] / self.axes_m[0]) if self.axes_m[0] > 0 else 0.0


_NAN3 = (math.nan, math.nan, math.nan)


def ellipse_on_ground(
    ellipse: Ellipse, K: np.ndarray, T_map_optical: np.ndarray, plane_z_m: float = 0.0
) -> GroundCircle:
    """Back-project an ellipse of the pinhole image ``K`` onto the plane ``z = plane_z_m`` of ``map``.

    Parameters
    ----------
    ellipse : Ellipse
        In pixels of the undistorted image.
    K : (3, 3) float
        Camera matrix of that image.
    T_map_optical : (4, 4) float
        Pose of the optical frame in ``map`` at the frame's capture time.
    plane_z_m : float
        Height of the ground.

    Returns
    -------
    GroundCircle
        The ground ellipse's centre (the true circle centre), its image and its semi-axes; falsy when the
        image ellipse reaches above the horizon or the conic is degenerate.
    """
    return _ground_from_homography(ellipse, plane_homography(K, T_map_optical, plane_z_m), plane_z_m)


def _ground_from_homography(ellipse: Ellipse, H: np.ndarray | list, plane_z_m: float) -> GroundCircle:
    """:func:`ellipse_on_ground` through the plane homography ``H`` ((3, 3), or its rows as lists), in
    plain floats: a frame's few candidates cost less so than in NumPy's small-array calls."""
    try:
        C = ellipse_coefficients(ellipse)
    except ValueError as exc:
        return GroundCircle(_NAN3, (math.nan, math.nan), (math.nan, math.nan), str(exc))
    if isinstance(H, np.ndarray):
        H = H.tolist()
    Q = conic_through(H, C)
    if not all(math.isfinite(x) for x in Q):
        return GroundCircle(_NAN3, (math.nan, math.nan), (math.nan, math.nan), f"the ellipse's conic on the ground is not finite ({ellipse})")
    g = coefficients_to_ellipse(Q)
    if not g:
        return GroundCircle(_NAN3, (math.nan, math.nan), (math.nan, math.nan), f"not an ellipse on the ground: {g.reason} (the ellipse reaches the horizon)")
    (h00, h01, h02), (h10, h11, h12), (h20, h21, h22) = H
    cw = h20 * g.cx + h21 * g.cy + h22  # H (X0, Y0, 1)
    if cw <= 0:
        # Ground points behind the camera map to pixels above the horizon with negative depth.
        return GroundCircle(_NAN3, (math.nan, math.nan), (math.nan, math.nan), "the ellipse is above the horizon (ground behind the camera)")
    return GroundCircle(
        (g.cx, g.cy, float(plane_z_m)),
        ((h00 * g.cx + h01 * g.cy + h02) / cw, (h10 * g.cx + h11 * g.cy + h12) / cw),
        (g.a, g.b),
    )


def true_center_px(ellipse: Ellipse, K: np.ndarray, T_map_optical: np.ndarray, plane_z_m: float = 0.0) -> tuple[float, float]:
    """Image of the centre of the ground circle seen as ``ellipse``: the pole ``C^{-1} l`` of the
    plane's vanishing line ``l`` with respect to the ellipse's conic ``C`` (same result as
    :func:`ellipse_on_ground`'s ``center_px``, computed without leaving the image)."""
    H = plane_homography(K, T_map_optical, plane_z_m)
    l = np.linalg.solve(H.T, np.array([0.0, 0.0, 1.0]))  # l = H^{-T} (0, 0, 1): the line at infinity's image
    c = np.linalg.solve(ellipse_to_conic(ellipse), l)
    return float(c[0] / c[2]), float(c[1] / c[2])


def ground_mask(undistorter: Undistorter, T_map_optical: np.ndarray, max_range_m: float, plane_z_m: float = 0.0, *, step_px: int = 16) -> np.ndarray:
    """(H, W) bool of the undistorted image: pixels whose ray meets the ground within ``max_range_m``
    (horizontally) of the camera. Computed on a ``step_px`` grid and grown by one cell (conservative)."""
    import cv2

    w, h = undistorter.width, undistorter.height
    K = undistorter.K_undistorted
    us = np.arange(0, w + step_px, step_px, dtype=float)
    vs = np.arange(0, h + step_px, step_px, dtype=float)
    uu, vv = np.meshgrid(us, vs)
    rays = np.stack(((uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)), axis=-1)
    R, t = T_map_optical[:3, :3], T_map_optical[:3, 3]
    d = rays @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (plane_z_m - t[2]) / d[..., 2]
    ok = np.isfinite(lam) & (lam > 0) & (np.hypot(lam * d[..., 0], lam * d[..., 1]) <= max_range_m)
    cells = cv2.dilate(ok.astype(np.uint8), np.ones((3, 3), np.uint8))
    full = cv2.resize(cells, (len(us) * step_px, len(vs) * step_px), interpolation=cv2.INTER_NEAREST)
    # Grid node k covers pixels [k·step − step/2, k·step + step/2): shift by half a cell.
    half = step_px // 2
    return full[half : half + h, half : half + w].astype(bool)


@dataclass(frozen=True)
class ManholeResult:
    """Manholes found in one frame; falsy (with ``reason``) when none.

    Attributes
    ----------
    candidates : tuple of Ellipse
        Every ellipse the detector found, in the undistorted image.
    manholes : tuple of Manhole
        The accepted ones (``track_id`` 0: tracking assigns ids), best first.
    K_undistorted : (3, 3) ndarray
        Camera matrix of the undistorted image the ellipses refer to.
    reason : str
        Empty when manholes were found, else why not.
    rejections : tuple of str
        Why each rejected candidate was rejected (same order as the rejected candidates).
    timings_ms : dict
        Time per stage.
    undistorted : (H, W) uint8 ndarray or None
        The undistorted image (for overlays).
    """

    candidates: tuple[Ellipse, ...]
    manholes: tuple[Manhole, ...]
    K_undistorted: np.ndarray
    reason: str = ""
    rejections: tuple[str, ...] = ()
    timings_ms: dict = field(default_factory=dict, compare=False)
    undistorted: np.ndarray | None = field(default=None, repr=False, compare=False)
    light: tuple[Manhole, ...] = ()

    def __bool__(self) -> bool:
        return len(self.manholes) > 0


# interior_ratio's sample pattern (built once): 64 directions on rings at radii 0–0.6 (area-uniform: the
# square roots of 0–0.36), 0.8–0.95 and 1.05–1.25 of the ellipse's size, 512 + 256 + 256 samples.
_RING_T = np.linspace(0, 2 * np.pi, 64, endpoint=False)[None, :]
_RING_COS, _RING_SIN = np.cos(_RING_T), np.sin(_RING_T)
_RING_RHO = np.concatenate((np.sqrt(np.linspace(0.0, 0.36, 8)), np.linspace(0.8, 0.95, 4), np.linspace(1.05, 1.25, 4)))[:, None]
_RING_RADII = (8, 4)  # radii inside, in each band
_RING_SIZES = (512, 256, 256)  # inside, the band just inside, the band just outside
_GREYS = 257  # 0–255, and 256 for a sample off the image
_MIDDLE = np.array([[-1, 0]])  # count + these, halved (floor): the middle sample(s) of a sorted count


@functools.lru_cache(maxsize=16)
def _ring_bins(n: int) -> tuple[np.ndarray, np.ndarray]:
    """For ``n`` ellipses: each sample's first histogram bin (N, 1024) (one histogram of greys per
    ellipse and region), and each histogram's least count (N·3,) for a median (half its samples)."""
    region = np.repeat(np.arange(3), _RING_SIZES)
    first = (np.arange(n)[:, None] * 3 + region) * _GREYS
    least = 0.5 * np.tile(np.array(_RING_SIZES, dtype=float), n)
    first.setflags(write=False)
    least.setflags(write=False)
    return first, least


def interior_ratio(image: np.ndarray, e: Ellipse) -> float:
    """Median grey inside ``e`` (radii 0–0.6, area-uniform) over the brighter of the medians of the
    bands 0.8–0.95 (a frame seen from its outer edge) and 1.05–1.25 (a frame around the opening);
    NaN when a region has too few pixels in the image."""
    return float(interior_ratios(image, (e,))[0])


def interior_ratios(image: np.ndarray, ellipses: tuple[Ellipse, ...] | list[Ellipse]) -> np.ndarray:
    """:func:`interior_ratio` (N,) of each of ``ellipses`` in the (H, W) uint8 ``image``, in one pass.

    In the C kernel (:mod:`onboard.detection.manhole_native`) when it is built (:func:`uses_native`),
    in NumPy otherwise (all samples rounded and read at once, each region's median from its histogram
    of greys); both read the same pixels and give the same ratios, bit for bit."""
    if not isinstance(image, np.ndarray) or image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"image must be a (H, W) uint8 array, got {getattr(image, 'dtype', type(image).__name__)} "
                         f"of shape {getattr(image, 'shape', None)}")
    n = len(ellipses)
    if n == 0:
        return np.empty(0)
    # Per ellipse: (cx, cy), (a, b) and the rotation's rows (c, −s), (s, c): u = cx + c·x − s·y, v = cy + s·x + c·y.
    geo = np.array([(e.cx_px, e.cy_px, e.a_px, e.b_px, math.cos(e.angle_rad), math.sin(e.angle_rad)) for e in ellipses],
                   dtype=float).reshape(n, 6)
    lib = manhole_native.native_lib()
    if lib is not None:
        return manhole_native.interior_ratios(lib, image, geo, _RING_RHO, _RING_RADII[0], _RING_RADII[1], _RING_COS, _RING_SIN)
    return _interior_ratios_numpy(image, geo)


def _interior_ratios_numpy(image: np.ndarray, geo: np.ndarray) -> np.ndarray:
    n = len(geo)
    h, w = image.shape
    geo = geo[:, :, None, None]
    centre, cs, sc = geo[:, 0:2], geo[:, 4:6], np.concatenate((-geo[:, 5:6], geo[:, 4:5]), axis=1)
    x = (_RING_RHO * geo[:, 2:3]) * _RING_COS  # (N, 1, 16, 64): ρ·a·cos t, as the per-ellipse form rounds it
    y = (_RING_RHO * geo[:, 3:4]) * _RING_SIN
    uv = centre + cs * x
    uv += sc * y
    uv = np.rint(uv, out=uv).astype(np.intp).reshape(n, 2, -1)  # (N, 2, 1024) pixels
    on_image = uv.view(np.uintp) < np.array([[w], [h]], dtype=np.uintp)  # a negative index wraps to a huge one
    ok = on_image[:, 0] & on_image[:, 1]
    grey = image.reshape(-1)[np.where(ok, uv[:, 1] * w + uv[:, 0], 0)]
    first, least = _ring_bins(n)
    # One histogram per (ellipse, region); its median is where the cumulative count passes the middle.
    hist = np.bincount((first + np.where(ok, grey, np.intp(_GREYS - 1))).ravel(), minlength=n * 3 * _GREYS)
    cum = np.cumsum(hist.reshape(n * 3, _GREYS)[:, : _GREYS - 1], axis=1)
    count = cum[:, -1]
    # the median of the ``count`` samples in the image (the mean of the middle two for an even count)
    twice = (cum[:, None, :] <= ((count[:, None] + _MIDDLE) // 2)[:, :, None]).sum(axis=(1, 2))
    inside_m, band_in, band_out = np.where(count < least, np.nan, twice / 2).reshape(n, 3).T
    # max() of the brighter band (and of 1 grey level) as Python's: a NaN first argument wins.
    band = np.where(band_out > band_in, band_out, band_in)
    return inside_m / np.where(1.0 > band, 1.0, band)


def uses_native() -> bool:
    """Whether :func:`interior_ratios` runs in the C kernel (:mod:`onboard.detection.manhole_native`)."""
    return manhole_native.uses_native()


def why_not_native() -> str:
    """Why the darkness test's C kernel is not used ('' when it is)."""
    return manhole_native.why_not_native()


def _where(e: Ellipse) -> str:
    return f"ellipse at ({e.cx_px:.0f}, {e.cy_px:.0f}) px"


def _metric_rejection(g: GroundCircle, lo: float, hi: float, params: ManholeParams) -> str:
    """Why the ground ellipse ``g`` is no manhole-sized circle (minor diameter ≥ ``lo``, major ≤ ``hi``);
    empty when it is one."""
    if not g:
        return g.reason
    d_major, d_minor = 2 * g.axes_m[0], 2 * g.axes_m[1]
    if g.circularity < params.min_circularity:
        return f"not a circle on the ground (axes {d_major:.2f} × {d_minor:.2f} m)"
    if not (lo <= d_minor and d_major <= hi):
        return (f"diameter {g.diameter_m:.2f} m outside {params.diameter_m[0]:.2f}–{params.diameter_m[1]:.2f} m "
                f"(+{params.frame_allowance_m:.2f} m for a frame)")
    return ""


def filter_manholes(
    candidates: tuple[Ellipse, ...] | list[Ellipse],
    K: np.ndarray,
    T_map_optical: np.ndarray,
    *,
    params: ManholeParams = ManholeParams(),
    image: np.ndarray | None = None,
    light: list | None = None,
) -> tuple[tuple[Manhole, ...], tuple[str, ...]]:
    """Keep the ellipses that are manhole-sized circles on the ground (and, given the undistorted
    ``image``, look open: dark inside); drop overlapping duplicates. ``light``: a list that receives,
    as Manholes, the manhole-sized circles only the darkness test rejected, away from every kept one.

    Returns
    -------
    manholes : tuple of Manhole
        Best (highest score) first; ``track_id`` 0, ``center_px`` the true circle centre's image.
    rejections : tuple of str
        One line per rejected candidate.
    """
    lo = params.diameter_m[0] - params.diameter_tol_m
    hi = params.diameter_m[1] + params.diameter_tol_m + params.frame_allowance_m
    nominal_hi = params.diameter_m[1] + params.diameter_tol_m
    accepted: list[tuple[Ellipse, GroundCircle]] = []
    dim: list[tuple[Ellipse, GroundCircle]] = []
    H = plane_homography(K, T_map_optical, params.plane_z_m)
    # One line per rejected candidate, in the candidates' order: the metric tests first (in plain floats),
    # then the darkness test on those of a manhole's size (all in one pass).
    verdicts: list[str | None] = []
    sized: list[int] = []
    H_rows = H.tolist()
    grounds = [_ground_from_homography(e, H_rows, params.plane_z_m) for e in candidates]
    for i, (e, g) in enumerate(zip(candidates, grounds)):
        why = _metric_rejection(g, lo, hi, params)
        if why:
            verdicts.append(f"{_where(e)}: {why}")
            continue
        verdicts.append(None)
        sized.append(i)
    dark_test = image is not None and params.max_interior_ratio is not None
    ratios = interior_ratios(image, [candidates[i] for i in sized]).tolist() if dark_test and sized else []
    for k, i in enumerate(sized):
        e, g = candidates[i], grounds[i]
        if dark_test and not (ratios[k] <= params.max_interior_ratio):
            verdicts[i] = f"{_where(e)}: not dark inside like an open shaft (interior/outside grey {ratios[k]:.2f})"
            if light is not None:
                dim.append((e, g))
            continue
        accepted.append((e, g))
    rejections: list[str] = [r for r in verdicts if r is not None]
    # Concentric rims (opening and frame) are one manhole: prefer the opening, then the best score.
    accepted.sort(key=lambda eg: (eg[1].diameter_m > nominal_hi, -eg[0].score))
    kept: list[tuple[Ellipse, GroundCircle]] = []
    for e, g in accepted:
        clash = None
        for ke, kg in kept:
            dist = math.hypot(g.center_map_m[0] - kg.center_map_m[0], g.center_map_m[1] - kg.center_map_m[1])
            # Two manholes cannot overlap: concentric rims (lid and frame) and overlapping fits are one.
            if dist < (g.diameter_m + kg.diameter_m) / 2:
                clash = kg
                break
        if clash is not None:
            rejections.append(
                f"{_where(e)}: duplicate of the manhole at ({clash.center_map_m[0]:.2f}, {clash.center_map_m[1]:.2f}) m"
            )
            continue
        kept.append((e, g))
    def manhole(e: Ellipse, g: GroundCircle) -> Manhole:
        return Manhole(track_id=0, ellipse=e, center_map_m=g.center_map_m, center_px=g.center_px,
                       diameter_m=g.diameter_m, confidence=float(e.score))

    manholes = tuple(manhole(e, g) for e, g in kept)
    if light is not None:  # the light ones, one per place (the opening before its frame), none on a kept one
        dim.sort(key=lambda eg: (eg[1].diameter_m > nominal_hi, -eg[0].score))
        placed = [kg for _, kg in kept]
        for e, g in dim:
            if all(math.hypot(g.center_map_m[0] - kg.center_map_m[0], g.center_map_m[1] - kg.center_map_m[1])
                   >= (g.diameter_m + kg.diameter_m) / 2 for kg in placed):
                placed.append(g)
                light.append(manhole(e, g))
    return manholes, tuple(rejections)


def detect_manholes(
    frame: np.ndarray,
    camera_info: CameraInfo,
    T_map_optical: np.ndarray,
    *,
    algorithm: str = "aamed",
    undistorter: Undistorter | None = None,
    params: ManholeParams = ManholeParams(),
) -> ManholeResult:
    """Manholes in one raw tracking frame.

    Parameters
    ----------
    frame : (H, W) uint8
        Raw (fisheye) mono8 frame of the camera described by ``camera_info``.
    camera_info : CameraInfo
        Its intrinsics.
    T_map_optical : (4, 4) float
        Pose of the camera's optical frame in ``map`` at the frame's capture time.
    algorithm : {"aamed", "contour"}
        Ellipse detector.
    undistorter : Undistorter, optional
        Maps built once for this camera (built here, slowly, when omitted).
    params : ManholeParams
        Tunables.

    Returns
    -------
    ManholeResult
        Falsy with a reason when no manhole was found.
    """
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {ALGORITHMS}, got {algorithm!r}")
    if not isinstance(camera_info, CameraInfo):
        raise ValueError(f"camera_info must be a CameraInfo, got {type(camera_info).__name__}")
    if not isinstance(frame, np.ndarray) or frame.ndim != 2 or frame.dtype != np.uint8:
        raise ValueError(
            f"frame must be a (H, W) uint8 array, got {getattr(frame, 'dtype', type(frame).__name__)} "
            f"of shape {getattr(frame, 'shape', None)}"
        )
    if frame.shape != (camera_info.height, camera_info.width):
        raise ValueError(f"frame has shape {frame.shape}, camera_info says {(camera_info.height, camera_info.width)}")
    T = np.asarray(T_map_optical, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_map_optical must be a finite (4, 4) transform, got shape {T.shape}")
    if undistorter is None:
        undistorter = Undistorter(camera_info, focal_scale=params.focal_scale)
    elif not undistorter.matches(camera_info):
        raise ValueError("undistorter was built for another camera_info (size or intrinsics differ)")
    t0 = time.perf_counter()
    img = undistorter.apply(frame)
    t1 = time.perf_counter()
    K = undistorter.K_undistorted
    if algorithm == "aamed":
        from onboard.detection.aamed import detect_ellipses

        mask = None if params.max_range_m is None else ground_mask(undistorter, T, params.max_range_m, params.plane_z_m)
        found: EllipseResult = detect_ellipses(img, params.aamed, mask=mask)
    else:
        from onboard.detection.contour import detect_ellipses_contour

        found = detect_ellipses_contour(img, params=params.contour)
    t2 = time.perf_counter()
    timings = {"undistort": (t1 - t0) * 1e3, "detect": (t2 - t1) * 1e3}
    if not found:
        return ManholeResult((), (), K, f"no ellipse: {found.reason}", (), timings, img)
    light: list[Manhole] = []
    manholes, rejections = filter_manholes(found.ellipses, K, T, params=params, image=img, light=light)
    timings["filter"] = (time.perf_counter() - t2) * 1e3
    reason = ""
    if not manholes:
        reason = f"none of {len(found.ellipses)} ellipses is a {params.diameter_m[0]:.1f}–{params.diameter_m[1]:.1f} m circle on the ground"
    return ManholeResult(found.ellipses, manholes, K, reason, rejections, timings, img, tuple(light))
