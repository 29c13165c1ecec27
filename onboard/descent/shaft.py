"""Shaft-relative localization from one ToF frame: the wall's circle, the drone's offset from the axis.

The thesis's real flights failed on visual-odometry drift. The shaft itself is a landmark: its wall
is a vertical surface of (piecewise) constant radius around a vertical axis, seen all around by the
downward ToF camera. Fitting that circle in the frame gives the drone's lateral offset from the axis
without any drift, because every point is measured relative to the camera.

1. Back-project depth pixels (a strided grid) to 3D in ``map``; keep points on vertical surfaces
   (surface normal from the grid's neighbours within 60° of horizontal): the wall and the ladder's
   faces, not the floor or the street.
2. In horizontal slabs of ``slab_m`` (the radius may change with depth), fit a circle in x–y by
   RANSAC (three-point circles, vectorised) and refine it by iteratively re-weighted least squares
   with a Huber loss on the geometric residual; the ladder's points lie inside the circle and are
   outliers.
3. Combine the slabs' centres → the axis at the drone's level; ``offset = axis − drone`` (x, y). A shaft
   is vertical, so slab centres that drift with depth say the camera's tilt is not what the pose says
   (its mount off by a degree, the attitude estimate): with two or more slabs spanning ``tilt_min_span_m``
   a weighted line centre(z) is fitted and read at the drone's height (a 1° tilt moves the centre 17 mm
   per metre below the camera; the nearest slab is ~1 m down); else, or when the slope exceeds
   ``max_tilt_rad``, the weighted median of the centres.
4. Ladder: wall-like points well inside the circle, clustered in bearing around the axis → the
   ladder's bearing and how far it reaches in (so the free area is known before it is in view).

:class:`ShaftFusion` combines the autopilot's (drifting) position with these drift-free offsets.

Steps 1, 2 and the ladder's point selection run in a C kernel (``onboard/descent/native/shaft.c``, via
:mod:`sewerdrone.native`) when it is built, the NumPy code below otherwise (``SEWERDRONE_NO_NATIVE``):
the same RANSAC draws and decisions, the wall points bit for bit (x86-64, OpenBLAS), the refined
circles to rounding (≤ 2.4e-15 m over the benchmark's frames); a decision the rounding could tip is
left to NumPy (see :func:`estimate_shaft`). ``tests/onboard/descent/test_shaft_native.py`` compares
both paths.
"""

from __future__ import annotations

import functools
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from onboard.descent.planner import _addr, _check_inputs, _median
from sewerdrone import messages

log = logging.getLogger(__name__)

__all__ = ["FusedLateral", "ShaftFit", "ShaftFusion", "ShaftParams", "SlabFit", "estimate_shaft"]


@dataclass(frozen=True)
class ShaftParams:
    """Tunables of :func:`estimate_shaft`.

    Attributes
    ----------
    stride_px : int
        Use every ``stride_px``-th pixel in each direction.
    max_normal_z : float
        Points whose unit normal has ``|n_z|`` above this are not on a vertical surface.
    slab_m : float
        Height of the horizontal slabs fitted separately.
    min_slab_points : int
        Slabs with fewer wall points are skipped.
    radius_range_m : (float, float)
        Plausible shaft radii.
    inlier_m : float
        RANSAC inlier band around the circle.
    ransac_hypotheses : int
    huber_m : float
        Huber threshold of the refinement.
    min_inlier_fraction : float
        A slab fit with fewer inliers is rejected.
    min_coverage : float
        Fraction of 16 bearing sectors around the centre that must hold inliers (a short arc fits
        badly).
    max_offset_m : float
        Axis farther than this from the drone is implausible.
    ladder_min_inset_m : float
        Points this far inside the circle may be the ladder.
    ladder_min_points : int
    ladder_min_resultant : float
        Mean resultant length of the inside points' bearings (1 = all on one side).
    tilt_min_span_m : float
        The slabs' heights must span this much for the axis line (0 = always the median).
    max_tilt_rad : float
        A steeper line is not trusted (the median is used).
    seed : int
        RANSAC's random seed (the function is deterministic).
    """

    stride_px: int = 2
    max_normal_z: float = 0.5
    slab_m: float = 0.5
    min_slab_points: int = 60
    radius_range_m: tuple[float, float] = (0.2, 0.8)
    inlier_m: float = 0.02
    ransac_hypotheses: int = 64
    huber_m: float = 0.01
    min_inlier_fraction: float = 0.5
    min_coverage: float = 0.5
    max_offset_m: float = 0.6
    ladder_min_inset_m: float = 0.04
    ladder_min_points: int = 20
    ladder_min_resultant: float = 0.8
    tilt_min_span_m: float = 0.4
    max_tilt_rad: float = math.radians(3.0)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.stride_px < 1:
            raise ValueError(f"stride_px must be ≥ 1, got {self.stride_px}")
        lo, hi = self.radius_range_m
        if not (0 < lo < hi):
            raise ValueError(f"radius_range_m must be (lo, hi) with 0 < lo < hi, got {self.radius_range_m}")
        if self.slab_m <= 0 or self.inlier_m <= 0 or self.huber_m <= 0:
            raise ValueError("slab_m, inlier_m and huber_m must be positive")


