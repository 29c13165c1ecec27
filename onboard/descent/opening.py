"""The shaft's axis seen from above the street: the opening's edge in one ToF frame.

Over the manhole (the mission's APPROACH and ALIGN, the top of the descent) the drone is above the
street and :func:`onboard.descent.shaft.estimate_shaft` rarely fits: from 2 m up the ToF camera (valid
to 4 m) sees the wall through the opening in a ring a few pixels wide, at grazing incidence, where the
normal test keeps a handful of points while the vertical faces of things on the street (a planter, a
cover's edge) pass it. What the camera does see well is the street and the hole in it. This estimator
uses that:

1. Every valid pixel's height in ``map`` (its ray times its depth).
2. The street: the most populated height (a window of three ``street_bin_m`` bins) holding at least
   ``min_street_fraction`` of the valid pixels, at least ``min_height_m`` below the camera. Inside the
   shaft there is none (the floor is small and beyond the range), and the estimator says so.
3. The opening: the connected pixels off the street (invalid, or more than ``street_tolerance_m``
   below it; an opening of 3×3 px first, so single dropouts are not holes), the component whose
   footprint on the street lies nearest the drone.
4. Its edge: the opening's pixels beside the street and the street's beside the opening, away from
   the image border, where their depths put them: on the street at the rim or on the wall just below
   it, at the rim's radius either way (the wall is vertical). Rays without a return are put where they
   cross the street plane only when too few edge pixels have a depth (that point lies inside the rim,
   the more so on the far side).
5. A circle through those points by RANSAC and a Huber refinement (the shaft fit's
   :func:`~onboard.descent.shaft._fit_circle`), checked for radius, distance from the drone, the share of
   points on it and how much of the circle they cover. A ladder's top, the rungs seen through the
   opening, flying pixels at the rim are outliers to it.

The result is a :class:`~onboard.descent.shaft.ShaftFit` whose reason starts with ``opening:``; the
mission's goal correction and the shaft filter read it like any other sighting of the axis. A camera
whose orientation is off by an angle a (its mount, its principal point, the attitude estimate) sees the
edge moved by the height times tan(a); the mission measures that from sightings at two heights (see
:func:`onboard.mission.flight._tilt_free_axis`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import cv2
import numpy as np

from onboard.descent.planner import _check_inputs
from onboard.descent.shaft import ShaftFit, ShaftParams, _coverage, _fit_circle, _fresh_rng, _grid_rays, _nan2

__all__ = ["OpeningParams", "estimate_opening"]


@dataclass(frozen=True)
class OpeningParams:
    """Tunables of :func:`estimate_opening` (m, pixels, fractions; see the module docstring). The
    circle's RANSAC draws, radius range and largest offset come from
    :class:`~onboard.descent.shaft.ShaftParams`; its inlier band and Huber threshold are these."""

    min_height_m: float = 0.4
    min_street_fraction: float = 0.25
    street_bin_m: float = 0.02
    street_tolerance_m: float = 0.05
    min_street_pixels: int = 2000
    min_opening_pixels: int = 100
    min_edge_points: int = 60
    inlier_m: float = 0.02
    huber_m: float = 0.01
    min_inlier_fraction: float = 0.6
    min_coverage: float = 0.7

    def __post_init__(self) -> None:
        for name in ("street_bin_m", "street_tolerance_m", "inlier_m", "huber_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("min_street_fraction", "min_inlier_fraction", "min_coverage"):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in (0, 1], got {getattr(self, name)}")
        if self.min_height_m < 0 or min(self.min_street_pixels, self.min_opening_pixels, self.min_edge_points) < 3:
            raise ValueError("min_height_m must be ≥ 0 and the pixel counts ≥ 3")


def _street_z(z: np.ndarray, p: OpeningParams) -> tuple[float | None, str]:
    """The street's height: the densest 3-bin window of heights, refined to its points' median."""
    lo = float(z.min())
    idx = ((z - lo) / p.street_bin_m).astype(np.int64)
    counts = np.bincount(idx)
    win = counts.copy()
    win[1:] += counts[:-1]
    win[:-1] += counts[1:]
    k = int(np.argmax(win))
    share = float(win[k]) / len(z)
    if share < p.min_street_fraction:
        return None, f"no street plane in view (densest height holds {share:.0%} of the points, need {p.min_street_fraction:.0%})"
    near = np.abs(idx - k) <= 1
    return float(np.median(z[near])), ""


def estimate_opening(
    depth_m: np.ndarray,
    camera_info,
    T_map_optical: np.ndarray,
    *,
    params: OpeningParams = OpeningParams(),
    shaft_params: ShaftParams = ShaftParams(),
    stamp_ns: int = 0,
) -> ShaftFit:
    """The shaft's axis from the opening's edge in the street, the camera above the street (see the
    module docstring). Falsy with a reason when the frame shows no street below the camera, no opening
    near the drone, or no plausible circle. ValueError when an argument breaks the contract."""
    t0 = time.perf_counter()
    depth, K, T, T_map_base = _check_inputs(depth_m, camera_info, T_map_optical)
    drone_xy = T_map_base[:2, 3].copy()
    cam_z = float(T[2, 3])

    def fail(reason: str, n: int = 0) -> ShaftFit:
        return ShaftFit(False, f"opening: {reason}", _nan2(), _nan2(), math.nan, 0.0, drone_xy, n_points=n,
                        stamp_ns=int(stamp_ns), processing_ms=(time.perf_counter() - t0) * 1e3)

    h, w = depth.shape
    x, y = _grid_rays(h, w, 1, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    dmin = camera_info.depth_min_m if camera_info.depth_min_m > 0 else 0.0
    dmax = camera_info.depth_max_m if camera_info.depth_max_m > 0 else np.inf
    d = depth.astype(np.float64)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d >= dmin) & (d <= dmax)
    R = T[:3, :3]
    # map z of every valid pixel (the rays' vertical component times the depth)
    ray_z = R[2, 0] * x + R[2, 1] * y + R[2, 2]  # (optical ray (x, y, 1)) · map z
    z = np.where(valid, cam_z + ray_z * np.where(valid, d, 0.0), np.nan)
    zv = z[valid]
    if len(zv) < params.min_street_pixels:
        return fail(f"{len(zv)} valid depth pixels (need {params.min_street_pixels})")
    street, why = _street_z(zv, params)
    if street is None:
        return fail(why, len(zv))
    height = cam_z - street
    if height < params.min_height_m:
        return fail(f"the camera is {height:.2f} m above the plane it sees (need {params.min_height_m} m)", len(zv))
    on_street = valid & (np.abs(z - street) <= params.street_tolerance_m)
    # the opening: connected pixels off the street (invalid or below it), their footprint on the street
    # plane, the component nearest the drone
    off = (~on_street).astype(np.uint8)
    off = cv2.morphologyEx(off, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))  # single-pixel dropouts are not openings
    n_cc, labels, stats, _ = cv2.connectedComponentsWithStats(off, connectivity=4)
    # each pixel's ray on the street plane (m, map x-y); rays that do not reach it are NaN
    with np.errstate(invalid="ignore", divide="ignore"):
        t_plane = np.where(ray_z < -1e-3, (street - cam_z) / ray_z, np.nan)
    ray_x = R[0, 0] * x + R[0, 1] * y + R[0, 2]
    ray_y = R[1, 0] * x + R[1, 1] * y + R[1, 2]
    gx = T[0, 3] + ray_x * t_plane
    gy = T[1, 3] + ray_y * t_plane
    best = None
    for k in range(1, n_cc):
        if stats[k, cv2.CC_STAT_AREA] < params.min_opening_pixels:
            continue
        m = labels == k
        cx, cy = float(np.nanmean(gx[m])), float(np.nanmean(gy[m]))
        dist = math.hypot(cx - drone_xy[0], cy - drone_xy[1])
        if dist <= shaft_params.max_offset_m + shaft_params.radius_range_m[1] and (best is None or dist < best[0]):
            best = (dist, k)
    if best is None:
        return fail("no opening in the street near the drone", len(zv))
    hole = labels == best[1]
    # the edge: the opening's pixels beside the street and the street's beside the opening (4-neighbours),
    # away from the image border (there the opening runs out of view, not into the street)
    inner = np.zeros_like(hole)
    outer = np.zeros_like(hole)
    for a, b in ((np.s_[1:, :], np.s_[:-1, :]), (np.s_[:-1, :], np.s_[1:, :]), (np.s_[:, 1:], np.s_[:, :-1]), (np.s_[:, :-1], np.s_[:, 1:])):
        inner[a] |= hole[a] & on_street[b]
        outer[a] |= on_street[a] & hole[b]
    edge = inner | outer
    edge[0, :] = edge[-1, :] = edge[:, 0] = edge[:, -1] = False
    # a pixel of the edge with a depth is where it is: on the street at the rim, or on the wall just
    # below it (whose radius is the rim's: the wall is vertical). A ray with no return is put where it
    # crosses the street, which is inside the rim by the depth the wall drops before the tolerance
    # (more on the far side than under the drone): used only when too few pixels have a depth.
    seen = edge & valid
    if int(seen.sum()) >= params.min_edge_points:
        dd = d[seen]
        xy = np.column_stack((T[0, 3] + ray_x[seen] * dd, T[1, 3] + ray_y[seen] * dd))
    else:
        xy = np.column_stack((gx[edge], gy[edge]))
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    if len(xy) < params.min_edge_points:
        return fail(f"{len(xy)} points on the opening's edge (need {params.min_edge_points})", len(zv))
    rng = _fresh_rng(shaft_params.seed)
    lo, hi = shaft_params.radius_range_m
    fit_p = replace(shaft_params, inlier_m=params.inlier_m, huber_m=params.huber_m)
    c, r, inl, why = _fit_circle(xy, drone_xy, fit_p, rng)
    if c is None:
        return fail(why, len(xy))
    frac = float(np.mean(inl))
    cov = _coverage(xy[inl], c)
    dist = float(np.hypot(*(c - drone_xy)))
    if not (lo <= r <= hi):
        return fail(f"the edge's circle has radius {r:.3f} m, outside {lo}–{hi} m", len(xy))
    if dist > shaft_params.max_offset_m:
        return fail(f"the opening's centre is {dist:.2f} m from the drone (limit {shaft_params.max_offset_m} m)", len(xy))
    if frac < params.min_inlier_fraction:
        return fail(f"only {frac:.0%} of the edge on its circle (need {params.min_inlier_fraction:.0%})", len(xy))
    if cov < params.min_coverage:
        return fail(f"edge seen over {cov:.0%} of the circle (need {params.min_coverage:.0%})", len(xy))
    return ShaftFit(
        ok=True,
        reason=f"opening: its edge in the street ({int(inl.sum())} points, radius {r:.3f} m, {height:.2f} m below)",
        axis_xy_m=c,
        offset_m=c - drone_xy,
        radius_m=float(r),
        inlier_fraction=frac,
        drone_xy_m=drone_xy,
        n_points=len(xy),
        stamp_ns=int(stamp_ns),
        processing_ms=(time.perf_counter() - t0) * 1e3,
    )
