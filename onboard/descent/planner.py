"""The descent planner of thesis §4.3: depth intervals, accumulated masks, free-area centres, a path.

One depth frame of the downward ToF camera in, one descent plan out (a pure function):

1. The valid depths are cut into ``n_intervals`` **equal-count** intervals (quantiles, thesis §4.3
   step 1), so that near obstacles, which fill many pixels, get finer z steps.
2. Each interval's occupancy (pixels whose depth falls in it) is dilated by the drone's radius plus a
   margin converted to pixels at its depth, ``r_px = fx · r_m / depth`` (a fixed metric clearance
   covers fewer pixels farther down; a wide interval is dilated in sub-bins of depth ratio
   ≤ ``dilation_bin_ratio``, each at its near edge), and **accumulated** with every nearer
   interval's (step 3; accumulation is also what handles occlusion: what hides behind a near
   obstacle is unknown, so the near obstacle blocks its whole pixel column). Invalid pixels are
   judged by their surroundings: too near to measure (occupied), a dropout (filled), or beyond
   range (free). Masks are built on a 2× min-pooled grid (``downsample``) for speed.
3. Free area = the complement; connected regions, a distance transform (the image border counts as
   an obstacle), and each region's point farthest from any obstacle is its centre (sub-pixel).
   Centres farther than ``gate_px`` from the image centre are discarded (the thesis's gate, against
   partial views as in its figure 4.10) unless their region is closed by obstacles on all sides
   (``closed_gate_px``, beyond the thesis); the region with the largest clearance among the rest
   wins.
4. Each accepted centre is back-projected (eqs. 4.1–4.6) onto the horizontal plane of eq. 4.7.
5. The path runs from the drone to each accepted centre in steps of at most ``z_step_m`` in height;
   every step is checked against the frame's seen surfaces, so a centre never pulls the drone across
   a near surface.
6. Floor detection: a level patch around the image centre gives the camera's height above the floor;
   within ``bottom_height_m`` the plan says AT_BOTTOM (hover). Failures are explicit and falsy.

Eq. 4.7 and our frames: the thesis writes ``Z = [Z]_B^M + (start + end) / 2`` with the drone's
z counted as a depth (positive downwards). In our ``map`` (ENU, z up) the ToF camera looks down, so
the plane of an interval lies *below* the camera: ``Z = z_camera − (depth_lo + depth_hi) / 2``,
where ``z_camera`` is the optical centre's height in ``map`` (``T_map_optical[2, 3]``) and the
interval's depths are optical z (= vertical distance for a level camera).

Looking up (:func:`plan_ascent`, beyond the thesis): the same steps on a frame of the top ToF camera guide
the climb. The planes lie *above* the camera (``Z = z_camera + (depth_lo + depth_hi) / 2``), the path
rises, and there is no floor to find; the opening above (the sky, beyond the camera's range) is free
area, the wall and the ladder beside and above the drone are obstacles.
"""

from __future__ import annotations

import ctypes
import math
import threading
import time
from bisect import bisect_left
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from sewerdrone.airframe import AIRFRAME
from sewerdrone.geometry import invert_transform
from sewerdrone import messages

__all__ = ["DescentParams", "DescentResult", "IntervalResult", "plan_ascent", "plan_descent"]


@dataclass(frozen=True)
class DescentParams:
    """Tunables of :func:`plan_descent` (all keyword-only, frozen).

    Attributes
    ----------
    n_intervals : int
        Equal-count depth intervals per frame (the thesis used 5).
    drone_radius_m, margin_m : float
        How far the drone reaches from its centre and the extra clearance; together the dilation
        radius. The default is the airframe's circumradius (:data:`sewerdrone.airframe.AIRFRAME`: the
        propeller tips, 161 mm), the disc that holds the footprint at any yaw: the plan does not
        depend on the heading the drone holds.
    gate_px : float
        Maximum distance of an accepted centre from the gate reference pixel (thesis's gate).
    closed_gate_px : float
        Beyond the thesis: a centre of a free region closed by obstacles on all sides (not touching
        the image border, so not a partial view) is accepted up to this distance. Set it to
        ``gate_px`` for the thesis's gate alone.
    gate_reference : {"image_center", "nadir"}
        ``"image_center"`` is the thesis's principal point; ``"nadir"`` is the pixel straight below
        the camera (differs when the drone tilts).
    min_region_px : int
        Free regions smaller than this are ignored.
    z_step_m : float
        Largest height step between path waypoints.
    path_clearance_m : float
        The path's steps must keep at least this much (metric, in pixels at their depth) from any
        surface seen in the frame. Smaller than the dilation so a drone that is already too close
        to a wall can still be led away from it.
    max_invalid_fraction : float
        More invalid pixels than this fail the plan.
    min_valid_px : int
        Fewer valid pixels than this fail the plan.
    near_invalid_m, near_band_m, max_hole_px : float, float, int
        How invalid regions are judged (see ``_fill_invalid``): a border reaching within
        ``near_band_m`` of the minimum range means too near (occupied at the minimum range); a hole
        of at most ``max_hole_px`` pixels or with a border nearer than ``near_invalid_m`` on average
        is a dropout (filled with its border's nearest depth); anything else is beyond range (free).
    floor_window_px : int
        Radius of the patch around the image centre used to find the floor.
    floor_flatness_m : float
        The floor patch's heights must spread (MAD) less than this.
    bottom_height_m : float
        AT_BOTTOM when the camera is at most this high above the floor.
    hover_height_m : float
        Waypoints never go lower than this above the floor (must be below ``bottom_height_m``).
    max_age_s : float
        A frame older than this (when ``now_ns`` is given) is stale.
    downsample : {1, 2, 4}
        Masks are built on a grid min-pooled by this factor (nearest depth per block, so obstacles
        are kept); centres are refined to sub-pixel and reported in full-resolution pixels.
    dilation_bin_ratio : float
        Pixels are dilated in depth bins no wider than this ratio, each at its near edge.
    """

    n_intervals: int = 5
    drone_radius_m: float = AIRFRAME.radius_m
    margin_m: float = 0.03
    gate_px: float = 35.0
    closed_gate_px: float = 70.0
    gate_reference: str = "image_center"
    min_region_px: int = 4
    z_step_m: float = 0.1
    path_clearance_m: float = 0.05
    max_invalid_fraction: float = 0.85
    min_valid_px: int = 300
    near_invalid_m: float = 1.0
    near_band_m: float = 0.1
    max_hole_px: int = 16
    floor_window_px: int = 10
    floor_flatness_m: float = 0.05
    bottom_height_m: float = 0.9
    hover_height_m: float = 0.75
    max_age_s: float = 0.5
    downsample: int = 2
    dilation_bin_ratio: float = 1.4

    def __post_init__(self) -> None:
        if not (1 <= self.n_intervals <= 32):
            raise ValueError(f"n_intervals must be in [1, 32], got {self.n_intervals}")
        for name in ("drone_radius_m", "gate_px", "z_step_m", "max_age_s", "bottom_height_m", "hover_height_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v}")
        for name in ("margin_m", "path_clearance_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be ≥ 0, got {v}")
        if self.downsample not in (1, 2, 4):
            raise ValueError(f"downsample must be 1, 2 or 4, got {self.downsample}")
        if not (1.0 < self.dilation_bin_ratio <= 4.0):
            raise ValueError(f"dilation_bin_ratio must be in (1, 4], got {self.dilation_bin_ratio}")
        if not (0.0 < self.max_invalid_fraction <= 1.0):
            raise ValueError(f"max_invalid_fraction must be in (0, 1], got {self.max_invalid_fraction}")
        if self.gate_reference not in ("image_center", "nadir"):
            raise ValueError(f"gate_reference must be 'image_center' or 'nadir', got {self.gate_reference!r}")
        if self.hover_height_m >= self.bottom_height_m:
            raise ValueError(
                f"hover_height_m ({self.hover_height_m}) must be below bottom_height_m ({self.bottom_height_m})"
            )

    @property
    def clearance_radius_m(self) -> float:
        """The dilation radius: drone radius plus margin."""
        return self.drone_radius_m + self.margin_m