@dataclass(frozen=True)
class SlabFit:
    """The circle fitted in one horizontal slab ``[z_lo_m, z_hi_m]`` of ``map``."""

    z_lo_m: float
    z_hi_m: float
    n_points: int
    center_xy_m: tuple[float, float]
    radius_m: float
    inlier_fraction: float
    coverage: float
    ok: bool
    reason: str = ""


@dataclass(frozen=True)
class ShaftFit:
    """The shaft relative to the drone from one frame; falsy with ``reason`` when not fitted.

    Attributes
    ----------
    axis_xy_m : (2,) float
        The axis in ``map`` (in the autopilot's map: it moves with the autopilot's drift).
    offset_m : (2,) float
        ``axis_xy_m − drone_xy_m``: what to fly to be on the axis; drift-free.
    radius_m : float
        The wall's radius in the slab nearest the drone.
    inlier_fraction : float
        Inliers of the used slabs over their wall points.
    ladder_bearing_rad : float or None
        Direction of the ladder from the axis in ``map`` (None if not seen).
    ladder_inset_m : float or None
        How far the ladder reaches in from the wall.
    drone_xy_m : (2,) float
        The drone's (base_link) position the offset is relative to.
    slabs : tuple of SlabFit
    """

    ok: bool
    reason: str
    axis_xy_m: np.ndarray
    offset_m: np.ndarray
    radius_m: float
    inlier_fraction: float
    drone_xy_m: np.ndarray
    ladder_bearing_rad: float | None = None
    ladder_inset_m: float | None = None
    slabs: tuple[SlabFit, ...] = ()
    n_points: int = 0
    stamp_ns: int = 0
    processing_ms: float = 0.0

    def __bool__(self) -> bool:
        return bool(self.ok)

    @property
    def safe_center_xy_m(self) -> np.ndarray:
        """The free area's centre: the axis moved away from the ladder by half its inset."""
        if self.ladder_bearing_rad is None or self.ladder_inset_m is None:
            return np.asarray(self.axis_xy_m, dtype=float)
        b = self.ladder_bearing_rad
        return np.asarray(self.axis_xy_m, dtype=float) - 0.5 * self.ladder_inset_m * np.array([math.cos(b), math.sin(b)])

    def to_message(self, header: messages.Header) -> messages.ShaftEstimate:
        return messages.ShaftEstimate(
            header=header,
            ok=bool(self.ok),
            reason=self.reason,
            axis_xy_m=(float(self.axis_xy_m[0]), float(self.axis_xy_m[1])),
            offset_m=(float(self.offset_m[0]), float(self.offset_m[1])),
            radius_m=float(self.radius_m),
            inlier_fraction=float(self.inlier_fraction),
            ladder_bearing_rad=None if self.ladder_bearing_rad is None else float(self.ladder_bearing_rad),
            ladder_inset_m=None if self.ladder_bearing_rad is None or self.ladder_inset_m is None else float(self.ladder_inset_m),
        )


def _nan2() -> np.ndarray:
    return np.full(2, np.nan)


