"""A small analytic ray-caster of a vertical shaft, for tests, the benchmark and the Monte Carlo runs.

The scene is the thesis's (§4.4.1.2): a street plane at ``z = 0`` of ``map`` with a round opening, a
vertical shaft below it whose radius may change with depth (cone frustums between radius nodes), a
ladder slab against the wall and a flat floor at ``z = -depth_m``. A pinhole depth camera (OpenCV
optical frame, depth = optical z, as the ToF camera publishes it) is ray-cast against it.

This is a forward model, not the simulator: it exists so that the descent code can be tested and
benchmarked against known geometry. The simulator (``sim/``) has its own renderer.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from sewerdrone.geometry import camera_mount_transform, intrinsics_matrix
from sewerdrone import messages

__all__ = ["ShaftScene", "ladder_safe_zone_center", "render_depth", "safe_zone_radius", "wall_clearance", "tof_camera_info"]

#: Nominal ToF mount: 5 cm below the body centre, looking straight down.
TOF_MOUNT_XYZ_M = (0.0, 0.0, -0.05)


@dataclass(frozen=True)
class ShaftScene:
    """A shaft in ``map``: axis at ``axis_xy_m``, street at z = 0, floor at ``z = -depth_m``.

    Attributes
    ----------
    axis_xy_m : (2,) float
        Axis position in ``map`` (metres).
    radius_nodes : tuple of (z_m, radius_m)
        The wall's radius profile, z from 0 (street) down to ``-depth_m``; linear between nodes.
        One node means a constant radius.
    depth_m : float
        Floor depth below the street (positive).
    ladder_bearing_rad : float or None
        Direction of the ladder from the axis in ``map`` (counter-clockwise from +x); None = no ladder.
    ladder_width_m, ladder_protrusion_m : float
        Tangential width of the ladder slab and how far it reaches in from the narrowest wall.
    """

    axis_xy_m: tuple[float, float] = (0.0, 0.0)
    radius_nodes: tuple[tuple[float, float], ...] = ((0.0, 0.3),)
    depth_m: float = 6.0
    ladder_bearing_rad: float | None = None
    ladder_width_m: float = 0.14
    ladder_protrusion_m: float = 0.1
    street: bool = True
    _nodes: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        nodes = np.asarray(self.radius_nodes, dtype=float).reshape(-1, 2)
        if len(nodes) == 0 or np.any(nodes[:, 1] <= 0):
            raise ValueError("radius_nodes must hold at least one (z_m, radius_m) with radius_m > 0")
        if self.depth_m <= 0:
            raise ValueError(f"depth_m must be positive, got {self.depth_m}")
        nodes = nodes[np.argsort(-nodes[:, 0])]  # from the street downwards
        if len(nodes) == 1:
            nodes = np.array([[0.0, nodes[0, 1]], [-self.depth_m, nodes[0, 1]]])
        else:
            if nodes[0, 0] < 0.0:
                nodes = np.vstack(([0.0, nodes[0, 1]], nodes))
            if nodes[-1, 0] > -self.depth_m:
                nodes = np.vstack((nodes, [-self.depth_m, nodes[-1, 1]]))
        object.__setattr__(self, "_nodes", nodes)

    def radius_at(self, z_m: float | np.ndarray) -> np.ndarray:
        """Wall radius (m) at height ``z_m`` of ``map`` (clamped to the profile's ends)."""
        n = self._nodes
        return np.interp(-np.asarray(z_m, dtype=float), -n[:, 0], n[:, 1])

    @property
    def min_radius_m(self) -> float:
        return float(self._nodes[:, 1].min())

    @property
    def top_radius_m(self) -> float:
        return float(self._nodes[0, 1])


def ladder_safe_zone_center(scene: ShaftScene, z_m: float | None = None) -> np.ndarray:
    """Centre (x, y) of the shaft's cross-section at height ``z_m`` (default: the narrowest) that is
    farthest from the wall and the ladder: the axis of the thesis's safe zone. Returns (2,) metres."""
    zs = scene._nodes[:, 0]
    if z_m is None:
        z_m = float(zs[int(np.argmin(scene._nodes[:, 1]))])
    c, _ = _safe_zone(scene, round(float(z_m), 3))
    return np.array(c)


def wall_clearance(scene: ShaftScene, xy_m, z_m: float) -> float:
    """Horizontal distance (m) from a point inside the shaft at height ``z_m`` to the nearest wall or
    ladder surface (negative when inside either). Above the street (z > 0) it is +inf."""
    if z_m > 0:
        return math.inf
    a = np.asarray(scene.axis_xy_m, dtype=float)
    rel = np.asarray(xy_m, dtype=float)[:2] - a
    d_wall = float(scene.radius_at(z_m)) - float(np.hypot(*rel))
    if scene.ladder_bearing_rad is None:
        return d_wall
    b = scene.ladder_bearing_rad
    sr = rel[0] * math.cos(b) + rel[1] * math.sin(b)
    st = -rel[0] * math.sin(b) + rel[1] * math.cos(b)
    r0 = scene.min_radius_m - scene.ladder_protrusion_m
    hw = scene.ladder_width_m / 2
    # distance to the slab [r0, ∞) × [−hw, hw] in (radial, tangential)
    dr = max(r0 - sr, 0.0)
    dt = max(abs(st) - hw, 0.0)
    if dr == 0.0 and dt == 0.0:
        d_lad = -min(sr - r0, hw - abs(st))
    else:
        d_lad = math.hypot(dr, dt)
    return min(d_wall, d_lad)


def safe_zone_radius(scene: ShaftScene, z_m: float | None = None) -> float:
    """Radius (m) of the largest disc free of wall and ladder at ``z_m`` (see ladder_safe_zone_center)."""
    zs = scene._nodes[:, 0]
    if z_m is None:
        z_m = float(zs[int(np.argmin(scene._nodes[:, 1]))])
    return _safe_zone(scene, round(float(z_m), 3))[1]


@functools.lru_cache(maxsize=256)
def _safe_zone(scene: ShaftScene, z_m: float) -> tuple[tuple[float, float], float]:
    import cv2

    r = float(scene.radius_at(z_m))
    step = 0.002
    n = int(math.ceil(2 * (r + 0.01) / step)) + 1
    g = (np.arange(n) - (n - 1) / 2) * step
    X, Y = np.meshgrid(g, g)
    free = np.hypot(X, Y) < r
    if scene.ladder_bearing_rad is not None:
        b = scene.ladder_bearing_rad
        sr = X * math.cos(b) + Y * math.sin(b)
        st = -X * math.sin(b) + Y * math.cos(b)
        free &= ~((sr >= scene.min_radius_m - scene.ladder_protrusion_m) & (np.abs(st) <= scene.ladder_width_m / 2))
    dt = cv2.distanceTransform(free.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    i = int(np.argmax(dt))
    iy, ix = divmod(i, n)
    a = scene.axis_xy_m
    return (float(a[0] + g[ix]), float(a[1] + g[iy])), float(dt.flat[i] * step)


def tof_camera_info(
    *,
    width: int = 224,
    height: int = 172,
    fx: float = 190.0,
    fy: float = 190.0,
    mount_xyz_m: tuple[float, float, float] = TOF_MOUNT_XYZ_M,
    stamp_ns: int = 0,
) -> messages.CameraInfo:
    """A CameraInfo of the downward ToF camera (pinhole, 0.5–4 m)."""
    K = intrinsics_matrix(fx, fy, (width - 1) / 2.0, (height - 1) / 2.0)
    T = camera_mount_transform(mount_xyz_m, math.pi / 2)
    return messages.CameraInfo(
        header=messages.Header(stamp_ns=stamp_ns, frame_id="tof_optical"),
        camera="tof",
        width=width,
        height=height,
        K=tuple(float(v) for v in K.ravel()),
        D=(),
        distortion_model=messages.DistortionModel.NONE,
        T_base_optical=tuple(float(v) for v in T.ravel()),
        rate_hz=15.0,
        depth_min_m=0.5,
        depth_max_m=4.0,
    )


def _section_hits(o: np.ndarray, d: np.ndarray, a: np.ndarray, z0, r0, z1, r1, t_min) -> np.ndarray:
    """Smallest t > t_min where rays o + t d meet the cone frustum between (z0, r0) and (z1, r1)."""
    k = (r1 - r0) / (z1 - z0) if z1 != z0 else 0.0
    qx, qy = o[0] - a[0], o[1] - a[1]
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    rc = r0 + k * (o[2] - z0)  # radius at the ray origin's height
    A = dx * dx + dy * dy - k * k * dz * dz
    B = 2.0 * (qx * dx + qy * dy) - 2.0 * k * dz * rc
    C = qx * qx + qy * qy - rc * rc
    with np.errstate(invalid="ignore", divide="ignore"):
        disc = B * B - 4 * A * C
        sq = np.sqrt(np.where(disc >= 0, disc, np.nan))
        roots = np.stack(((-B - sq) / (2 * A), (-B + sq) / (2 * A)))
    zlo, zhi = min(z0, z1), max(z0, z1)
    z_at = o[2] + roots * dz
    r_at = r0 + k * (z_at - z0)
    ok = (roots > t_min) & (z_at >= zlo - 1e-9) & (z_at <= zhi + 1e-9) & (r_at > 0)
    roots = np.where(ok, roots, np.inf)
    return roots.min(axis=0)


def _ladder_hits(o: np.ndarray, d: np.ndarray, scene: ShaftScene, t_min) -> np.ndarray:
    """Ray-box (slab) intersection with the ladder, in a frame with axes radial, tangential, z."""
    n = len(d)
    if scene.ladder_bearing_rad is None:
        return np.full(n, np.inf)
    b = scene.ladder_bearing_rad
    er = np.array([math.cos(b), math.sin(b)])
    et = np.array([-math.sin(b), math.cos(b)])
    a = np.asarray(scene.axis_xy_m, dtype=float)
    rel = o[:2] - a
    lo = np.array([scene.min_radius_m - scene.ladder_protrusion_m, -scene.ladder_width_m / 2, -scene.depth_m])
    hi = np.array([max(scene.radius_at(z) for z in scene._nodes[:, 0]) + 0.05, scene.ladder_width_m / 2, 0.0])
    ol = np.array([rel @ er, rel @ et, o[2]])
    dl = (d[:, :2] @ er, d[:, :2] @ et, d[:, 2])
    tnear = np.full(n, -np.inf)
    tfar = np.full(n, np.inf)
    for k in range(3):  # slab by slab (Kay–Kajiya)
        dk = dl[k]
        par = np.abs(dk) < 1e-12
        with np.errstate(invalid="ignore", divide="ignore"):
            inv = 1.0 / np.where(par, 1.0, dk)
        t1 = (lo[k] - ol[k]) * inv
        t2 = (hi[k] - ol[k]) * inv
        tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
        if par.any():
            inside_k = lo[k] <= ol[k] <= hi[k]
            tmin = np.where(par, -np.inf if inside_k else np.inf, tmin)
            tmax = np.where(par, np.inf if inside_k else -np.inf, tmax)
        np.maximum(tnear, tmin, out=tnear)
        np.minimum(tfar, tmax, out=tfar)
    inside0 = bool(np.all((ol >= lo) & (ol <= hi)))
    hit = (tfar >= tnear) & (tfar > t_min)
    t = np.where(inside0, t_min, np.maximum(tnear, t_min))
    return np.where(hit, t, np.inf)


def render_depth(
    scene: ShaftScene,
    camera_info: messages.CameraInfo,
    T_map_optical: np.ndarray,
    *,
    noise_m: float = 0.0,
    noise_per_m: float = 0.0,
    dropout: float = 0.0,
    rng: np.random.Generator | None = None,
    clip: bool = True,
) -> np.ndarray:
    """Ray-cast a depth image (H, W) float32 in metres (optical z); NaN where invalid.

    Parameters
    ----------
    scene : ShaftScene
    camera_info : CameraInfo
        Pinhole camera; ``depth_min_m``/``depth_max_m`` give the valid range when ``clip``.
    T_map_optical : (4, 4) float
        Camera pose in ``map``.
    noise_m, noise_per_m : float
        Gaussian depth noise σ = ``noise_m + noise_per_m · depth``.
    dropout : float
        Fraction of pixels made invalid at random.
    rng : numpy Generator, optional
        Source of noise (seeded by the caller).
    clip : bool
        Make depths outside the camera's valid range NaN.
    """
    T = np.asarray(T_map_optical, dtype=float)
    K = camera_info.K_matrix()
    h, w = camera_info.height, camera_info.width
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays_opt = np.column_stack((((u - K[0, 2]) / K[0, 0]).ravel(), ((v - K[1, 2]) / K[1, 1]).ravel(), np.ones(h * w)))
    d = rays_opt @ T[:3, :3].T  # optical z = 1, so the ray parameter t is the depth
    o = T[:3, 3]
    a = np.asarray(scene.axis_xy_m, dtype=float)
    n = len(d)
    t_best = np.full(n, np.inf)
    t_start = np.zeros(n)
    dz = d[:, 2]
    if o[2] > 0:
        with np.errstate(invalid="ignore", divide="ignore"):
            t0 = np.where(dz < 0, -o[2] / dz, np.inf)
        hit_xy = o[:2] + t0[:, None] * d[:, :2]
        r_hit = np.hypot(hit_xy[:, 0] - a[0], hit_xy[:, 1] - a[1])
        street = np.isfinite(t0) & (r_hit >= scene.top_radius_m)
        if scene.street:
            t_best = np.where(street, t0, t_best)
        t_start = np.where(np.isfinite(t0), t0, np.inf)
        into_shaft = ~street
    else:
        into_shaft = np.ones(n, dtype=bool)
    nodes = scene._nodes
    t_wall = np.full(n, np.inf)
    for (z0, r0), (z1, r1) in zip(nodes[:-1], nodes[1:]):
        t_wall = np.minimum(t_wall, _section_hits(o, d, a, z0, r0, z1, r1, t_start - 1e-9))
    with np.errstate(invalid="ignore", divide="ignore"):
        t_floor = np.where(dz < 0, (-scene.depth_m - o[2]) / dz, np.inf)
    t_lad = _ladder_hits(o, d, scene, t_start - 1e-9)
    t_in = np.minimum(np.minimum(t_wall, t_floor), t_lad)
    t_best = np.where(into_shaft, t_in, t_best)
    depth = t_best.reshape(h, w)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan)
    if rng is None and (noise_m > 0 or noise_per_m > 0 or dropout > 0):
        rng = np.random.default_rng(0)
    if noise_m > 0 or noise_per_m > 0:
        depth = depth + rng.normal(0.0, 1.0, depth.shape) * (noise_m + noise_per_m * np.nan_to_num(depth))
    if dropout > 0:
        depth = np.where(rng.random(depth.shape) < dropout, np.nan, depth)
    if clip:
        lo = camera_info.depth_min_m or 0.0
        hi = camera_info.depth_max_m or np.inf
        depth = np.where((depth >= lo) & (depth <= hi), depth, np.nan)
    return depth.astype(np.float32)