@dataclass(frozen=True)
class IntervalResult:
    """One depth interval of a plan.

    Attributes
    ----------
    depth_lo_m, depth_hi_m : float
        The interval's optical depths below the camera.
    dilation_px : float
        Dilation radius used for this interval's own obstacles.
    free_fraction : float
        Fraction of the image left free in the accumulated, dilated mask.
    center_px : (2,) float
        Free-area centre (u, v); NaN when there is none.
    clearance_px : float
        Distance transform at the centre (beyond the dilation), pixels.
    clearance_m : float
        ``clearance_px`` in metres at the interval's midpoint, plus the margin: the estimated gap
        between the drone's side and the nearest obstacle at this interval.
    accepted : bool
    reason : str
        Why not accepted (empty when accepted).
    point_m : (3,) float or None
        The centre in ``map`` (eq. 4.7 plane) when accepted.
    """

    depth_lo_m: float
    depth_hi_m: float
    dilation_px: float
    free_fraction: float
    center_px: tuple[float, float]
    clearance_px: float
    clearance_m: float
    accepted: bool
    reason: str
    point_m: tuple[float, float, float] | None = None

    @property
    def depth_mid_m(self) -> float:
        return 0.5 * (self.depth_lo_m + self.depth_hi_m)

    def to_message(self) -> messages.IntervalCenter:
        return messages.IntervalCenter(
            depth_lo_m=float(self.depth_lo_m),
            depth_hi_m=float(self.depth_hi_m),
            center_px=(float(self.center_px[0]), float(self.center_px[1])),
            clearance_px=float(self.clearance_px),
            clearance_m=float(self.clearance_m),
            accepted=bool(self.accepted),
            reason=self.reason,
            point_m=None if self.point_m is None else tuple(float(v) for v in self.point_m),
            free_fraction=float(self.free_fraction),
        )


@dataclass(frozen=True)
class DescentResult:
    """A descent plan from one depth frame; falsy (``ok`` False) with ``reason`` when the drone must hold.

    Attributes
    ----------
    ok : bool
    reason : str
        Why the plan failed, or a short summary when it did not.
    waypoints_m : (N, 3) float
        The path in ``map``, starting at the drone's position (N ≥ 1 when ``ok``).
    intervals : tuple of IntervalResult
    drone_position_m : (3,) float
        ``base_link`` origin in ``map`` at the frame's time.
    invalid_fraction : float
    floor_distance_m : float or None
        The camera's height above the floor when the floor was seen.
    at_bottom : bool
        Within ``bottom_height_m`` of the floor: hover (AT_BOTTOM).
    stamp_ns : int
        The depth frame's capture time.
    processing_ms : float
    edges_m : (n_intervals + 1,) float
        The quantile edges.
    free_masks : (n_intervals, H / downsample, W / downsample) bool or None
        Accumulated, dilated free masks (for plots); None when planning stopped early.
    """

    ok: bool
    reason: str
    waypoints_m: np.ndarray
    intervals: tuple[IntervalResult, ...]
    drone_position_m: np.ndarray
    invalid_fraction: float
    floor_distance_m: float | None = None
    at_bottom: bool = False
    stamp_ns: int = 0
    processing_ms: float = 0.0
    edges_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    free_masks: np.ndarray | None = field(default=None, repr=False)

    def __bool__(self) -> bool:
        return bool(self.ok)

    @property
    def accepted(self) -> tuple[IntervalResult, ...]:
        return tuple(iv for iv in self.intervals if iv.accepted)

    def to_message(self, header: messages.Header, drone_position_m=None) -> messages.DescentPlan:
        """The wire message; ``drone_position_m`` defaults to the position the plan was made from."""
        pos = self.drone_position_m if drone_position_m is None else np.asarray(drone_position_m, dtype=float)
        return messages.DescentPlan(
            header=header,
            ok=bool(self.ok),
            reason=self.reason,
            waypoints_m=tuple(map(tuple, np.asarray(self.waypoints_m).reshape(-1, 3).astype(float).tolist())),
            intervals=tuple(iv.to_message() for iv in self.intervals),
            drone_position_m=tuple(np.asarray(pos).reshape(3).astype(float).tolist()),
            invalid_fraction=float(self.invalid_fraction),
            floor_distance_m=None if self.floor_distance_m is None else float(self.floor_distance_m),
            processing_ms=float(self.processing_ms),
            at_bottom=bool(self.at_bottom),
        )


# ---------------------------------------------------------------------------------------------
# Input checks
# ---------------------------------------------------------------------------------------------

_F32_TINY = np.float32(np.finfo(np.float32).smallest_subnormal)  # the least positive float32
_F32_MAX = np.float32(np.finfo(np.float32).max)


@dataclass(frozen=True)
class _Camera:
    """What the planner derives from one camera's ``CameraInfo``, checked and computed once per camera
    (read-only arrays; :func:`_camera`).

    ``valid_lo``/``valid_hi`` and ``near_hi`` are float32 bounds for the depth tests: a depth ``d``
    (float32) is valid when ``valid_lo ≤ d ≤ valid_hi`` (finite, positive and within the camera's
    range, as NumPy compares a float32 array with the range's floats: in float32) and too near when
    ``_F32_TINY ≤ d ≤ near_hi`` (positive, below the minimum range); ``near_hi`` is None when nothing
    can be too near.
    """

    K: np.ndarray
    T_optical_base: np.ndarray
    dmin: float
    dmax: float
    valid_lo: np.float32
    valid_hi: np.float32
    near_hi: np.float32 | None


_last_camera: tuple = (None, None)  # the last CameraInfo object seen and its constants (frozen: same object, same camera)


def _camera(camera_info: messages.CameraInfo) -> _Camera:
    global _last_camera
    info, cam = _last_camera  # one read: a consistent pair whatever other threads do
    if info is camera_info:
        return cam
    cam = _camera_cached(camera_info.K, camera_info.D, camera_info.distortion_model, camera_info.T_base_optical,
                         camera_info.depth_min_m, camera_info.depth_max_m)
    _last_camera = (camera_info, cam)
    return cam


@lru_cache(maxsize=16)
def _camera_cached(K_rowmajor, D, distortion_model, T_base_optical, depth_min_m, depth_max_m) -> _Camera:
    if distortion_model != messages.DistortionModel.NONE and D:
        raise ValueError("camera_info must describe a pinhole depth camera (distortion_model none)")
    K = np.asarray(K_rowmajor, dtype=float).reshape(3, 3)
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError("camera_info.K must be finite with positive focal lengths")
    T_optical_base = invert_transform(np.asarray(T_base_optical, dtype=float).reshape(4, 4))
    dmin = float(depth_min_m) if depth_min_m > 0 else 0.0
    dmax = float(depth_max_m) if depth_max_m > 0 else math.inf
    with np.errstate(over="ignore"):
        lo32, hi32 = np.float32(dmin), np.float32(dmax)
    for a in (K, T_optical_base):
        a.setflags(write=False)
    return _Camera(
        K=K,
        T_optical_base=T_optical_base,
        dmin=dmin,
        dmax=dmax,
        valid_lo=lo32 if lo32 > 0 else _F32_TINY,
        valid_hi=min(hi32, _F32_MAX),
        near_hi=np.nextafter(lo32, np.float32(0)) if lo32 > _F32_TINY else None,
    )