@functools.lru_cache(maxsize=8)
def _grid_rays(h: int, w: int, s: int, fx: float, fy: float, cx: float, cy: float) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole-normalised x and y (h, w) of the every-``s``-th-pixel grid (read-only; the same per camera)."""
    vv, uu = np.mgrid[0:h, 0:w]
    x = (uu * s - cx) / fx
    y = (vv * s - cy) / fy
    x.flags.writeable = False
    y.flags.writeable = False
    return x, y


def _wall_points(depth: np.ndarray, K: np.ndarray, T: np.ndarray, dmin: float, dmax: float, p: ShaftParams):
    """Grid points (N, 3) in ``map`` that lie on vertical surfaces."""
    s = p.stride_px
    d = depth[::s, ::s].astype(np.float64)
    h, w = d.shape
    x, y = _grid_rays(h, w, s, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d >= dmin) & (d <= dmax)
    P_opt = np.stack((x * d, y * d, d), axis=-1)
    P = P_opt @ T[:3, :3].T + T[:3, 3]
    # normals from central differences on the grid; only where all four neighbours are valid and
    # close in depth (no depth edge in between)
    du = P[1:-1, 2:] - P[1:-1, :-2]
    dv = P[2:, 1:-1] - P[:-2, 1:-1]
    n = np.cross(du, dv)
    nn = np.linalg.norm(n, axis=-1)
    dc = d[1:-1, 1:-1]
    with np.errstate(invalid="ignore"):
        ok = (
            valid[1:-1, 1:-1] & valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1]
            & (np.abs(d[1:-1, 2:] - d[1:-1, :-2]) < 0.15 * dc) & (np.abs(d[2:, 1:-1] - d[:-2, 1:-1]) < 0.15 * dc)
            & (nn > 1e-12)
        )
        vertical = ok & (np.abs(n[..., 2]) < p.max_normal_z * nn)
    return P[1:-1, 1:-1][vertical], int(ok.sum())


def _circles_from_triples(a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Circumcircles (centres (M, 2), radii (M,)) of point triples; NaN for collinear ones."""
    ax, ay = a[:, 0], a[:, 1]
    bx, by = b[:, 0], b[:, 1]
    cx, cy = c[:, 0], c[:, 1]
    dd = 2 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
    with np.errstate(invalid="ignore", divide="ignore"):
        ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / dd
        uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / dd
    centres = np.column_stack((ux, uy))
    r = np.hypot(ax - ux, ay - uy)
    bad = np.abs(dd) < 1e-12
    centres[bad] = np.nan
    r[bad] = np.nan
    return centres, r


def _fit_circle(xy: np.ndarray, guess_xy: np.ndarray, p: ShaftParams, rng: np.random.Generator):
    """RANSAC + Huber-IRLS circle fit; returns (centre, radius, inlier mask, reason)."""
    n = len(xy)
    lo, hi = p.radius_range_m
    idx = rng.integers(0, n, size=(p.ransac_hypotheses, 3))
    centres, radii = _circles_from_triples(xy[idx[:, 0]], xy[idx[:, 1]], xy[idx[:, 2]])
    with np.errstate(invalid="ignore"):
        plausible = (radii >= lo) & (radii <= hi) & (np.hypot(*(centres - guess_xy).T) <= p.max_offset_m + hi)
    if not plausible.any():
        return None, math.nan, None, "no plausible three-point circle (radius or position out of range)"
    centres, radii = centres[plausible], radii[plausible]
    score_pts = xy[:: max(1, n // 250)]
    res = np.abs(np.hypot(score_pts[None, :, 0] - centres[:, None, 0], score_pts[None, :, 1] - centres[:, None, 1]) - radii[:, None])
    counts = (res < p.inlier_m).sum(axis=1)
    best = int(np.argmax(counts))
    c, r = centres[best].copy(), float(radii[best])
    # refine: Gauss–Newton on the geometric residual, Huber weights (IRLS), points near the circle.
    # (The same operations as ever, with fewer passes: |e| once, the Jacobian written in place into
    # one C-ordered (n, 3) array whose last column is set once; the results are bit for bit equal.)
    X, Y = np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1])
    J = np.empty((n, 3))
    J[:, 2] = -1.0
    dx, dy, dist, ae = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    for _ in range(6):
        np.subtract(X, c[0], out=dx)
        np.subtract(Y, c[1], out=dy)
        np.hypot(dx, dy, out=dist)
        e = dist - r
        np.abs(e, out=ae)
        near = ae < 4 * p.inlier_m
        if np.count_nonzero(near) < 3:
            break
        wgt = np.where(ae <= p.huber_m, 1.0, p.huber_m / np.maximum(ae, 1e-12)) * near
        safe = np.maximum(dist, 1e-9)
        np.divide(np.negative(dx), safe, out=J[:, 0])
        np.divide(np.negative(dy), safe, out=J[:, 1])
        A = J.T @ (J * wgt[:, None])
        g = J.T @ (wgt * e)
        try:
            step = np.linalg.solve(A, -g)
        except np.linalg.LinAlgError:
            break
        c += step[:2]
        r += float(step[2])
        if math.sqrt(float(step.dot(step))) < 1e-6:  # np.linalg.norm(step)
            break
    inl = np.abs(np.hypot(X - c[0], Y - c[1]) - r) < p.inlier_m
    return c, r, inl, ""


