"""Shaft survey: the ToF frames of a descent fused into one cloud in the shaft's frame, and its profile.

While it descends and climbs, the downward ToF camera sees the whole wall below it. Each frame is
back-projected at the pose the drone had when it was taken (``T_map_optical``) and shifted by the
axis the shaft localizer fitted in the same frame (:func:`onboard.descent.shaft.estimate_shaft`):
the localizer's axis is measured relative to the camera, so subtracting it removes the visual
odometry's lateral drift. The points go into a voxel grid (:class:`SurveyCloud`; each voxel keeps
the mean of its points, so the noise averages out) and :func:`fit_profile` fits, from the fused
cloud:

- the diameter against depth, one circle per bin of ``bin_m`` (5 cm) by Huber-weighted Gauss–Newton
  on the geometric residual (points well inside the circle are the ladder and are left out);
- the axis: a straight line through the bins' centres (its offset at the street and its tilt);
- the ladder: wall-like points well inside their bin's circle, on one side; its bearing around the
  wall (counter-clockwise from +x of ``map``), its width along the wall, how far it reaches in, and
  its extent in depth;
- deformations: each wall voxel's deviation from one fitted cylinder (the axis line and one radius),
  and from its own bin's circle, as maps over depth × bearing.

Frames: the *shaft frame* has its origin on the fitted axis of each frame at the street, x and y
parallel to ``map``'s, z up (``z = map z − street_z_m``; depth below the street is ``−z``). Units are
metres and radians.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from onboard.descent.planner import _check_inputs
from sewerdrone import messages

__all__ = [
    "AxisLine",
    "DeformationMap",
    "LadderFit",
    "ProfileBin",
    "SurveyCloud",
    "SurveyParams",
    "SurveyProfile",
    "fit_profile",
    "frame_points",
]

_OFF = 1 << 20  # voxel index offset: keys stay positive within ±10 km at 1 cm


@dataclass(frozen=True)
class SurveyParams:
    """Tunables of the survey.

    Attributes
    ----------
    voxel_m : float
        Edge of the voxels of the fused cloud.
    stride_px : int
        Use every ``stride_px``-th pixel of a frame in each direction.
    street_z_m : float
        Height of the street in ``map`` (0: ``map``'s origin is the take-off spot on the street).
    max_radius_m : float
        Points farther than this from the frame's axis are not the shaft's.
    min_depth_m : float
        Points less than this below the street are left out: the street, the rim and the mixed pixels
        at the opening's edge (a 10 cm band at the top of the wall goes unsurveyed).
    max_normal_z : float
        A point whose unit normal has ``|n_z|`` above this lies on a horizontal surface (the floor).
    bin_m : float
        Height of the depth bins of the profile.
    min_bin_points : int
        A bin with fewer wall voxels is not fitted.
    min_bin_coverage : float
        Fraction of 16 bearing sectors that must hold inliers for a bin's circle to count.
    huber_m : float
        Huber threshold of the circle fits.
    outlier_m : float
        Voxels farther than this from the circle are ignored (flying pixels, the floor's edge).
    floor_margin_m : float
        Bins reaching this close to the floor are not fitted (the corner's mixed pixels).
    wall_band_m : float
        Voxels more than this inside the circle do not count for the circle (the ladder, strays).
    ladder_min_inset_m : float
        Voxels this far inside their bin's circle (and 4 × the bin's RMS) may be the ladder: a ladder
        standing less far out of the wall is not detected.
    ladder_min_points : int
        Fewer ladder voxels over the whole shaft: no ladder.
    ladder_min_bin_points : int
        A bin holds the ladder when it has at least this many ladder voxels (for its extent).
    ladder_min_share : float
        Share of the points inside the wall that must lie within 0.35 m (along the wall) of their densest
        bearing.
    ladder_min_fraction, ladder_min_density_ratio : float
        The ladder's points must weigh this share of the wall's at least (a 10 cm ladder in a 600 mm
        shaft is ~5 %), and lie this many times denser (per metre along the wall) than the other
        points inside the wall: scattered strays are not a ladder.
    ladder_floor_margin_m : float
        Points this close above the floor are not used for the ladder (mixed pixels at the corner).
    ladder_edge_fraction : float
        The ladder's edges along the wall: where the density of inside points falls below this
        fraction of its peak.
    map_bearing_bins : int
        Columns of the deformation maps (72: 5° each).
    """

    voxel_m: float = 0.015
    stride_px: int = 2
    street_z_m: float = 0.0
    max_radius_m: float = 1.5
    min_depth_m: float = 0.10
    max_normal_z: float = 0.5
    bin_m: float = 0.05
    min_bin_points: int = 40
    min_bin_coverage: float = 0.6
    huber_m: float = 0.004
    outlier_m: float = 0.05
    floor_margin_m: float = 0.1
    wall_band_m: float = 0.025
    ladder_min_inset_m: float = 0.04
    ladder_min_points: int = 30
    ladder_min_bin_points: int = 3
    ladder_min_share: float = 0.35
    ladder_min_fraction: float = 0.005
    ladder_min_density_ratio: float = 10.0
    ladder_floor_margin_m: float = 0.25
    ladder_edge_fraction: float = 0.25
    map_bearing_bins: int = 72

    def __post_init__(self) -> None:
        for name in ("voxel_m", "bin_m", "huber_m", "outlier_m", "max_radius_m", "ladder_min_inset_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not 0.001 <= self.voxel_m <= 0.2:
            raise ValueError(f"voxel_m must be within [0.001, 0.2] m, got {self.voxel_m}")
        if self.bin_m < self.voxel_m:
            raise ValueError(f"bin_m ({self.bin_m}) must be at least voxel_m ({self.voxel_m})")
        if isinstance(self.stride_px, bool) or not isinstance(self.stride_px, int) or self.stride_px < 1:
            raise ValueError(f"stride_px must be an integer ≥ 1, got {self.stride_px!r}")
        if not 0 < self.min_bin_coverage <= 1 or not 0 < self.ladder_min_share <= 1:
            raise ValueError("min_bin_coverage and ladder_min_share must be within (0, 1]")
        if not 4 <= self.map_bearing_bins <= 720:
            raise ValueError(f"map_bearing_bins must be within [4, 720], got {self.map_bearing_bins}")


# ---------------------------------------------------------------------------------------------
# One frame
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FramePoints:
    """A frame's points in the shaft frame: ``xyz_m`` (N, 3) and ``vertical`` (N,) (on a wall-like
    surface, by the normal); falsy with ``reason`` when nothing was kept."""

    xyz_m: np.ndarray
    vertical: np.ndarray
    reason: str = ""

    def __bool__(self) -> bool:
        return len(self.xyz_m) > 0


def frame_points(depth_m: np.ndarray, camera_info: messages.CameraInfo, T_map_optical: np.ndarray,
                 axis_xy_m, *, params: SurveyParams = SurveyParams()) -> FramePoints:
    """Back-project one ToF frame into the shaft frame.

    Parameters
    ----------
    depth_m : (H, W) float
        Depth (optical z) in metres; NaN or out of the camera's range = invalid.
    camera_info : messages.CameraInfo
        The ToF camera (pinhole), as the drone knows it.
    T_map_optical : (4, 4) float
        The optical frame's pose in ``map`` at the frame's capture time (the autopilot's pose).
    axis_xy_m : (2,) float
        The shaft's axis in ``map`` fitted in this frame (``ShaftEstimate.axis_xy_m``).
    params : SurveyParams

    Returns
    -------
    FramePoints
        Points below the street within ``max_radius_m`` of the axis, with their wall-like flag.

    Raises
    ------
    ValueError
        When an argument breaks the contract, naming it.
    """
    depth, K, T, _ = _check_inputs(depth_m, camera_info, T_map_optical)
    axis = np.asarray(axis_xy_m, dtype=float).reshape(-1)
    if axis.shape != (2,) or not np.all(np.isfinite(axis)):
        raise ValueError(f"axis_xy_m must be 2 finite numbers (map x, y), got {axis_xy_m!r}")
    s = params.stride_px
    d = depth[::s, ::s].astype(np.float64)
    h, w = d.shape
    if h < 3 or w < 3:
        return FramePoints(np.zeros((0, 3)), np.zeros(0, bool), "frame too small for the stride")
    dmin = camera_info.depth_min_m if camera_info.depth_min_m > 0 else 0.0
    dmax = camera_info.depth_max_m if camera_info.depth_max_m > 0 else np.inf
    vv, uu = np.mgrid[0:h, 0:w]
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d >= dmin) & (d <= dmax)
    d0 = np.where(valid, d, 0.0)
    P_opt = np.stack(((uu * s - K[0, 2]) / K[0, 0] * d0, (vv * s - K[1, 2]) / K[1, 1] * d0, d0), axis=-1)
    P = P_opt @ T[:3, :3].T + T[:3, 3]
    # normals from the grid's neighbours where they are valid and no depth edge lies between
    vert = np.zeros((h, w), dtype=bool)
    du = P[1:-1, 2:] - P[1:-1, :-2]
    dv = P[2:, 1:-1] - P[:-2, 1:-1]
    n = np.cross(du, dv)
    nn = np.linalg.norm(n, axis=-1)
    dc = d0[1:-1, 1:-1]
    ok = (valid[1:-1, 1:-1] & valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1]
          & (np.abs(d0[1:-1, 2:] - d0[1:-1, :-2]) < 0.15 * dc) & (np.abs(d0[2:, 1:-1] - d0[:-2, 1:-1]) < 0.15 * dc)
          & (nn > 1e-12))
    vert[1:-1, 1:-1] = ok & (np.abs(n[..., 2]) < params.max_normal_z * nn)
    horiz = np.zeros((h, w), dtype=bool)
    horiz[1:-1, 1:-1] = ok & ~vert[1:-1, 1:-1]
    keep = vert | horiz  # points without a trustworthy normal (edges, flying pixels) are left out
    pts = P[keep]
    pts[:, 0] -= axis[0]
    pts[:, 1] -= axis[1]
    pts[:, 2] -= params.street_z_m
    inside = (np.hypot(pts[:, 0], pts[:, 1]) <= params.max_radius_m) & (pts[:, 2] <= -params.min_depth_m)
    if not inside.any():
        return FramePoints(np.zeros((0, 3)), np.zeros(0, bool), "no point below the street near the axis")
    return FramePoints(pts[inside], vert[keep][inside])


# ---------------------------------------------------------------------------------------------
# The fused cloud
# ---------------------------------------------------------------------------------------------


class SurveyCloud:
    """The fused cloud: a voxel grid of ``params.voxel_m`` holding the mean of the points in each voxel.

    Frames are added with :meth:`add_frame` (or points with :meth:`add`); :meth:`points` returns the
    voxels' mean positions, their point counts and whether they lie on a wall-like surface. Not thread
    safe: one owner adds and reads.
    """

    def __init__(self, params: SurveyParams = SurveyParams(), *, max_voxels: int = 4_000_000,
                 merge_every: int = 250_000) -> None:
        if not isinstance(params, SurveyParams):
            raise ValueError(f"params must be SurveyParams, got {type(params).__name__}")
        self.params = params
        self.max_voxels = int(max_voxels)
        self.merge_every = int(merge_every)
        self._keys = np.zeros(0, dtype=np.int64)
        self._sum = np.zeros((0, 3))
        self._n = np.zeros(0, dtype=np.int64)
        self._nv = np.zeros(0, dtype=np.int64)
        self._pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._n_pending = 0
        self.frames = 0
        self.skipped = 0
        self.full = False

    def __len__(self) -> int:
        self._merge()
        return len(self._keys)

    def add_frame(self, depth_m: np.ndarray, camera_info: messages.CameraInfo, T_map_optical: np.ndarray,
                  axis_xy_m) -> int:
        """Add one frame (see :func:`frame_points`); returns the number of points added."""
        fp = frame_points(depth_m, camera_info, T_map_optical, axis_xy_m, params=self.params)
        if not fp:
            self.skipped += 1
            return 0
        self.frames += 1
        return self.add(fp.xyz_m, fp.vertical)

    def add(self, xyz_m: np.ndarray, vertical: np.ndarray | None = None) -> int:
        """Add points (N, 3) in the shaft frame; ``vertical`` (N,) flags wall-like ones (default all).

        Points wait in a buffer and are merged into the grid in batches (one sort per batch)."""
        p = np.asarray(xyz_m, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"xyz_m must have shape (N, 3), got {p.shape}")
        vflag = np.ones(len(p), bool) if vertical is None else np.asarray(vertical, bool).reshape(-1)
        if len(vflag) != len(p):
            raise ValueError(f"vertical must have one flag per point ({len(p)}), got {len(vflag)}")
        fin = np.all(np.isfinite(p), axis=1)
        p, vflag = p[fin], vflag[fin]
        if len(p) == 0 or self.full:
            return 0
        idx = np.floor(p / self.params.voxel_m).astype(np.int64) + _OFF
        keys = (idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2]
        self._pending.append((keys, p, vflag))
        self._n_pending += len(p)
        if self._n_pending >= self.merge_every:
            self._merge()
        return int(len(p))

    def _merge(self) -> None:
        if not self._pending:
            return
        keys = np.concatenate([self._keys] + [k for k, _, _ in self._pending])
        xyz = np.concatenate([self._sum] + [q for _, q, _ in self._pending])
        cnt = np.concatenate([self._n] + [np.ones(len(k), np.int64) for k, _, _ in self._pending])
        cntv = np.concatenate([self._nv] + [v.astype(np.int64) for _, _, v in self._pending])
        self._pending, self._n_pending = [], 0
        uk, inv = np.unique(keys, return_inverse=True)
        if len(uk) > self.max_voxels:
            self.full = True  # keep what was there; drop the batch
            return
        self._sum = np.column_stack([np.bincount(inv, weights=xyz[:, k], minlength=len(uk)) for k in range(3)])
        self._n = np.bincount(inv, weights=cnt, minlength=len(uk)).astype(np.int64)
        self._nv = np.bincount(inv, weights=cntv, minlength=len(uk)).astype(np.int64)
        self._keys = uk

    def points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(xyz_m (N, 3), counts (N,), vertical (N,) bool)``: the voxels' mean points in the shaft frame."""
        self._merge()
        if len(self._keys) == 0:
            return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, bool)
        return self._sum / self._n[:, None], self._n.copy(), (2 * self._nv > self._n)


# ---------------------------------------------------------------------------------------------
# The profile
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProfileBin:
    """The circle fitted in the depth bin ``[depth_lo_m, depth_hi_m]`` (below the street) of the cloud."""

    depth_lo_m: float
    depth_hi_m: float
    n_points: int
    center_xy_m: tuple[float, float]
    diameter_m: float
    rms_m: float
    coverage: float
    ok: bool
    reason: str = ""

    @property
    def depth_m(self) -> float:
        return 0.5 * (self.depth_lo_m + self.depth_hi_m)


@dataclass(frozen=True)
class AxisLine:
    """The axis as a line in the shaft frame: ``centre(depth) = origin_xy_m + depth · slope_xy``."""

    origin_xy_m: tuple[float, float]
    slope_xy: tuple[float, float]

    @property
    def tilt_rad(self) -> float:
        """Angle of the axis from the vertical."""
        return math.atan(math.hypot(*self.slope_xy))

    def at(self, depth_m: np.ndarray) -> np.ndarray:
        """Centres (N, 2) at ``depth_m`` (N,)."""
        d = np.asarray(depth_m, dtype=float).reshape(-1, 1)
        return np.asarray(self.origin_xy_m) + d * np.asarray(self.slope_xy)


@dataclass(frozen=True)
class LadderFit:
    """The ladder; falsy with ``reason`` when none was found.

    ``bearing_rad`` counter-clockwise from +x of ``map`` (seen from the axis), ``width_m`` along the
    wall, ``inset_m`` how far its inner face stands inside the wall, ``top_depth_m``/``bottom_depth_m``
    the depths (below the street) between which it was seen.
    """

    ok: bool
    reason: str
    bearing_rad: float = math.nan
    width_m: float = math.nan
    inset_m: float = math.nan
    top_depth_m: float = math.nan
    bottom_depth_m: float = math.nan
    n_points: int = 0

    def __bool__(self) -> bool:
        return self.ok


@dataclass(frozen=True)
class DeformationMap:
    """Mean deviation of the wall (m, + outwards) over depth × bearing cells; NaN where unseen.

    ``from_cylinder_m`` against one cylinder (the axis line, radius ``cylinder_radius_m``),
    ``from_profile_m`` against each bin's own circle (local dents and bulges). Rows follow
    ``depth_edges_m`` (D + 1), columns ``bearing_edges_rad`` (A + 1, from −π).
    """

    depth_edges_m: np.ndarray
    bearing_edges_rad: np.ndarray
    from_cylinder_m: np.ndarray
    from_profile_m: np.ndarray
    cylinder_radius_m: float


@dataclass(frozen=True)
class SurveyProfile:
    """What :func:`fit_profile` found; falsy with ``reason`` when no bin could be fitted."""

    ok: bool
    reason: str
    bins: tuple[ProfileBin, ...] = ()
    axis: AxisLine | None = None
    ladder: LadderFit = field(default_factory=lambda: LadderFit(False, "not fitted"))
    deformation: DeformationMap | None = None
    floor_depth_m: float = math.nan
    n_points: int = 0
    processing_ms: float = 0.0

    def __bool__(self) -> bool:
        return self.ok

    def fitted_bins(self) -> tuple[ProfileBin, ...]:
        return tuple(b for b in self.bins if b.ok)

    def diameter_at(self, depth_m: float) -> float:
        """The fitted diameter of the bin holding ``depth_m`` (NaN when that bin is not fitted)."""
        for b in self.bins:
            if b.depth_lo_m <= depth_m < b.depth_hi_m:
                return b.diameter_m if b.ok else math.nan
        return math.nan


def _fit_circle(xy: np.ndarray, w: np.ndarray, c0: np.ndarray, p: SurveyParams):
    """Huber-weighted Gauss–Newton circle fit from ``c0``; points more than ``wall_band_m`` inside (the
    ladder) or ``outlier_m`` off the circle get no weight. Returns (centre, radius, inlier mask)."""
    dist = np.hypot(xy[:, 0] - c0[0], xy[:, 1] - c0[1])
    order = np.argsort(dist)
    cw = np.cumsum(w[order])
    # start from the radius of the outer part: the ladder and strays lie inside the wall
    r = float(dist[order][np.searchsorted(cw, 0.6 * cw[-1])])
    c = np.asarray(c0, dtype=float).copy()
    inl = np.zeros(len(xy), bool)
    for _ in range(12):
        dx, dy = xy[:, 0] - c[0], xy[:, 1] - c[1]
        dist = np.hypot(dx, dy)
        e = dist - r
        inl = (e > -p.wall_band_m) & (np.abs(e) < p.outlier_m)
        if inl.sum() < 3:
            break
        ae = np.abs(e)
        wgt = w * inl * np.where(ae <= p.huber_m, 1.0, p.huber_m / np.maximum(ae, 1e-12))
        safe = np.maximum(dist, 1e-9)
        J = np.column_stack((-dx / safe, -dy / safe, -np.ones(len(xy))))
        A = J.T @ (J * wgt[:, None])
        g = J.T @ (wgt * e)
        try:
            step = np.linalg.solve(A, -g)
        except np.linalg.LinAlgError:
            break
        c += step[:2]
        r += float(step[2])
        if np.linalg.norm(step) < 1e-7:
            break
    e = np.hypot(xy[:, 0] - c[0], xy[:, 1] - c[1]) - r
    inl = (e > -p.wall_band_m) & (np.abs(e) < p.outlier_m)
    return c, r, inl, e


def _coverage(xy: np.ndarray, c: np.ndarray) -> float:
    if len(xy) == 0:
        return 0.0
    ang = np.arctan2(xy[:, 1] - c[1], xy[:, 0] - c[0])
    sectors = np.floor((ang + math.pi) / (2 * math.pi) * 16).astype(int) % 16
    return float((np.bincount(sectors, minlength=16) >= 2).mean())


def _wmedian(v: np.ndarray, w: np.ndarray, q: float = 0.5) -> float:
    order = np.argsort(v)
    cw = np.cumsum(w[order])
    return float(v[order][min(len(v) - 1, np.searchsorted(cw, q * cw[-1]))])


def fit_profile(xyz_m: np.ndarray, counts: np.ndarray | None = None, vertical: np.ndarray | None = None, *,
                params: SurveyParams = SurveyParams()) -> SurveyProfile:
    """Fit the shaft's profile, axis, ladder and deformation maps to a fused cloud.

    Parameters
    ----------
    xyz_m : (N, 3) float
        Points in the shaft frame (z up, the street at 0), e.g. :meth:`SurveyCloud.points`.
    counts : (N,) int, optional
        Weight of each point (the raw points in its voxel); default 1.
    vertical : (N,) bool, optional
        Points on wall-like surfaces; the others (the floor) only give ``floor_depth_m``. Default all.
    params : SurveyParams

    Returns
    -------
    SurveyProfile
        Falsy with a reason when the cloud holds no bin with enough wall points.

    Raises
    ------
    ValueError
        When an argument breaks the contract, naming it.
    """
    t0 = time.perf_counter()
    pts = np.asarray(xyz_m, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"xyz_m must have shape (N, 3), got {pts.shape}")
    n = len(pts)
    w_all = np.ones(n) if counts is None else np.asarray(counts, dtype=float).reshape(-1)
    v_all = np.ones(n, bool) if vertical is None else np.asarray(vertical, bool).reshape(-1)
    if len(w_all) != n or len(v_all) != n:
        raise ValueError(f"counts and vertical must have one entry per point ({n})")
    fin = np.all(np.isfinite(pts), axis=1) & (w_all > 0)
    pts, w_all, v_all = pts[fin], w_all[fin], v_all[fin]

    def elapsed() -> float:
        return (time.perf_counter() - t0) * 1e3

    if len(pts) == 0:
        return SurveyProfile(False, "the cloud is empty", processing_ms=elapsed())
    depth = -pts[:, 2]
    floor_depth = math.nan
    floor = ~v_all
    if floor.any():
        fd = depth[floor]
        deep = fd >= np.percentile(fd, 80) - 0.1
        floor_depth = _wmedian(fd[deep], w_all[floor][deep])
    wall = v_all & (np.hypot(pts[:, 0], pts[:, 1]) > 0.1)
    wp, ww, wd = pts[wall], w_all[wall], depth[wall]
    if len(wp) < params.min_bin_points:
        return SurveyProfile(False, f"only {len(wp)} wall points in the cloud (a bin needs {params.min_bin_points})",
                             floor_depth_m=floor_depth, n_points=len(pts), processing_ms=elapsed())
    b = params.bin_m
    k_of = np.floor(wd / b).astype(np.int64)
    k_lo, k_hi = int(k_of.min()), int(k_of.max())
    order = np.argsort(k_of, kind="stable")
    starts = np.searchsorted(k_of[order], np.arange(k_lo, k_hi + 2))
    bins: list[ProfileBin] = []
    resid = np.full(len(wp), np.nan)  # deviation from the bin's circle, per wall point
    inlier = np.zeros(len(wp), bool)
    c_prev = np.zeros(2)
    for j, k in enumerate(range(k_lo, k_hi + 1)):
        sel = order[starts[j]:starts[j + 1]]
        lo, hi = k * b, (k + 1) * b
        if len(sel) < params.min_bin_points:
            bins.append(ProfileBin(lo, hi, len(sel), (math.nan, math.nan), math.nan, math.nan, 0.0, False,
                                   f"{len(sel)} wall points, need {params.min_bin_points}"))
            continue
        if np.isfinite(floor_depth) and hi > floor_depth - params.floor_margin_m:
            bins.append(ProfileBin(lo, hi, len(sel), (math.nan, math.nan), math.nan, math.nan, 0.0, False,
                                   f"within {params.floor_margin_m:.2f} m of the floor (mixed pixels at the corner)"))
            continue
        xy, w = wp[sel, :2], ww[sel]
        c, r, inl, e = _fit_circle(xy, w, c_prev, params)
        cov = _coverage(xy[inl], c)
        reason = ""
        if inl.sum() < params.min_bin_points // 2:
            reason = f"only {int(inl.sum())} points on the circle"
        elif not 0.05 < r < params.max_radius_m:
            reason = f"radius {r:.3f} m is implausible"
        elif cov < params.min_bin_coverage:
            reason = f"wall seen over {cov:.0%} of the circle (need {params.min_bin_coverage:.0%})"
        rms = float(np.sqrt(np.average(e[inl] ** 2, weights=w[inl]))) if inl.any() else math.nan
        bins.append(ProfileBin(lo, hi, len(sel), (float(c[0]), float(c[1])), 2.0 * r, rms, cov, not reason, reason))
        resid[sel] = e
        inlier[sel] = inl
        if not reason:
            c_prev = c.copy()
    good = [bb for bb in bins if bb.ok]
    if not good:
        return SurveyProfile(False, "no depth bin gave a circle: " + "; ".join(sorted({bb.reason for bb in bins}))[:300],
                             bins=tuple(bins), floor_depth_m=floor_depth, n_points=len(pts), processing_ms=elapsed())

    # the axis: a weighted line through the bins' centres
    dc = np.array([bb.depth_m for bb in good])
    cc = np.array([bb.center_xy_m for bb in good])
    wc = np.array([bb.n_points for bb in good], dtype=float)
    if len(good) >= 3 and np.ptp(dc) > 0.2:
        A = np.column_stack((np.ones_like(dc), dc))
        sol = np.linalg.lstsq(A * np.sqrt(wc)[:, None], cc * np.sqrt(wc)[:, None], rcond=None)[0]
        axis = AxisLine((float(sol[0, 0]), float(sol[0, 1])), (float(sol[1, 0]), float(sol[1, 1])))
    else:
        m0 = np.average(cc, axis=0, weights=wc)
        axis = AxisLine((float(m0[0]), float(m0[1])), (0.0, 0.0))

    # per-point lookups of the bin's circle (NaN where the bin was not fitted)
    nb = k_hi - k_lo + 1
    bin_c = np.full((nb, 2), np.nan)
    bin_r = np.full(nb, np.nan)
    bin_rms = np.full(nb, np.nan)
    for bb in good:
        j = int(round(bb.depth_lo_m / b)) - k_lo
        bin_c[j], bin_r[j], bin_rms[j] = bb.center_xy_m, bb.diameter_m / 2, bb.rms_m
    row = k_of - k_lo
    ladder = _fit_ladder(wp, ww, wd, row, bin_c, bin_r, bin_rms, floor_depth, params)
    deformation = _deformation(wp, ww, wd, row, k_lo, resid, inlier, bin_r, axis, ladder, params)
    return SurveyProfile(True, f"{len(good)} of {len(bins)} bins fitted", bins=tuple(bins), axis=axis, ladder=ladder,
                         deformation=deformation, floor_depth_m=floor_depth, n_points=len(pts), processing_ms=elapsed())


def _fit_ladder(wp, ww, wd, row, bin_c, bin_r, bin_rms, floor_depth, p: SurveyParams) -> LadderFit:
    fitted = np.isfinite(bin_r[row])
    if not fitted.any():
        return LadderFit(False, "no fitted bin")
    c = bin_c[row]
    rr = bin_r[row]
    relx, rely = wp[:, 0] - c[:, 0], wp[:, 1] - c[:, 1]
    dist = np.hypot(relx, rely)
    # inside the wall by more than the wall's own scatter in that bin (4 × its RMS)
    thr = np.maximum(p.ladder_min_inset_m, 4.0 * np.nan_to_num(bin_rms[row], nan=1.0))
    with np.errstate(invalid="ignore"):
        cand = fitted & (dist < rr - thr) & (dist > 0.3 * rr)
        if np.isfinite(floor_depth):
            cand &= wd < floor_depth - p.ladder_floor_margin_m  # mixed pixels where the wall meets the floor
    n_c = int(cand.sum())
    if n_c < p.ladder_min_points:
        return LadderFit(False, f"{n_c} points inside the wall (need {p.ladder_min_points})", n_points=n_c)
    ang = np.arctan2(rely[cand], relx[cand])
    w = ww[cand]
    # the densest side: a circular histogram smoothed over ±15°
    nh = 72
    hist = np.bincount((np.floor((ang + math.pi) / (2 * math.pi) * nh).astype(int)) % nh, weights=w, minlength=nh)
    smooth = sum(np.roll(hist, s) for s in range(-3, 4))
    j = int(np.argmax(smooth))
    b0 = -math.pi + (j + 0.5) * 2 * math.pi / nh
    d_c = dist[cand]
    # the side of the densest bearing, within 0.35 m along the wall (wider than any ladder)
    near = (np.cos(ang - b0) > 0) & (np.abs(d_c * np.sin(ang - b0)) < 0.35)
    share = float(w[near].sum() / w.sum())
    density_ratio = float(w[near].sum() / 0.7 / max(w[~near].sum() / max(2 * math.pi * float(np.median(d_c)) - 0.7, 0.1), 1e-9))
    frac = float(w[near].sum() / max(float(ww[fitted].sum()), 1e-9))
    if frac < p.ladder_min_fraction or density_ratio < p.ladder_min_density_ratio:
        return LadderFit(False, f"too few points inside the wall to be a ladder ({frac:.2%} of the wall's, density "
                                f"×{density_ratio:.0f} of the rest)", n_points=n_c)
    if share < p.ladder_min_share or w[near].sum() < p.ladder_min_points:
        return LadderFit(False, f"the points inside the wall are not on one side ({share:.0%} within 0.35 m of the densest bearing)",
                         n_points=n_c)
    ang, w = ang[near], w[near]
    d_l, r_l = dist[cand][near], rr[cand][near]
    b0 = math.atan2(float(np.average(np.sin(ang), weights=w)), float(np.average(np.cos(ang), weights=w)))
    tau = d_l * np.sin(ang - b0)  # along the wall (m)
    # the ladder is the contiguous run of dense tangential positions around the peak; the wall's own
    # scatter (calibration smear) spreads thinly beside it
    step = 0.005
    edges = np.arange(-0.6, 0.6 + step, step)
    dens = np.convolve(np.histogram(tau, bins=edges, weights=w)[0], np.ones(3) / 3, mode="same")
    j = int(np.argmax(dens))
    lim = p.ladder_edge_fraction * dens[j]
    lo_j, hi_j = j, j
    while lo_j > 0 and dens[lo_j - 1] >= lim:
        lo_j -= 1
    while hi_j < len(dens) - 1 and dens[hi_j + 1] >= lim:
        hi_j += 1
    t_lo, t_hi = edges[lo_j], edges[hi_j + 1]
    width = float(t_hi - t_lo)
    run = (tau >= t_lo) & (tau <= t_hi)
    if not run.any():
        return LadderFit(False, "no dense run of points along the wall", n_points=n_c)
    rho_face = float(np.average(d_l[run] * np.cos(ang[run] - b0), weights=w[run]))
    t_mid = 0.5 * (t_lo + t_hi)
    bearing = b0 + math.atan2(t_mid, max(rho_face, 1e-6))
    central = run & (np.abs(tau - t_mid) < 0.3 * max(width, p.voxel_m))
    if not central.any():
        central = run
    inset = _wmedian((r_l - d_l)[central], w[central], 0.5)
    near_idx = np.flatnonzero(near)
    near = np.zeros_like(near)
    near[near_idx[run]] = True
    # extent: the bins that hold ladder points
    k_l = row[cand][near]
    kk, cnt = np.unique(k_l, return_counts=True)
    held = kk[cnt >= p.ladder_min_bin_points]
    if len(held) == 0:
        held = kk
    k_lo = int(np.floor(np.nanmin(wd) / p.bin_m))
    bearing = math.atan2(math.sin(bearing), math.cos(bearing))
    return LadderFit(True, f"{share:.0%} of the inside points on its side (density ×{min(density_ratio, 999):.0f})",
                     bearing_rad=bearing, width_m=width, inset_m=float(inset),
                     top_depth_m=float((held.min() + k_lo) * p.bin_m), bottom_depth_m=float((held.max() + k_lo + 1) * p.bin_m),
                     n_points=int(near.sum()))


def _deformation(wp, ww, wd, row, k_lo, resid, inlier, bin_r, axis: AxisLine, ladder: LadderFit,
                 p: SurveyParams) -> DeformationMap:
    use = inlier & np.isfinite(bin_r[row])
    c_ax = axis.at(wd)
    rel = wp[:, :2] - c_ax
    dist = np.hypot(rel[:, 0], rel[:, 1])
    bearing = np.arctan2(rel[:, 1], rel[:, 0])
    if ladder:
        # the ladder's own points are not the wall
        off = np.abs(np.angle(np.exp(1j * (bearing - ladder.bearing_rad))))
        r_typ = float(np.nanmedian(bin_r))
        half = 0.5 * ladder.width_m / max(r_typ, 0.05) + 0.05
        use &= ~((off < half) & (resid < -0.5 * p.ladder_min_inset_m))
    R = _wmedian(dist[use], ww[use]) if use.any() else math.nan
    D = len(bin_r)
    depth_edges = (np.arange(D + 1) + k_lo) * p.bin_m
    A = p.map_bearing_bins
    bearing_edges = np.linspace(-math.pi, math.pi, A + 1)
    col = np.clip(np.floor((bearing + math.pi) / (2 * math.pi) * A).astype(np.int64), 0, A - 1)
    cyl = np.full((D, A), np.nan)
    prof = np.full((D, A), np.nan)
    if use.any():
        cell = row[use] * A + col[use]
        wsum = np.bincount(cell, weights=ww[use], minlength=D * A)
        s_c = np.bincount(cell, weights=ww[use] * (dist[use] - R), minlength=D * A)
        s_p = np.bincount(cell, weights=ww[use] * resid[use], minlength=D * A)
        seen = wsum > 0
        cyl.reshape(-1)[seen] = s_c[seen] / wsum[seen]
        prof.reshape(-1)[seen] = s_p[seen] / wsum[seen]
    return DeformationMap(depth_edges, bearing_edges, cyl, prof, float(R))