def _checked(depth_m, camera_info, T_map_optical) -> tuple[np.ndarray, _Camera, np.ndarray, np.ndarray]:
    """The checked inputs: depth (float32), the camera's constants, ``T_map_optical`` and ``T_map_base``."""
    if not isinstance(depth_m, np.ndarray):
        raise ValueError(f"depth_m must be a numpy array (H, W) of float metres, got {type(depth_m).__name__}")
    if depth_m.ndim != 2:
        raise ValueError(f"depth_m must be 2-D (H, W), got shape {depth_m.shape}")
    if depth_m.dtype.kind != "f":  # np.issubdtype(depth_m.dtype, np.floating)
        raise ValueError(
            f"depth_m must be float metres (NaN or 0 = invalid), got dtype {depth_m.dtype}; "
            "convert 16UC1 millimetres with messages.image_to_array"
        )
    if not isinstance(camera_info, messages.CameraInfo):
        raise ValueError(f"camera_info must be a messages.CameraInfo, got {type(camera_info).__name__}")
    if depth_m.shape != (camera_info.height, camera_info.width):
        raise ValueError(
            f"depth_m has shape {depth_m.shape} but camera_info says {camera_info.height}×{camera_info.width} (H×W)"
        )
    cam = _camera(camera_info)
    T = np.asarray(T_map_optical, dtype=float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"T_map_optical must be a finite (4, 4) transform, got shape {T.shape}")
    return depth_m.astype(np.float32, copy=False), cam, T, T @ cam.T_optical_base


def _check_inputs(depth_m, camera_info, T_map_optical) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The checked inputs ``(depth float32, K, T_map_optical, T_map_base)``, fresh arrays (for the shaft
    localizer and the survey); ValueError naming what breaks the contract."""
    depth, cam, T, T_map_base = _checked(depth_m, camera_info, T_map_optical)
    return depth, cam.K.copy(), T, T_map_base


def _gate_reference(K: np.ndarray, T: np.ndarray, params: DescentParams, up: bool = False) -> np.ndarray:
    if params.gate_reference == "nadir":  # looking up: the zenith
        down_opt = T[:3, :3].T @ np.array([0.0, 0.0, 1.0 if up else -1.0])
        if down_opt[2] > 1e-6:
            return np.array([K[0, 0] * down_opt[0] / down_opt[2] + K[0, 2], K[1, 1] * down_opt[1] / down_opt[2] + K[1, 2]])
    return np.array([K[0, 2], K[1, 2]])


# ---------------------------------------------------------------------------------------------
# The C kernel (onboard/descent/native/planner.c): the per-pixel loops between OpenCV's calls, the
# NumPy code as the fallback (the same results bit for bit; tests/onboard/descent/test_planner_native.py)
# ---------------------------------------------------------------------------------------------

_NATIVE = "onboard.descent._planner_c"


def _signatures() -> dict:
    import ctypes

    vp, i, lg, f, d = ctypes.c_void_p, ctypes.c_int, ctypes.c_long, ctypes.c_float, ctypes.c_double
    return {
        "sd_plan_prep": ([vp, i, i, f, f, i, f, f, f, i, i, i, vp, vp, vp, vp], lg),
        "sd_plan_fill_invalid": ([vp, vp, i, i, i, d, d, lg, d, vp], i),
        "sd_plan_bin": ([vp, i, i, f, f, i, vp, vp], lg),
        "sd_plan_accumulate": ([vp, i, i, f, f, vp, lg, vp, lg], None),
        "sd_plan_snapshot": ([vp, vp, i, i, vp, vp, vp], lg),
        "sd_plan_dilate_bin": ([vp, i, i, f, f, i, f, f, vp, vp, vp, vp], lg),
        "sd_plan_chamfer": ([vp, i, i, vp, vp], None),
        "sd_plan_peak": ([vp, i, i, vp], None),
        "sd_plan_interval": ([vp, i, i, vp, d, d, d, d, d, d, d, vp, vp, vp, vp, vp, vp, vp, vp], lg),
        "sd_plan_peak_rows": ([vp, i, i, i, i, vp], None),
        "sd_plan_check_path": ([vp, lg, d, d, d, d, vp, i, vp, i, i, i, vp], lg),
        "sd_depth_mm_to_m": ([ctypes.c_char_p, lg, vp], None),
    }


def _native_lib():
    """The loaded kernel with its argument types declared, or None (see :func:`why_not_native`); kept
    after the first call (every frame asks)."""
    from sewerdrone import native

    return native.bound(_NATIVE, "the planner", _signatures)


def depth_from_mm(data: bytes, height: int, width: int) -> np.ndarray | None:
    """The (height, width) float32 metres of 16UC1 depth bytes (little-endian mm, 0 = invalid -> NaN), as
    :func:`sewerdrone.messages.image_to_array` makes them, bit for bit, in one pass of the kernel; None
    when the kernel is not built or the bytes are not ``height · width`` depths (ask image_to_array)."""
    lib = _native_lib()
    n = height * width
    if lib is None or not isinstance(data, bytes) or height <= 0 or width <= 0 or len(data) != 2 * n:
        return None
    out = np.empty((height, width), dtype=np.float32)
    lib.sd_depth_mm_to_m(data, n, _addr(out))
    return out


def uses_native() -> bool:
    """Whether :func:`plan_descent` / :func:`plan_ascent` run their per-pixel loops in the C kernel."""
    return _native_lib() is not None


def why_not_native() -> str:
    """Why the C kernel is not used ('' when it is)."""
    from sewerdrone import native

    return "" if _native_lib() is not None else native.why_missing(_NATIVE)


# ---------------------------------------------------------------------------------------------
# Steps
# ---------------------------------------------------------------------------------------------


def _fill_invalid(depth: np.ndarray, valid: np.ndarray, dmin: float, params: DescentParams, ds: int = 1) -> np.ndarray:
    """Depth (H, W) float32 with each invalid pixel replaced by the depth to assume for it: that of an
    obstacle, or +inf where it is free (``depth`` itself where ``valid``).

    A ToF camera returns no depth both for surfaces nearer than its minimum range and for those
    beyond its maximum (and drops single pixels). Each connected invalid region is judged by the
    valid pixels around it:

    * its border reaches down to the minimum range (within ``near_band_m``): too near to measure,
      an obstacle at ``dmin`` — the most dangerous kind there is;
    * a small hole (``max_hole_px``) or a region whose border is nearer than ``near_invalid_m`` on
      average: a dropout, filled with its border's nearest depth;
    * otherwise: beyond the maximum range, free.
    """
    import cv2

    small = depth.size <= 1 << 18  # fewer than 65 536 regions surely (8-connected: at most one per 4 px)
    n, labels = cv2.connectedComponents((~valid).view(np.uint8), connectivity=8,
                                        ltype=cv2.CV_16U if small else cv2.CV_32S)
    if n <= 1:
        return depth
    # each valid pixel next to an invalid region (8-neighbourhood) is on that region's border; one
    # next to several regions counts for the highest label
    lab_d = cv2.dilate(labels if small else labels.astype(np.float32), None)  # cv2.dilate takes no int32
    ring = valid & (lab_d > 0)
    lab_ring = lab_d[ring].astype(np.int64)
    d_ring = depth[ring].astype(np.float64)
    sums = np.bincount(lab_ring, weights=d_ring, minlength=n)
    counts = np.bincount(lab_ring, minlength=n)
    mins = np.full(n, np.inf)
    np.minimum.at(mins, lab_ring, d_ring)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_border = np.where(counts > 0, sums / np.maximum(counts, 1), np.inf)
    fill = np.full(n, np.inf)
    too_near = mins <= dmin + params.near_band_m
    max_hole = max(1, params.max_hole_px // (ds * ds))  # on the pooled grid
    hole = ~too_near & (mean_border < params.near_invalid_m) & np.isfinite(mins)
    # the rest is a hole when it is small: count the pixels of those regions only (usually few)
    ask = np.flatnonzero(~too_near & ~hole & np.isfinite(mins))
    if len(ask) > 8:
        hole[ask] = np.bincount(labels.ravel(), minlength=n)[ask] <= max_hole
    else:
        for k in ask.tolist():
            hole[k] = int(np.count_nonzero(labels == k)) <= max_hole
    fill[too_near] = dmin
    fill[hole] = mins[hole]
    fill[0] = np.inf  # label 0: the valid pixels, which keep their depth (the minimum below)
    fill32 = fill.astype(np.float32)
    if n <= 256:
        lut = np.full(256, np.inf, dtype=np.float32)
        lut[:n] = fill32
        filled = cv2.LUT(labels.astype(np.uint8), lut)
    else:
        filled = fill32[labels]
    # invalid pixels are +inf in depth, valid ones +inf in filled
    return np.minimum(filled, depth, out=filled)


_workspaces = threading.local()


def _workspace(h: int, w: int, hp: int, wp: int) -> tuple[dict, dict]:
    """This thread's kernel buffers for (h, w) frames pooled to (hp, wp), with their addresses: made once
    per thread and size, rewritten by every frame (no result of a plan refers to them)."""
    key = (h, w, hp, wp)
    cached = getattr(_workspaces, "entry", None)
    if cached is None or cached[0] != key:
        arrays = {
            "valid": np.empty((h, w), dtype=bool),
            "known": np.empty((hp, wp), dtype=np.float32),
            "vals": np.empty(h * w, dtype=np.float32),
            "minmax": np.empty(2, dtype=np.float32),
            "acc": np.empty((hp, wp), dtype=np.uint8),
            "acc_path": np.empty((hp, wp), dtype=np.uint8),
            "not_own": np.empty((hp, wp), dtype=np.uint8),
            "box": np.empty(4, dtype=np.int32),
            "free_pad": np.empty((hp + 2, wp + 2), dtype=np.uint8),
            "dt_buf": np.empty(hp * wp, dtype=np.float32),
            "chamfer_pad": np.empty((hp + 4) * (wp + 4), dtype=np.float32),
            "dt_full": np.empty((hp + 2, wp + 2), dtype=np.float32),  # the free area's transform (rows of it)
            "peak": np.empty(5),
            "state": np.empty(5),  # sd_plan_interval's
            "rows": np.empty(2, dtype=np.int32),
            "fail": np.empty(2),
            "labels": np.empty((hp, wp), dtype=np.int32),  # the invalid regions' (_fill_invalid_native)
            "filled": np.empty((hp, wp), dtype=np.float32),  # the filled depths (they do not leave the plan)
        }
        cached = (key, arrays, {k: a.ctypes.data for k, a in arrays.items()})
        _workspaces.entry = cached
    return cached[1], cached[2]


def _path_masks(ws: dict, ptr: dict, n: int, hp: int, wp: int) -> np.ndarray:
    """This thread's (n, hp, wp) uint8 buffer for a frame's path masks (they do not leave the plan), its
    address in ``ptr["path_masks"]``."""
    a = ws.get("path_masks")
    if a is None or a.shape[0] != n:
        a = ws["path_masks"] = np.empty((n, hp, wp), dtype=np.uint8)
        ptr["path_masks"] = a.ctypes.data
    return a


_c_char_from_buffer = ctypes.c_char.from_buffer
_c_addressof = ctypes.addressof


def _addr(a: np.ndarray) -> int:
    """The address of a C-contiguous array's first element (``a.ctypes.data``, at a third of its cost)."""
    try:
        return _c_addressof(_c_char_from_buffer(a))
    except (TypeError, ValueError, BufferError):  # read-only or empty
        return a.ctypes.data