def _coverage(xy: np.ndarray, c: np.ndarray) -> float:
    if len(xy) == 0:
        return 0.0
    ang = np.arctan2(xy[:, 1] - c[1], xy[:, 0] - c[0])
    sectors = np.floor((ang + math.pi) / (2 * math.pi) * 16).astype(int) % 16
    counts = np.bincount(sectors, minlength=16)
    return float((counts >= max(2, len(xy) // 200)).mean())


def _weighted_median(values, weights) -> float:
    """The value where the cumulated weights (in the values' order) first reach half their sum.

    (``values[order][np.searchsorted(np.cumsum(weights[order]), 0.5 * total)]`` with ``order`` the
    values' argsort, in plain floats: the same value. Where tied values are ordered otherwise the
    chosen value is the same, and the sums are the same for weights that are whole numbers, as the
    fit's inlier counts are.)"""
    pairs = sorted(zip(values, weights), key=lambda vw: vw[0])
    total = 0.0
    cw = []
    for _, wt in pairs:
        total += wt
        cw.append(total)
    half = 0.5 * total
    for (v, _), c in zip(pairs, cw):
        if c >= half:  # np.searchsorted (side "left"): the first sum not below half
            return float(v)
    return float(pairs[-1][0])  # (NaN sums only)


# ---------------------------------------------------------------------------------------------
# The C kernel (onboard/descent/native/shaft.c), with the NumPy code above as the fallback
# ---------------------------------------------------------------------------------------------

_NATIVE = "onboard.descent._shaft_c"
_NATIVE_ERRORS = {-1: "bad argument", -2: "out of memory"}
_UNDECIDED = -3  # SD_UNDECIDED in shaft.c
_EDGE_M = 1e-12  # SD_EDGE_M in shaft.c: a kernel's value this close to a threshold is NumPy's to judge
# sd_shaft_fit_slabs's output columns and statuses (O_* and ST_* in shaft.c)
_ST_FEW, _ST_NO_CIRCLE, _ST_FITTED, _ST_UNDECIDED = 0, 1, 2, 3
_NO_CIRCLE = "no plausible three-point circle (radius or position out of range)"


def _signatures() -> dict:
    import ctypes

    vp, lg, dbl = ctypes.c_void_p, ctypes.c_long, ctypes.c_double
    return {
        "sd_shaft_wall_points": ([vp, lg, lg, lg, lg, dbl, dbl, dbl, dbl, vp, dbl, dbl, dbl, vp, vp], lg),
        "sd_shaft_fit_slabs": ([vp, lg, vp, lg, lg, vp, lg, lg, vp, vp], ctypes.c_int),
        "sd_shaft_ladder": ([vp, lg, vp, vp, lg, vp, vp, dbl, dbl, vp, vp, vp], lg),
    }


def _native_lib():
    """The loaded kernel with its argument types declared, or None (see :func:`why_not_native`); kept
    after the first call (every frame asks)."""
    from sewerdrone import native

    return native.bound(_NATIVE, "the shaft fit", _signatures)


def uses_native() -> bool:
    """Whether :func:`estimate_shaft` runs its loops in the C kernel."""
    return _native_lib() is not None


def why_not_native() -> str:
    """Why the C kernel is not used ('' when it is)."""
    from sewerdrone import native

    return "" if _native_lib() is not None else native.why_missing(_NATIVE)


def _native_check(rc: int, fn: str) -> int:
    if rc < 0 and rc != _UNDECIDED:
        if rc == -2:
            raise MemoryError(f"shaft kernel {fn}: out of memory")
        raise ValueError(f"shaft kernel {fn} refused its arguments ({_NATIVE_ERRORS.get(rc, rc)})")
    return rc


def _wall_points_native(lib, depth: np.ndarray, K: np.ndarray, T: np.ndarray, dmin: float, dmax: float, p: ShaftParams):
    """:func:`_wall_points` in C: the same points (bit for bit where NumPy's matmul fuses its multiply-adds)."""
    import ctypes

    if depth.dtype != np.float32 or depth.strides[1] != 4 or depth.strides[0] % 4 or depth.strides[0] < 4 * depth.shape[1]:
        depth = np.ascontiguousarray(depth, dtype=np.float32)
    H, W = depth.shape
    s = p.stride_px
    h, w = -(-H // s), -(-W // s)
    out = np.empty((max(h - 2, 0) * max(w - 2, 0), 3))
    Tc = np.ascontiguousarray(T, dtype=np.float64)
    n_surface = ctypes.c_long(0)
    n = _native_check(lib.sd_shaft_wall_points(
        _addr(depth), H, W, depth.strides[0] // 4, s, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
        _addr(Tc), float(dmin), float(dmax), float(p.max_normal_z), _addr(out), ctypes.byref(n_surface),
    ), "sd_shaft_wall_points")
    return out[:n], int(n_surface.value)


# ---------------------------------------------------------------------------------------------
# The frame's fit
# ---------------------------------------------------------------------------------------------


class _SlabCircle(NamedTuple):
    """One slab's circle as the fit left it (before the plausibility checks)."""

    n_points: int
    status: int  # _ST_FEW, _ST_NO_CIRCLE or _ST_FITTED
    center_xy_m: np.ndarray | None = None
    radius_m: float = math.nan
    n_inliers: int = 0
    coverage: float = 0.0


def _slab_circles_numpy(pts, slab_of, n_slabs, drone_xy, p: ShaftParams, rng) -> list[_SlabCircle]:
    out = []
    for k in range(n_slabs):
        xy = pts[slab_of == k, :2]
        if len(xy) < p.min_slab_points:
            out.append(_SlabCircle(len(xy), _ST_FEW))
            continue
        c, r, inl, why = _fit_circle(xy, drone_xy, p, rng)
        if why:
            out.append(_SlabCircle(len(xy), _ST_NO_CIRCLE))
            continue
        out.append(_SlabCircle(len(xy), _ST_FITTED, c, r, int(inl.sum()), _coverage(xy[inl], c)))
    return out


def _slab_circles_native(lib, pts, slab_of, n_slabs, drone_xy, p: ShaftParams, rng) -> list[_SlabCircle] | None:
    """:func:`_slab_circles_numpy` in one C call: RANSAC's draws are made here, slab by slab, as there.
    None when the kernel leaves a decision to NumPy (see shaft.c)."""
    counts = np.bincount(slab_of, minlength=n_slabs).tolist()
    H = p.ransac_hypotheses
    draws = [rng.integers(0, n, size=(H, 3)) for n in counts if n >= p.min_slab_points]
    idx = np.ascontiguousarray(np.concatenate(draws) if draws else np.zeros((0, 3)), dtype=np.int64)
    lo, hi = p.radius_range_m
    prm = np.array([drone_xy[0], drone_xy[1], lo, hi, p.max_offset_m + hi, p.inlier_m, p.huber_m, 4 * p.inlier_m],
                   dtype=np.float64)
    pts = np.ascontiguousarray(pts, dtype=np.float64)
    slab_of = np.ascontiguousarray(slab_of, dtype=np.int64)
    o = np.empty((n_slabs, 7))
    _native_check(lib.sd_shaft_fit_slabs(_addr(pts), len(pts), _addr(slab_of), n_slabs, p.min_slab_points,
                                         _addr(idx) if len(idx) else idx.ctypes.data, len(draws), H, _addr(prm), _addr(o)),
                  "sd_shaft_fit_slabs")
    rows = o.tolist()
    if any(row[0] == _ST_UNDECIDED for row in rows):
        return None
    return [
        _SlabCircle(int(row[1]), _ST_FITTED, np.array(row[2:4]), row[4], int(row[5]), row[6])
        if int(row[0]) == _ST_FITTED else _SlabCircle(int(row[1]), int(row[0]))
        for row in rows
    ]


def _ladder_points_numpy(pts, slab_of, r_slab, axis, slope, z_ref, p: ShaftParams):
    """The ladder's candidates: x, y from the axis and the inset of each wall-like point well inside its slab's circle."""
    r_pt = r_slab[slab_of]
    rel = pts[:, :2] - (axis + (pts[:, 2:3] - z_ref) * slope)  # from the axis at each point's height
    dist = np.hypot(rel[:, 0], rel[:, 1])
    with np.errstate(invalid="ignore"):
        inside = np.isfinite(r_pt) & (dist < r_pt - p.ladder_min_inset_m) & (dist > 0.3 * r_pt)
    return rel[inside, 0], rel[inside, 1], r_pt[inside] - dist[inside]


def _ladder_points_native(lib, pts, slab_of, r_slab, axis, slope, z_ref, p: ShaftParams):
    """:func:`_ladder_points_numpy` in C; None when a point lies within rounding of the inset band's edge."""
    n = len(pts)
    out = np.empty((3, n))
    pts = np.ascontiguousarray(pts, dtype=np.float64)
    slab_of = np.ascontiguousarray(slab_of, dtype=np.int64)
    r_slab = np.ascontiguousarray(r_slab, dtype=np.float64)
    axis = np.ascontiguousarray(axis, dtype=np.float64)
    slope = np.ascontiguousarray(slope, dtype=np.float64)
    p_out = _addr(out) if n else out.ctypes.data
    m = _native_check(lib.sd_shaft_ladder(_addr(pts) if n else pts.ctypes.data, n, _addr(slab_of) if n else slab_of.ctypes.data,
                                          _addr(r_slab), len(r_slab), _addr(axis), _addr(slope), float(z_ref),
                                          float(p.ladder_min_inset_m), p_out, p_out + 8 * n, p_out + 16 * n), "sd_shaft_ladder")
    return None if m == _UNDECIDED else (out[0, :m], out[1, :m], out[2, :m])


def estimate_shaft(
    depth_m: np.ndarray,
    camera_info: messages.CameraInfo,
    T_map_optical: np.ndarray,
    *,
    params: ShaftParams = ShaftParams(),
    stamp_ns: int = 0,
) -> ShaftFit:
    """Fit the shaft's wall in one downward ToF frame: axis, the drone's offset from it, ladder.

    The per-point loops run in the C kernel (``onboard/descent/native/shaft.c``) when it is built and in
    NumPy otherwise (:func:`uses_native`); both give the same fit: the same RANSAC draws and decisions,
    the refined circles equal to rounding (the kernel's sums run in another order than BLAS's). Where
    that rounding could tip a decision (a value within 1e-12 of its threshold, an ill-conditioned
    refinement) the kernel does not decide and the frame is fitted with NumPy.

    Parameters
    ----------
    depth_m : (H, W) float
        Depth (optical z) in metres; NaN/0/out of range = invalid.
    camera_info : messages.CameraInfo
        The ToF camera (pinhole).
    T_map_optical : (4, 4) float
        The optical frame's pose in ``map`` at the frame's capture time.
    params : ShaftParams
    stamp_ns : int

    Returns
    -------
    ShaftFit
        Falsy with a reason when too few wall points are seen or no slab fits a plausible circle.

    Raises
    ------
    ValueError
        When an argument breaks the contract, naming it.
    """
    return _estimate_shaft(depth_m, camera_info, T_map_optical, params, stamp_ns, _native_lib())


def _estimate_shaft(depth_m, camera_info, T_map_optical, params: ShaftParams, stamp_ns: int, lib) -> ShaftFit:
    """:func:`estimate_shaft` with the C kernel ``lib``, or with NumPy alone when ``lib`` is None."""
    t0 = time.perf_counter()
    fit = _fit_frame(depth_m, camera_info, T_map_optical, params, stamp_ns, lib, t0)
    if fit is None:
        log.debug("shaft fit: a decision within rounding of its threshold; NumPy fits this frame")
        fit = _fit_frame(depth_m, camera_info, T_map_optical, params, stamp_ns, None, t0)
    return fit


_rngs = threading.local()


def _fresh_rng(seed: int) -> np.random.Generator:
    """``np.random.default_rng(seed)`` as it is when made (its first draws the same): this thread's
    generator for ``seed``, its state set back to the fresh one's (a tenth of making one)."""
    cached = getattr(_rngs, "entry", None)
    if cached is None or cached[0] != seed:
        rng = np.random.default_rng(seed)
        _rngs.entry = (seed, rng, rng.bit_generator.state)
        return rng
    cached[1].bit_generator.state = cached[2]
    return cached[1]


def _close_call(lib, value: float, *thresholds: float) -> bool:
    """Whether the kernel's ``value`` is too close to a threshold for its last bits to be trusted."""
    return lib is not None and any(abs(value - t) <= _EDGE_M for t in thresholds)


def _fit_frame(depth_m, camera_info, T_map_optical, params: ShaftParams, stamp_ns: int, lib, t0: float) -> ShaftFit | None:
    """The fit (:func:`estimate_shaft`); None when the C kernel ``lib`` leaves a decision to NumPy."""
    depth, K, T, T_map_base = _check_inputs(depth_m, camera_info, T_map_optical)
    drone_xy = T_map_base[:2, 3].copy()
    dmin = camera_info.depth_min_m if camera_info.depth_min_m > 0 else 0.0
    dmax = camera_info.depth_max_m if camera_info.depth_max_m > 0 else np.inf

    def fail(reason, slabs=(), n=0):
        return ShaftFit(False, reason, _nan2(), _nan2(), math.nan, 0.0, drone_xy, slabs=tuple(slabs), n_points=n,
                        stamp_ns=int(stamp_ns), processing_ms=(time.perf_counter() - t0) * 1e3)

    if lib is not None:
        pts, n_surface = _wall_points_native(lib, depth, K, T, dmin, dmax, params)
    else:
        pts, n_surface = _wall_points(depth, K, T, dmin, dmax, params)
    if len(pts) < params.min_slab_points:
        return fail(f"too few points on vertical surfaces: {len(pts)} (need {params.min_slab_points})", n=len(pts))

    rng = _fresh_rng(params.seed)
    z_top = float(pts[:, 2].max())
    n_slabs = max(1, int(math.ceil((z_top - float(pts[:, 2].min())) / params.slab_m)))
    slab_of = np.minimum(((z_top - pts[:, 2]) / params.slab_m).astype(int), n_slabs - 1)
    if lib is not None:
        circles = _slab_circles_native(lib, pts, slab_of, n_slabs, drone_xy, params, rng)
        if circles is None:
            return None
    else:
        circles = _slab_circles_numpy(pts, slab_of, n_slabs, drone_xy, params, rng)
    slabs: list[SlabFit] = []
    used: list[tuple[np.ndarray, float, int, int, float]] = []  # centre, radius, inliers, points, height
    lo, hi = params.radius_range_m
    for k, sc in enumerate(circles):
        n, c, r = sc.n_points, sc.center_xy_m, sc.radius_m
        z_hi, z_lo = z_top - k * params.slab_m, z_top - (k + 1) * params.slab_m
        if sc.status != _ST_FITTED:
            why = f"{n} wall points, need {params.min_slab_points}" if sc.status == _ST_FEW else _NO_CIRCLE
            slabs.append(SlabFit(z_lo, z_hi, n, (math.nan, math.nan), math.nan, 0.0, 0.0, False, why))
            continue
        frac = sc.n_inliers / n  # (the inlier mask's mean)
        cov = sc.coverage
        off = float(np.hypot(*(c - drone_xy)))
        if _close_call(lib, r, lo, hi) or _close_call(lib, off, params.max_offset_m):
            return None
        reason = ""
        if not (lo <= r <= hi):
            reason = f"radius {r:.3f} m outside {lo}–{hi} m"
        elif off > params.max_offset_m:
            reason = f"axis {off:.2f} m from the drone (limit {params.max_offset_m} m)"
        elif frac < params.min_inlier_fraction:
            reason = f"only {frac:.0%} inliers (need {params.min_inlier_fraction:.0%})"
        elif cov < params.min_coverage:
            reason = f"wall seen over {cov:.0%} of the circle (need {params.min_coverage:.0%})"
        slabs.append(SlabFit(z_lo, z_hi, n, (float(c[0]), float(c[1])), float(r), frac, cov, not reason, reason))
        if not reason:
            used.append((c, float(r), sc.n_inliers, n, 0.5 * (z_lo + z_hi)))
    if not used:
        return fail("no slab gave a plausible circle: " + "; ".join(
            f"[{s.z_hi_m:.2f}…{s.z_lo_m:.2f} m] {s.reason}" for s in slabs), slabs, len(pts))

    cs = np.array([u[0] for u in used])
    wts = np.array([u[2] for u in used], dtype=float)
    cxs, cys = cs[:, 0].tolist(), cs[:, 1].tolist()
    wl = wts.tolist()
    axis = np.array([_weighted_median(cxs, wl), _weighted_median(cys, wl)])
    slope = np.zeros(2)  # d centre / d z (m/m)
    z_ref = float(T_map_base[2, 3])  # the drone's height: the axis where it is
    zs = np.array([u[4] for u in used])
    if params.tilt_min_span_m > 0 and len(used) >= 2 and float(zs.max() - zs.min()) >= params.tilt_min_span_m:
        A = np.column_stack((np.ones(len(zs)), zs - z_ref)) * np.sqrt(wts)[:, None]
        coef, *_ = np.linalg.lstsq(A, cs * np.sqrt(wts)[:, None], rcond=None)  # rows: value at z_ref, slope
        if _close_call(lib, float(np.hypot(*coef[1])), math.tan(params.max_tilt_rad)):
            return None
        if float(np.hypot(*coef[1])) <= math.tan(params.max_tilt_rad):
            axis, slope = coef[0].copy(), coef[1].copy()
    radius = used[0][1]  # the slab nearest the drone
    inlier_fraction = float(sum(u[2] for u in used) / sum(u[3] for u in used))

    # Ladder: wall-like points well inside the circle of their slab, on one side of the axis.
    r_slab = np.full(n_slabs, np.nan)
    for k, s in enumerate(slabs):
        if s.ok:
            r_slab[k] = s.radius_m
    if lib is not None:
        candidates = _ladder_points_native(lib, pts, slab_of, r_slab, axis, slope, z_ref, params)
        if candidates is None:
            return None
    else:
        candidates = _ladder_points_numpy(pts, slab_of, r_slab, axis, slope, z_ref, params)
    rx, ry, insets = candidates
    bearing = inset = None
    if len(rx) >= params.ladder_min_points:
        ang = np.arctan2(ry, rx)
        m = len(ang)  # (the means as ndarray.mean takes them: NumPy's sum over the count)
        cm, sm = float(np.add.reduce(np.cos(ang))) / m, float(np.add.reduce(np.sin(ang))) / m
        if _close_call(lib, math.hypot(cm, sm), params.ladder_min_resultant):
            return None
        if math.hypot(cm, sm) >= params.ladder_min_resultant:
            bearing = math.atan2(sm, cm)
            inset = _median(insets)  # float(np.median(insets))
    return ShaftFit(
        ok=True,
        reason=f"{len(used)} of {len(slabs)} slabs fitted",
        axis_xy_m=axis,
        offset_m=axis - drone_xy,
        radius_m=radius,
        inlier_fraction=inlier_fraction,
        drone_xy_m=drone_xy,
        ladder_bearing_rad=bearing,
        ladder_inset_m=inset,
        slabs=tuple(slabs),
        n_points=len(pts),
        stamp_ns=int(stamp_ns),
        processing_ms=(time.perf_counter() - t0) * 1e3,
    )


# ---------------------------------------------------------------------------------------------
# Fusion with the autopilot's position
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FusedLateral:
    """The drift-corrected lateral estimate.

    Attributes
    ----------
    position_xy_m : (2,) float
        The drone's position in the shaft-anchored ``map``: the autopilot's minus the estimated drift.
    offset_xy_m : (2,) float
        Axis minus the corrected position (what to fly to be on the axis).
    drift_xy_m : (2,) float
        Estimated autopilot drift since the anchor was set.
    sigma_m : float
        1-σ of the drift estimate (per axis).
    ok : bool
        False before the first shaft fit set the anchor.
    reason : str
    """

    position_xy_m: np.ndarray
    offset_xy_m: np.ndarray
    drift_xy_m: np.ndarray
    sigma_m: float
    ok: bool
    reason: str = ""

    def __bool__(self) -> bool:
        return self.ok


class ShaftFusion:
    """Kalman filter on the autopilot's lateral drift, anchored on the shaft's axis.

    State: the drift ``b`` (x, y) of the autopilot's position relative to the true one, a random walk
    (``drift_rate_m_per_sqrt_s``). The anchor is the axis in ``map`` when first seen (or given),
    defined drift-free. Each shaft fit measures ``b = p_autopilot + offset − anchor`` with
    ``meas_sigma_m``; measurements beyond ``gate_sigma`` standard deviations are rejected (a bad fit
    must not yank the estimate). Not thread-safe: one owner calls it.
    """

    def __init__(
        self,
        *,
        anchor_xy_m=None,
        drift_rate_m_per_sqrt_s: float = 0.02,
        meas_sigma_m: float = 0.01,
        gate_sigma: float = 4.0,
    ) -> None:
        if drift_rate_m_per_sqrt_s <= 0 or meas_sigma_m <= 0 or gate_sigma <= 0:
            raise ValueError("drift_rate_m_per_sqrt_s, meas_sigma_m and gate_sigma must be positive")
        self._anchor = None if anchor_xy_m is None else np.asarray(anchor_xy_m, dtype=float).reshape(2)
        self._q = drift_rate_m_per_sqrt_s**2
        self._r = meas_sigma_m**2
        self._gate = gate_sigma
        self._b = np.zeros(2)
        self._P = 0.0 if anchor_xy_m is None else meas_sigma_m**2
        self._t: float | None = None
        self.rejected = 0

    @property
    def anchor_xy_m(self) -> np.ndarray | None:
        return None if self._anchor is None else self._anchor.copy()

    def update(self, t_s: float, autopilot_xy_m, shaft: ShaftFit | messages.ShaftEstimate | None = None) -> FusedLateral:
        """Advance to ``t_s``, fuse ``shaft`` (if ok) measured at the autopilot position ``autopilot_xy_m``.

        ``shaft.offset_m`` must be relative to the autopilot position at the frame's time; pass the
        autopilot position of that time.
        """
        p = np.asarray(autopilot_xy_m, dtype=float).reshape(-1)[:2]
        if self._t is not None and t_s > self._t:
            self._P += self._q * (t_s - self._t)
        self._t = t_s if self._t is None else max(self._t, t_s)
        reason = ""
        if shaft is not None and shaft.ok:
            off = np.asarray(shaft.offset_m, dtype=float)
            if self._anchor is None:
                self._anchor = p + off
                self._b = np.zeros(2)
                self._P = self._r
            else:
                z = p + off - self._anchor
                innov = z - self._b
                S = self._P + self._r
                if float(innov @ innov) / S > self._gate**2 * 2:
                    self.rejected += 1
                    reason = f"shaft fit rejected: innovation {np.linalg.norm(innov):.3f} m"
                else:
                    k = self._P / S
                    self._b = self._b + k * innov
                    self._P = (1 - k) * self._P
        if self._anchor is None:
            return FusedLateral(p.copy(), _nan2(), np.zeros(2), math.inf, False, "no shaft fit yet: no anchor")
        pos = p - self._b
        return FusedLateral(pos, self._anchor - pos, self._b.copy(), math.sqrt(self._P), True, reason)