def _fill_invalid_native(lib, known: np.ndarray, dmin: float, params: DescentParams, ds: int, ws=None, ptr=None) -> np.ndarray:
    """:func:`_fill_invalid` of the known depths (+inf = invalid) with its per-pixel loops in the C kernel
    (the labelling stays OpenCV's): the same depths bit for bit. With the thread's workspace ``ws`` (addresses
    ``ptr``, ``known`` being its own) the labels and the result are its buffers."""
    import cv2

    invalid = (known == np.inf).view(np.uint8)
    if ws is not None:
        n, labels = cv2.connectedComponents(invalid, ws["labels"], 8)
        p_labels = ptr["labels"] if labels is ws["labels"] else labels.ctypes.data
        if n <= 1:
            return known
        out, p_out, p_known = ws["filled"], ptr["filled"], ptr["known"]
    else:
        n, labels = cv2.connectedComponents(invalid, connectivity=8)
        if n <= 1:
            return known
        out = np.empty_like(known)
        p_labels, p_out, p_known = labels.ctypes.data, out.ctypes.data, known.ctypes.data
    rc = lib.sd_plan_fill_invalid(p_labels, p_known, known.shape[0], known.shape[1], n, dmin,
                                  dmin + params.near_band_m, max(1, params.max_hole_px // (ds * ds)),
                                  params.near_invalid_m, p_out)
    if rc == -2:
        raise MemoryError("planner kernel sd_plan_fill_invalid: out of memory")
    if rc != 0:
        raise ValueError(f"planner kernel sd_plan_fill_invalid refused its labels (a label outside [0, {n}))")
    return out


def _median(a: np.ndarray) -> float:
    """``float(np.median(a))`` of a 1-D float64 array without NaN (the same value, without its overhead)."""
    n = a.size
    if n % 2:
        return float(np.partition(a, n // 2)[n // 2])
    p = np.partition(a, (n // 2 - 1, n // 2))
    return float((p[n // 2 - 1] + p[n // 2]) / 2)


def _percentile(a: np.ndarray, q: int):
    """``np.percentile(a, q)`` (method linear, ``q`` a Python int) of a 1-D array without NaN: the same
    value and dtype (NumPy's interpolation, written out), without its overhead."""
    n = a.size
    vi = (n - 1) * (q / 100)
    if vi >= n - 1:
        return np.partition(a, n - 1)[n - 1]
    i = math.floor(vi)
    p = np.partition(a, (i, i + 1))
    lo, hi = p[i], p[i + 1]
    g = vi - i
    diff = hi - lo
    return hi - diff * (1 - g) if g >= 0.5 else lo + diff * g


def _quantiles(a: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``np.quantile(a.astype(np.float64), q)`` (method linear) of a 1-D float array without NaN for ``q``
    in [0, 1]: the same values (NumPy's interpolation, written out per level in float64), without its
    overhead."""
    n = a.size
    s = np.sort(a)  # the order statistics (the same in a's dtype as in float64)
    out = np.empty(len(q))
    for j, qj in enumerate(q.tolist()):
        vi = (n - 1) * qj
        if vi >= n - 1:
            out[j] = s[n - 1]
            continue
        i = math.floor(vi)
        lo, hi = float(s[i]), float(s[i + 1])
        g = vi - i
        diff = hi - lo
        out[j] = hi - diff * (1 - g) if g >= 0.5 else lo + diff * g
    return out


def _floor_distance(
    depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T: np.ndarray, ref_px: np.ndarray, params: DescentParams,
    vals: np.ndarray,
) -> float | None:
    """Camera height above a level surface seen around the image centre, or None (``vals``: the valid
    depths in raster order, ``depth[valid]``)."""
    h, w = depth.shape
    r = params.floor_window_px
    u0, v0 = int(round(ref_px[0])), int(round(ref_px[1]))
    ul, ur, vt, vb = max(0, u0 - r), min(w, u0 + r + 1), max(0, v0 - r), min(h, v0 + r + 1)
    if ul >= ur or vt >= vb:
        return None
    patch_valid = valid[vt:vb, ul:ur]
    if int(np.count_nonzero(patch_valid)) / patch_valid.size < 0.6:
        return None
    vv, uu = np.nonzero(patch_valid)
    d = depth[vt:vb, ul:ur][patch_valid].astype(float)
    xy = np.column_stack(((uu + ul - K[0, 2]) / K[0, 0], (vv + vt - K[1, 2]) / K[1, 1]))
    p_opt = np.column_stack((xy * d[:, None], d))
    z_map = p_opt @ T[2, :3] + T[2, 3]
    z_med = _median(z_map)
    mad = _median(np.abs(z_map - z_med))
    if mad > params.floor_flatness_m:
        return None  # a wall or the ladder, not a level floor
    # The floor must be the farthest thing in view, not a ledge or the ladder's top.
    far = vals[::7]
    if _percentile(far, 95) > _median(d) + 0.3:
        return None
    return float(T[2, 3] - z_med)


def _region_centre(free: np.ndarray, ref_px: np.ndarray, gate_px: float, params: DescentParams, free_padded=None,
                   free_rows=None, lib=None, ws=None, ptr=None):
    """Per connected free region, the point farthest from any obstacle or the image border.

    ``free_padded`` (optional): ``free`` inside a one-pixel border of obstacles, (H + 2, W + 2) uint8.
    With the kernel ``lib``, its workspace ``ws`` (addresses ``ptr``) and ``free_rows`` (the first and last
    row holding a free pixel), the transform and its maximum are made on those rows only (see below).
    Returns ``(center_uv, clearance_px, reason)``: the best centre within the gate, or NaN and why.
    """
    import cv2

    h, w = free.shape
    if free_padded is None:
        free_padded = np.zeros((h + 2, w + 2), np.uint8)
        free_padded[1:-1, 1:-1] = free
    # Fast path: the point farthest from all obstacles is its own region's centre and the best of
    # all; when it passes the gate (and its region is surely big enough) no labelling is needed.
    # (The first maximum in raster order; the border is 0, so with any free pixel it is inside.)
    dt_full = None
    if lib is not None and free_rows is not None and free_rows[0] >= 0:
        # The transform of the padded rows from the one above the first free row to the one below the
        # last (all obstacle, like every row outside them, whose values are 0): a row's values come from
        # the rows within two of it, and those rows are the same, so OpenCV's values are the whole
        # image's there bit for bit (the rows keep their full width, and so their columns' positions in
        # IPP's vectors: cropped columns can change the last bit above 32.75 px; checked on 20 000 masks,
        # tests/onboard/descent/test_planner_native.py). The maximum and parabola in the kernel.
        y0, y1 = free_rows[0], free_rows[1] + 3
        dt_full = ws["dt_full"]
        into = dt_full[y0:y1]
        got = cv2.distanceTransform(free_padded[y0:y1], cv2.DIST_L2, 5, dst=into)
        if got is not into:
            into[...] = got
        lib.sd_plan_peak_rows(ptr["dt_full"], h + 2, w + 2, y0, y1, ptr["peak"])
        peak, u0, v0, pu, pv = ws["peak"].tolist()
        u0, v0, uv = int(u0), int(v0), (pu, pv)
    elif lib is not None:  # the same maximum and parabola in the kernel
        dt_padded = cv2.distanceTransform(free_padded, cv2.DIST_L2, 5)
        peak_out = np.empty(5)
        lib.sd_plan_peak(dt_padded.ctypes.data, h + 2, w + 2, peak_out.ctypes.data)
        peak, u0, v0, pu, pv = peak_out.tolist()
        u0, v0, uv = int(u0), int(v0), (pu, pv)
    else:
        dt_padded = cv2.distanceTransform(free_padded, cv2.DIST_L2, 5)
        idx = int(np.argmax(dt_padded))
        peak = float(dt_padded.flat[idx])
        v0, u0 = divmod(idx, w + 2)
        v0, u0 = v0 - 1, u0 - 1
        uv = None
    if peak >= 2.0 and math.isfinite(peak):
        if uv is None:
            du, dv = _subpixel_peak(dt_padded[1:-1, 1:-1], u0, v0)
            uv = (u0 + du, v0 + dv)
        if float(np.hypot(uv[0] - ref_px[0], uv[1] - ref_px[1])) <= gate_px:
            return uv, peak, ""
    if dt_full is not None:
        dt_full[:y0] = 0.0  # (obstacles) the whole image's transform, for the labelling below
        dt_full[y1:] = 0.0
        dt_padded = dt_full
    dt = dt_padded[1:-1, 1:-1]
    n, labels, stats, _ = cv2.connectedComponentsWithStats(free.view(np.uint8), connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    order = np.argsort(-areas)[:8] + 1
    order = [k for k in order if stats[k, cv2.CC_STAT_AREA] >= params.min_region_px]
    if not order:
        return (math.nan, math.nan), 0.0, f"no free region of at least {params.min_region_px} px"
    best = None
    rejected = []
    closed_gate = params.closed_gate_px / params.downsample
    for k in order:
        x, y, bw, bh = stats[k, 0], stats[k, 1], stats[k, 2], stats[k, 3]
        # a region that touches the image border is a partial view (thesis fig. 4.10); one closed
        # by obstacles all around has a trustworthy centre and gets the wider gate
        closed = x > 0 and y > 0 and x + bw < w and y + bh < h
        sub = np.where(labels[y : y + bh, x : x + bw] == k, dt[y : y + bh, x : x + bw], -1.0)
        idx = int(np.argmax(sub))
        cv_, cu = divmod(idx, bw)
        du, dv = _subpixel_peak(dt, cu + x, cv_ + y)
        uv = (float(cu + x) + du, float(cv_ + y) + dv)
        clear = float(sub.flat[idx])
        dist = float(np.hypot(uv[0] - ref_px[0], uv[1] - ref_px[1]))
        if dist > (max(gate_px, closed_gate) if closed else gate_px):
            rejected.append((dist, uv, clear))
            continue
        if best is None or clear > best[1]:
            best = (uv, clear)
    if best is not None:
        return best[0], best[1], ""
    dist, uv, clear = min(rejected, key=lambda r: r[0])
    s = params.downsample
    return (
        uv,
        clear,
        f"centre ({uv[0] * s + (s - 1) / 2:.0f}, {uv[1] * s + (s - 1) / 2:.0f}) is {dist * s:.0f} px from the "
        f"image centre, beyond the {params.gate_px:.0f} px gate",
    )


def _subpixel_peak(dt: np.ndarray, u: int, v: int) -> tuple[float, float]:
    """Sub-pixel offset (du, dv) of a distance-transform maximum by a parabola through each axis."""
    h, w = dt.shape
    f0 = float(dt[v, u])
    out = [0.0, 0.0]
    for k, (a, c) in enumerate((((v, u - 1), (v, u + 1)), ((v - 1, u), (v + 1, u)))):
        if not (0 <= a[0] < h and 0 <= a[1] < w and 0 <= c[0] < h and 0 <= c[1] < w):
            continue
        fm, fp = float(dt[a]), float(dt[c])
        den = fm - 2 * f0 + fp
        if den < -1e-9:
            out[k] = min(max(0.5 * (fm - fp) / den, -0.5), 0.5)
    return out[0], out[1]


def _fail(reason, *, drone_pos, invalid_fraction, stamp_ns, t0, intervals=(), floor=None, edges=None):
    return DescentResult(
        ok=False,
        reason=reason,
        waypoints_m=np.zeros((0, 3)),
        intervals=tuple(intervals),
        drone_position_m=drone_pos,
        invalid_fraction=float(invalid_fraction),
        floor_distance_m=floor,
        stamp_ns=int(stamp_ns),
        processing_ms=(time.perf_counter() - t0) * 1e3,
        edges_m=np.zeros(0) if edges is None else edges,
    )


# ---------------------------------------------------------------------------------------------
# The planner
# ---------------------------------------------------------------------------------------------


def plan_ascent(
    depth_m: np.ndarray,
    camera_info: messages.CameraInfo,
    T_map_optical: np.ndarray,
    *,
    params: DescentParams = DescentParams(),
    stamp_ns: int = 0,
    now_ns: int | None = None,
) -> DescentResult:
    """Plan the climb from one frame of the top ToF camera, looking up: :func:`plan_descent`'s steps with
    the planes above the camera, a rising path and no floor (see the module docstring).

    The free-area centres are where the drone clears wall and ladder above it; the path (waypoints
    rising from the drone) leads to them. Falsy with a reason (stale frame, too many invalid pixels, no
    free area) when the climb must not rely on it. Raises ValueError as :func:`plan_descent` does, and
    when ``T_map_optical``'s optical axis does not point up (within 60° of the vertical).
    """
    T = np.asarray(T_map_optical, dtype=float)
    if T.shape == (4, 4) and np.all(np.isfinite(T)) and T[2, 2] < 0.5:
        raise ValueError(f"T_map_optical must look up (optical axis within 60° of map +z), its axis' z is {T[2, 2]:.2f}")
    return _plan(depth_m, camera_info, T_map_optical, params=params, stamp_ns=stamp_ns, now_ns=now_ns, up=True)


def plan_descent(
    depth_m: np.ndarray,
    camera_info: messages.CameraInfo,
    T_map_optical: np.ndarray,
    *,
    params: DescentParams = DescentParams(),
    stamp_ns: int = 0,
    now_ns: int | None = None,
) -> DescentResult:
    """Plan a descent path from one downward ToF depth frame (thesis §4.3).

    Parameters
    ----------
    depth_m : (H, W) float
        Depth (optical z) in metres; NaN, 0 and values outside the camera's range are invalid.
    camera_info : messages.CameraInfo
        The ToF camera (pinhole ``K``, ``T_base_optical``, ``depth_min_m``/``depth_max_m``).
    T_map_optical : (4, 4) float
        The optical frame's pose in ``map`` at the frame's capture time.
    params : DescentParams
    stamp_ns : int
        The frame's capture time.
    now_ns : int, optional
        The current time; with it a frame older than ``params.max_age_s`` fails as stale.

    Returns
    -------
    DescentResult
        Falsy with a reason when there is no valid centre, too many invalid pixels, or the frame is
        stale: the drone must then hold.

    Raises
    ------
    ValueError
        When an argument breaks the contract (shape, dtype, camera model), naming it.
    """
    return _plan(depth_m, camera_info, T_map_optical, params=params, stamp_ns=stamp_ns, now_ns=now_ns, up=False)


def _plan(depth_m, camera_info, T_map_optical, *, params: DescentParams, stamp_ns: int, now_ns: int | None, up: bool) -> DescentResult:
    """:func:`plan_descent` (``up`` False) or :func:`plan_ascent` (``up`` True)."""
    t0 = time.perf_counter()
    import cv2

    depth, cam, T, T_map_base = _checked(depth_m, camera_info, T_map_optical)
    K = cam.K
    drone_pos = T_map_base[:3, 3].copy()
    h, w = depth.shape
    fx = float(K[0, 0])
    dmin = cam.dmin

    if now_ns is not None and (now_ns - stamp_ns) > params.max_age_s * 1e9:
        return _fail(
            f"stale depth: frame is {(now_ns - stamp_ns) / 1e6:.0f} ms old (limit {params.max_age_s * 1e3:.0f} ms)",
            drone_pos=drone_pos, invalid_fraction=math.nan, stamp_ns=stamp_ns, t0=t0,
        )

    # valid: finite, positive and within the camera's range; too near: positive, below its minimum
    # (float32 bounds: the tests NumPy makes comparing the float32 frame with the range, NaN failing both)
    lib = _native_lib()
    ds = params.downsample
    hp, wp = (h // ds, w // ds) if ds > 1 else (h, w)
    d_near_min = np.float32(max(dmin, 0.05))
    if lib is not None:
        depth = np.ascontiguousarray(depth)
        ws, ptr = _workspace(h, w, hp, wp)  # this thread's buffers for a frame of this size (nothing escapes)
        valid, known, vals, minmax = ws["valid"], ws["known"], ws["vals"], ws["minmax"]
        n_valid = lib.sd_plan_prep(depth.ctypes.data, h, w, cam.valid_lo, cam.valid_hi, cam.near_hi is not None,
                                   _F32_TINY, cam.near_hi if cam.near_hi is not None else 0.0, d_near_min, ds, hp, wp,
                                   ptr["valid"], ptr["known"], ptr["vals"], ptr["minmax"])
        if n_valid < 0:
            raise MemoryError("planner kernel sd_plan_prep: out of memory")
        vals = vals[:n_valid]
    else:
        ws = ptr = None
        valid = depth >= cam.valid_lo
        valid &= depth <= cam.valid_hi
        n_valid = int(np.count_nonzero(valid))
    invalid_fraction = 1.0 - n_valid / depth.size
    if n_valid == 0:
        return _fail("no valid depth pixels in the frame", drone_pos=drone_pos, invalid_fraction=1.0, stamp_ns=stamp_ns, t0=t0)
    if invalid_fraction > params.max_invalid_fraction or n_valid < params.min_valid_px:
        return _fail(
            f"too many invalid pixels: {invalid_fraction:.0%} invalid ({n_valid} valid; limits "
            f"{params.max_invalid_fraction:.0%} and {params.min_valid_px} px)",
            drone_pos=drone_pos, invalid_fraction=invalid_fraction, stamp_ns=stamp_ns, t0=t0,
        )
    if lib is None:
        vals = depth[valid]  # the valid depths in raster order
        minmax = (vals.min(), vals.max())

    ref_px = _gate_reference(K, T, params, up)
    floor = None if up else _floor_distance(depth, valid, K, T, ref_px, params, vals)
    if floor is not None and floor <= params.bottom_height_m:
        return DescentResult(
            ok=True,
            reason=f"at bottom: {floor:.2f} m above the floor (limit {params.bottom_height_m:.2f} m); hover",
            waypoints_m=drone_pos[None, :].copy(),
            intervals=(),
            drone_position_m=drone_pos,
            invalid_fraction=invalid_fraction,
            floor_distance_m=floor,
            at_bottom=True,
            stamp_ns=int(stamp_ns),
            processing_ms=(time.perf_counter() - t0) * 1e3,
        )

    # Work on a min-pooled grid (nearest depth of each block, so no obstacle is lost): the distance
    # transforms dominate the cost and a 2× grid makes them 4× cheaper. Known depths: valid ones,
    # too near ones at the nearest depth we plan with, +inf for the rest (judged by _fill_invalid).
    Kp = _pooled_K(K, ds) if ds > 1 else K
    if lib is not None:  # known is pooled already
        depth_v = _fill_invalid_native(lib, known, float(d_near_min), params, ds, ws, ptr)
    else:
        known = np.full(depth.shape, np.inf, dtype=np.float32)
        cv2.copyTo(depth, valid.view(np.uint8), known)
        if cam.near_hi is not None:
            too_near = depth >= _F32_TINY
            too_near &= depth <= cam.near_hi
            known[too_near] = d_near_min
        if ds > 1:
            known = _pool_min(known, ds, hp, wp)
        depth_v = _fill_invalid(known, known != np.inf, float(d_near_min), params, ds)
    fxp = float(Kp[0, 0])
    ref_p = (ref_px - (ds - 1) / 2) / ds
    gate_p = params.gate_px / ds

    # Step 1: equal-count depth intervals (quantiles of the valid depths; a subsample is plenty).
    sub = vals[:: max(1, len(vals) // 4096)]
    edges = _quantiles(sub, _linspace01(params.n_intervals))
    edges[0] = float(minmax[0])
    edges[-1] = float(minmax[1])
    edges = np.maximum.accumulate(edges)

    # Step 2–3: dilate each depth's obstacles by the clearance in pixels *at that depth*; the
    # interval's own pixels are binned finer (depth ratio ≤ dilation_bin_ratio), each bin dilated at
    # its near edge (conservative within the ratio), and accumulated with everything nearer.
    # A bin (b_lo, c] holds the pixels with b_lo < depth ≤ c, the comparisons made in float32 as
    # NumPy makes them for the float32 depths; the bins follow each other, so "not in the bin" is
    # "beyond c, or at most b_lo" (the previous bin's "at most c").
    r_m = params.clearance_radius_m
    d_floor = max(dmin, 0.05)
    ratio = params.dilation_bin_ratio
    free_masks = np.empty((params.n_intervals, hp, wp), dtype=bool)
    # accumulated dilated occupancy (NumPy: inside a one-pixel border of obstacles, the image border
    # for the distance transform of the free area)
    if lib is not None:
        path_masks = _path_masks(ws, ptr, params.n_intervals, hp, wp)  # (not part of the result)
        acc, acc_path, not_own, box = ws["acc"], ws["acc_path"], ws["not_own"], ws["box"]
        free_pad, dt_buf = ws["free_pad"], ws["dt_buf"]  # dt_buf: each bin's transform, written in place by OpenCV
        state, rows = ws["state"], ws["rows"]  # sd_plan_interval's
        acc.fill(0)
        acc_path.fill(0)
        p_acc, p_path, p_not_own, p_box, p_pad, p_dt, p_cpad, p_state, p_rows = (
            ptr["acc"], ptr["acc_path"], ptr["not_own"], ptr["box"], ptr["free_pad"], ptr["dt_buf"], ptr["chamfer_pad"],
            ptr["state"], ptr["rows"])
        p_dv = ptr["filled"] if depth_v is ws["filled"] else ptr["known"] if depth_v is known else _addr(depth_v)
        p_free, p_pmask = _addr(free_masks), ptr["path_masks"]
        r_pc = params.path_clearance_m
    else:
        path_masks = np.empty((params.n_intervals, hp, wp), dtype=bool)
        acc_pad = np.ones((hp + 2, wp + 2), dtype=bool)
        acc = acc_pad[1:-1, 1:-1]
        acc[...] = False
        acc_path = np.zeros((hp, wp), dtype=bool)  # accumulated occupancy dilated by path_clearance_m
        at_most_lo = np.zeros((hp, wp), dtype=bool)  # depth_v ≤ the current bin's lower bound
        n_at_most_lo = 0
    intervals: list[IntervalResult] = []
    lo_prev = -np.inf
    for i in range(params.n_intervals):
        lo, hi = float(edges[i]), float(edges[i + 1])
        free_rows = None
        if lib is not None:
            # the loop below over the interval's bins, and its snapshot, in the kernel (the same operations);
            # a bin whose radii reach 32 px comes back here for OpenCV's transform of the whole image
            state[0], state[1], state[2] = lo_prev, max(lo, d_floor) * ratio, 0.0
            while True:
                n_free = lib.sd_plan_interval(p_dv, hp, wp, p_state, lo, hi, d_floor, ratio, fxp, r_m, r_pc, p_acc, p_path,
                                              p_not_own, p_cpad, p_free + i * hp * wp, p_pmask + i * hp * wp, p_pad, p_rows)
                if n_free != -3:
                    break
                b_lo, c, r_own, r_path, last = state.tolist()
                if lib.sd_plan_bin(p_dv, hp, wp, b_lo, c, -1, p_not_own, p_box):
                    y0, y1, x0, x1 = box.tolist()
                    into = dt_buf[: (y1 - y0) * (x1 - x0)].reshape(y1 - y0, x1 - x0)
                    dt_own = cv2.distanceTransform(not_own[y0:y1, x0:x1], cv2.DIST_L2, 5, dst=into)
                    lib.sd_plan_accumulate(p_dt if dt_own is into else dt_own.ctypes.data, y1 - y0, x1 - x0, r_own,
                                           r_path, p_acc + y0 * wp + x0, wp, p_path + y0 * wp + x0, wp)
                state[0], state[1], state[2] = c, c * ratio, last
            free_rows = rows.tolist()
            cuts = ()
        else:
            cuts = []  # sub-bins of the interval, each at most dilation_bin_ratio deep
            c = max(lo, d_floor) * ratio
            while c < hi:
                cuts.append(c)
                c *= ratio
            cuts.append(hi)
        b_lo = lo_prev
        for c in cuts:  # (NumPy)
            d_near = max(b_lo if math.isfinite(b_lo) else lo, d_floor)
            r_own = fxp * r_m / d_near
            r_path = fxp * params.path_clearance_m / d_near + 0.5
            # Only pixels nearer than the radii to the bin's pixels change: the transform runs on
            # the bin's bounding box grown by them (a chamfer distance is at least the L∞ one, and
            # the shortest chamfer path between two pixels stays in the box they span). OpenCV's
            # transform (IPP's float chamfer) gives the whole image's values there below 32.75 px
            # (checked on 40 000 random masks, tests/onboard/descent/test_planner.py; larger values
            # can differ in the last bit), so radii from 32 px on use the whole image.
            r_max = max(r_own, r_path)
            margin = int(math.ceil(r_max)) + 1 if r_max < 32.0 else -1
            beyond = depth_v > c
            n_own = depth_v.size - int(np.count_nonzero(beyond)) - n_at_most_lo
            b_lo = c
            if n_own:
                not_own_b = beyond | at_most_lo
                if margin >= 0:
                    bx, by, bw, bh = cv2.boundingRect(np.logical_not(not_own_b).view(np.uint8))
                    y0, y1 = max(0, by - margin), min(hp, by + bh + margin)
                    x0, x1 = max(0, bx - margin), min(wp, bx + bw + margin)
                else:
                    y0, y1, x0, x1 = 0, hp, 0, wp
                dt_own = cv2.distanceTransform(not_own_b.view(np.uint8)[y0:y1, x0:x1], cv2.DIST_L2, 5)
                acc[y0:y1, x0:x1] |= dt_own < r_own
                acc_path[y0:y1, x0:x1] |= dt_own < r_path
                np.logical_not(beyond, out=at_most_lo)
                n_at_most_lo += n_own
        lo_prev = hi
        r_px = fx * r_m / max(lo, d_floor)
        if lib is not None:
            free_pad_u8 = free_pad  # (the kernel's snapshot)
        else:
            free_pad = ~acc_pad
            free_masks[i] = free_pad[1:-1, 1:-1]
            np.logical_not(acc_path, out=path_masks[i])
            n_free = int(np.count_nonzero(free_masks[i]))
            free_pad_u8 = free_pad.view(np.uint8)
        free_fraction = n_free / free_masks[i].size
        d_mid = 0.5 * (lo + hi)
        if hi <= lo and i > 0:
            intervals.append(IntervalResult(lo, hi, r_px, free_fraction, (math.nan, math.nan), 0.0, 0.0, False,
                                            "interval is empty (repeated depth values)"))
            continue
        if free_fraction == 0.0:
            intervals.append(IntervalResult(lo, hi, r_px, 0.0, (math.nan, math.nan), 0.0, 0.0, False,
                                            f"no free area left after dilating obstacles by {r_px:.0f} px"))
            continue
        # (OpenCV's transform here: faster than the kernel's on a mostly occupied mask, and exact at any distance)
        uv_p, clear_p, why = _region_centre(free_masks[i], ref_p, gate_p, params, free_pad_u8, free_rows, lib, ws, ptr)
        uv = (uv_p[0] * ds + (ds - 1) / 2, uv_p[1] * ds + (ds - 1) / 2)
        clear_px = clear_p * ds
        clear_m = clear_px * d_mid / fx + params.margin_m if math.isfinite(clear_px) else 0.0
        if why:
            intervals.append(IntervalResult(lo, hi, r_px, free_fraction, uv, clear_px, clear_m, False, why))
            continue
        # Step 4: back-project onto the plane of eq. 4.7 (ENU: below the camera; looking up, above it).
        point, why = _back_project_plane(uv, K, T, float(T[2, 3] + d_mid) if up else float(T[2, 3] - d_mid))
        if why:
            intervals.append(IntervalResult(lo, hi, r_px, free_fraction, uv, clear_px, clear_m, False,
                                            f"back-projection failed: {why}"))
            continue
        intervals.append(IntervalResult(lo, hi, r_px, free_fraction, uv, clear_px, clear_m, True, "", point))

    # Step 5: the path, in small z steps, each checked against the frame's seen surfaces.
    floor_z = None if floor is None else float(T[2, 3] - floor)
    T_opt_map = None
    waypoints = [drone_pos.copy()]
    final: list[IntervalResult] = []
    for iv in intervals:
        if not iv.accepted:
            final.append(iv)
            continue
        target = np.asarray(iv.point_m, dtype=float)
        if floor_z is not None:
            target[2] = max(target[2], floor_z + params.hover_height_m)
        prev = waypoints[-1]
        dz = target[2] - prev[2] if up else prev[2] - target[2]
        if dz <= 1e-6:
            final.append(_replace(iv, accepted=False, reason="centre is not above the path's last waypoint" if up
                                  else "centre is not below the path's last waypoint (floor guard)"))
            continue
        steps = max(1, int(math.ceil(dz / params.z_step_m)))
        seg = prev + (target - prev) * _step_fractions(steps)  # (steps, 3)
        if T_opt_map is None:  # sewerdrone.geometry.invert_transform's operations, T being checked already
            T_opt_map = np.eye(4)
            T_opt_map[:3, :3] = T[:3, :3].T
            T_opt_map[:3, 3] = -T[:3, :3].T @ T[:3, 3]
        if lib is not None:
            why = _check_segment_native(lib, seg, T_opt_map, Kp, edges, path_masks, ws, ptr)
        else:
            why = _check_segment(seg, T_opt_map, Kp, edges, path_masks)
        if why:
            final.append(_replace(iv, accepted=False, reason=why))
            continue
        waypoints.extend(seg)
        final.append(iv)

    n_acc = sum(iv.accepted for iv in final)
    processing_ms = (time.perf_counter() - t0) * 1e3
    if n_acc == 0:
        reasons = "; ".join(f"[{iv.depth_lo_m:.2f}–{iv.depth_hi_m:.2f} m] {iv.reason}" for iv in final)
        return DescentResult(
            ok=False,
            reason=f"no valid centre in any depth interval: {reasons}",
            waypoints_m=np.zeros((0, 3)),
            intervals=tuple(final),
            drone_position_m=drone_pos,
            invalid_fraction=invalid_fraction,
            floor_distance_m=floor,
            stamp_ns=int(stamp_ns),
            processing_ms=processing_ms,
            edges_m=edges,
            free_masks=free_masks,
        )
    return DescentResult(
        ok=True,
        reason=f"{n_acc} of {len(final)} interval centres accepted, path of {len(waypoints)} waypoints",
        waypoints_m=np.asarray(waypoints),
        intervals=tuple(final),
        drone_position_m=drone_pos,
        invalid_fraction=invalid_fraction,
        floor_distance_m=floor,
        stamp_ns=int(stamp_ns),
        processing_ms=processing_ms,
        edges_m=edges,
        free_masks=free_masks,
    )


@lru_cache(maxsize=64)
def _step_fractions(steps: int) -> np.ndarray:
    """``np.arange(1, steps + 1)[:, None] / steps`` (read-only): a path segment's steps."""
    f = np.arange(1, steps + 1)[:, None] / steps
    f.setflags(write=False)
    return f


@lru_cache(maxsize=8)
def _linspace01(n: int) -> np.ndarray:
    """The quantile levels of ``n`` equal-count intervals (read-only)."""
    q = np.linspace(0.0, 1.0, n + 1)
    q.setflags(write=False)
    return q


def _pooled_K(K: np.ndarray, ds: int) -> np.ndarray:
    """The camera matrix of the grid min-pooled by ``ds`` (pixel centres of the blocks)."""
    Kp = K.copy()
    Kp[0, 0], Kp[1, 1] = K[0, 0] / ds, K[1, 1] / ds
    Kp[0, 2], Kp[1, 2] = (K[0, 2] - (ds - 1) / 2) / ds, (K[1, 2] - (ds - 1) / 2) / ds
    return Kp


def _back_project_plane(uv, K: np.ndarray, T: np.ndarray, plane_z_m: float):
    """Thesis eqs. 4.1–4.6 for one pinhole pixel onto ``z = plane_z_m`` (as
    :func:`sewerdrone.geometry.back_project`, without its per-call checks: this runs per interval)."""
    ray = np.array([(uv[0] - K[0, 2]) / K[0, 0], (uv[1] - K[1, 2]) / K[1, 1], 1.0])  # eqs. 4.1–4.2
    dx, dy, dz = (T[:3, :3] @ ray).tolist()  # (NumPy's product; the rest in the same float operations)
    if abs(dz) < 1e-12:
        return None, "ray is parallel to the plane"
    tx, ty, tz = T[0, 3], T[1, 3], T[2, 3]
    lam = (plane_z_m - tz) / dz  # eq. 4.4
    if lam <= 0:
        return None, "plane is behind the camera along this ray"
    return (float(tx + lam * dx), float(ty + lam * dy), float(tz + lam * dz)), ""  # eqs. 4.5–4.6


def _pool_min(a: np.ndarray, ds: int, hp: int, wp: int) -> np.ndarray:
    """The minimum of each ``ds`` × ``ds`` block of float32 ``a`` (no NaN), (hp, wp): rows first with cv2.min
    on row-strided views, then columns with NumPy (cv2 takes no column stride)."""
    import cv2

    rows = a[0 : hp * ds : ds, : wp * ds]
    for i in range(1, ds):
        rows = cv2.min(rows, a[i : hp * ds : ds, : wp * ds])
    out = rows[:, 0::ds].copy()
    for j in range(1, ds):
        np.minimum(out, rows[:, j::ds], out=out)
    return out


def _replace(iv: IntervalResult, **changes) -> IntervalResult:
    import dataclasses

    return dataclasses.replace(iv, **changes)


def _check_segment_native(lib, seg: np.ndarray, T_opt_map: np.ndarray, K: np.ndarray, edges: np.ndarray,
                          path_masks: np.ndarray, ws: dict, ptr: dict) -> str:
    """:func:`_check_segment` with its loop over the points in the kernel (sd_plan_check_path: the same
    operations and lookups); ``path_masks`` is the workspace's (uint8, at ``ptr["path_masks"]``)."""
    n, h, w = path_masks.shape
    p = seg @ T_opt_map[:3, :3].T + T_opt_map[:3, 3]
    edges = np.ascontiguousarray(edges, dtype=np.float64)
    i = lib.sd_plan_check_path(_addr(p), len(p), float(K[0, 0]), float(K[0, 2]), float(K[1, 1]), float(K[1, 2]),
                               _addr(edges), len(edges), ptr["path_masks"], n, h, w, ptr["fail"])
    if i < 0:
        return ""
    kind, qz = ws["fail"].tolist()
    if kind == 1.0:
        return f"path leaves the field of view at {qz:.2f} m depth"
    return f"path to the centre crosses a surface seen at {qz:.2f} m depth"


def _check_segment(seg: np.ndarray, T_opt_map: np.ndarray, K: np.ndarray, edges: np.ndarray, path_masks: np.ndarray) -> str:
    """Why a path segment (M, 3) in ``map`` is unsafe, or "" when every step is clear in the frame."""
    h, w = path_masks.shape[1:]
    p = seg @ T_opt_map[:3, :3].T + T_opt_map[:3, 3]
    edge_list = edges.tolist()
    d_first = edge_list[0]
    fx, cx, fy, cy = float(K[0, 0]), float(K[0, 2]), float(K[1, 1]), float(K[1, 2])
    k_max = len(path_masks) - 1
    for x, y, z in p.tolist():
        if z <= 1e-3:
            continue  # at or above the camera: not seen by a downward camera
        # nearer than anything measured: check the same lateral position at the nearest depth
        qz = max(z, d_first)
        ui, vi = round(fx * x / qz + cx), round(fy * y / qz + cy)
        if not (0 <= ui < w and 0 <= vi < h):
            return f"path leaves the field of view at {qz:.2f} m depth"
        k = min(max(bisect_left(edge_list, z) - 1, 0), k_max)
        if not path_masks[k, vi, ui]:
            return f"path to the centre crosses a surface seen at {qz:.2f} m depth"
    return ""
