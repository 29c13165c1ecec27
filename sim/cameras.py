"""The simulated cameras: camera infos and renderers of the world by geometry.

Tracking camera (OV7251 stand-in): 640×480 mono8, equidistant fisheye, mounted at the front and
tilted 45° down; ToF camera 224×172 pinhole looking down. Both descriptions (intrinsics,
distortion, mount) are the core's (:mod:`sewerdrone.cameras`), imported here.

:class:`TrackingRenderer` samples the street's orthographic texture (:mod:`sim.textures`) through
the ground-plane homography: every fisheye pixel has a
fixed pinhole-normalised ray ``(x, y, 1)`` (computed once from the calibration); per frame the
3×3 homography ``H = A_texture · M_ground(t) · R`` maps it to texture coordinates (three
``cv2.addWeighted`` and two ``cv2.divide`` passes over planar float32 arrays, only over the rows
that see ground) and ``cv2.remap`` samples the texture bilinearly. Pixels whose ray points at or
above the horizon get the sky's grey. Pixels that look into an open shaft (found inside the box
around the projection of each opening) are ray-cast against its wall, ladder and water
(:func:`sim.world._cast_shaft_xyz`) and shaded darker with depth. Then optional motion blur,
exposure and sensor noise (crops of a seeded bank of noise frames).

ToF camera (PMD stand-in): 224×172 pinhole pointing straight down; :class:`TofRenderer`
ray-casts every pixel (precomputed unit rays × the frame's rotation) and returns depth as
optical z in metres, NaN where invalid: outside 0.5–4 m, no return, or a dropped flying pixel.
Noise σ = 1 cm + 0.5 % of the depth; at depth edges some pixels become flying pixels (a mix of
the two sides) and others are dropped as a real sensor's confidence filter would; whole frames
drop out with ``dropout_prob``.

Native kernels: when ``sim._render_c`` is built (``sim/native/render.c``, loaded by
:mod:`sewerdrone.native`), both renderers run their per-pixel work in C: the tracking camera's
street in one fused pass per row (texture coordinates through the homography, the sky, the
opening labels, then bilinear taps with cv2.remap's fixed-point arithmetic from the texture stored
as vertical pairs on huge pages, one load per pixel, and the sensor noise at exposure 1), the
shafts' ray casting (four rays at a time with AVX2) and shading, and the ToF camera's ray casting
with its depth noise, depth edges and valid range. The random draws
(noise bank offsets, water drops, flying pixels, dropouts) stay in NumPy in the same order, so the
native and the NumPy/OpenCV fallback (``SEWERDRONE_NO_NATIVE=1``, or no compiler) render the same
images (tests/sim/test_render_native.py); ``native_renderers()`` says which one runs.

Frames: ``T_map_optical`` (4, 4) is the optical frame's pose in ``map`` (OpenCV optical: x right,
y down, z forward).
"""

from __future__ import annotations

import logging
import math
from functools import lru_cache

import numpy as np

from sewerdrone.cameras import (  # the camera descriptions live in the core; re-exported here
    TOF_FOCAL_PX,
    TOF_MOUNT_XYZ_M,
    TOF_SIZE_WH,
    TRACKING_CALIBRATION,
    load_fisheye_calibration,
    tof_camera_info,
    tracking_camera_info,
)
from sewerdrone.geometry import pixel_rays
from sewerdrone.messages import CameraInfo
from sim.textures import HOLE_GRAY
from sim.world import RayHits, Surface, World, _cast_shaft_xyz

__all__ = [
    "TRACKING_CALIBRATION",
    "native_renderers",
    "TofRenderer",
    "TrackingRenderer",
    "load_fisheye_calibration",
    "tof_camera_info",
    "tracking_camera_info",
]

_log = logging.getLogger(__name__)

SKY_GRAY = 232


def _check_pose(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_map_optical must be a finite (4, 4) transform, got shape {T.shape}")
    return T


def _all_pixels(width: int, height: int) -> np.ndarray:
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    return np.column_stack((u.ravel(), v.ravel()))


@lru_cache(maxsize=8)
def _cell_rays_cached(width: int, height: int, cell: int, K_bytes: bytes, D_bytes: bytes | None) -> np.ndarray:
    K = np.frombuffer(K_bytes, dtype=np.float64).reshape(3, 3)
    D = None if D_bytes is None else np.frombuffer(D_bytes, dtype=np.float64)
    pts = _all_pixels(width // cell, height // cell)
    if cell > 1:
        pts = pts * cell + (cell - 1) / 2
    rays = pixel_rays(pts, K, D)
    rays.setflags(write=False)  # shared by every renderer of these intrinsics
    return rays


def _cell_rays(width: int, height: int, K: np.ndarray, D: np.ndarray | None, cell: int = 1) -> np.ndarray:
    """``pixel_rays`` (N, 3) through the centres of the ``cell`` × ``cell`` cells of a ``width`` × ``height``
    image (cell 1: every pixel), read-only: computed once per process for each camera's intrinsics (every
    mission of an evaluation renders through the same true camera infos)."""
    Kb = np.ascontiguousarray(K, dtype=np.float64).tobytes()
    Db = None if D is None else np.ascontiguousarray(D, dtype=np.float64).reshape(-1).tobytes()
    return _cell_rays_cached(int(width), int(height), int(cell), Kb, Db)


def _shade_shaft(hits, dz_map: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Grey values (N,) float32 of shaft-interior hits: lit from above, darker with depth."""
    with np.errstate(invalid="ignore", over="ignore"):
        depth = np.minimum(hits.range_m * dz_map, 1e3)
        depth = np.maximum(-(float(origin[2]) + depth), 0.0, dtype=np.float32)
    fall = np.exp(depth * np.float32(-1.0 / 0.8))
    surf = hits.surface
    out = np.full(len(depth), 6.0, dtype=np.float32)
    wall = surf == Surface.WALL
    # Concrete rings every 0.5 m leave darker joints.
    with np.errstate(invalid="ignore"):
        twice = depth * 2.0
        joint = (twice - np.floor(twice)) < 0.04
    shade = 6.0 + 95.0 * fall
    shade[joint] *= 0.7
    np.copyto(out, shade, where=wall)
    lad = surf == Surface.LADDER
    np.copyto(out, 8.0 + 150.0 * fall, where=lad)
    floor = surf == Surface.FLOOR
    np.copyto(out, 4.0 + 25.0 * fall, where=floor)
    out[surf == Surface.GROUND] = 90.0
    out[surf == Surface.NONE] = SKY_GRAY
    return out


# ---------------------------------------------------------------------------------------------
# Native kernels (sim/native/render.c), with the NumPy/OpenCV code below as the fallback
# ---------------------------------------------------------------------------------------------

_SH_STRIDE = 16  # doubles per shaft in the kernels' shaft table (render.c: SD_SH)
_MAX_SHAFTS = 64  # render.c: MAX_SHAFTS
_MAX_WIDTH = 4096  # render.c: the per-row buffers of sd_track_ground
_RENDER_ABI = 2  # render.c: sd_render_abi (2: the texture as vertical pairs, the noise in sd_track_ground)
_HUGE_PAGE = 2 << 20


def _page_aligned(shape: tuple[int, ...], dtype) -> np.ndarray:
    """A C-contiguous array on whole 2 MiB pages, with transparent huge pages asked for (Linux
    madvise; ignored where unavailable): the texture's taps and the per-pixel tables then miss the
    TLB far less (a 4 KiB page holds fewer than two texture rows)."""
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape)) * dtype.itemsize
    span = -(-max(nbytes, 1) // _HUGE_PAGE) * _HUGE_PAGE
    raw = np.empty(span + _HUGE_PAGE, dtype=np.uint8)
    start = (-raw.ctypes.data) % _HUGE_PAGE
    _advise_huge_pages(raw.ctypes.data + start, span)
    return raw[start : start + nbytes].view(dtype).reshape(shape)


@lru_cache(maxsize=1)
def _madvise():
    import ctypes
    import sys

    if not sys.platform.startswith("linux"):
        return None
    try:
        fn = ctypes.CDLL(None, use_errno=True).madvise
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    fn.restype = ctypes.c_int
    return fn


def _advise_huge_pages(addr: int, nbytes: int) -> None:
    """madvise(MADV_HUGEPAGE) on a 2 MiB-aligned range (a hint: nothing happens where unsupported)."""
    fn = _madvise()
    if fn is not None:
        fn(addr, nbytes, 14)  # MADV_HUGEPAGE


def _with_noise(values: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """``saturate(values + noise − 128)`` as uint8: cv2.addWeighted(values, 1, noise, 1, −128)."""
    v = values.astype(np.int16)
    v += noise
    v -= 128
    return np.clip(v, 0, 255).astype(np.uint8)


@lru_cache(maxsize=1)
def _native_lib():
    """The ctypes library of sim/native/render.c with its signatures, or None (fallback)."""
    import ctypes

    from sewerdrone import native

    lib = native.load("sim._render_c")
    if lib is None:
        return None
    P, I, D = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
    try:
        if lib.sd_shaft_stride() != _SH_STRIDE:
            _log.warning("sim._render_c has a different shaft table layout; using the fallback renderers")
            return None
        lib.sd_cast_shade.argtypes = [P, I, P, I, P, P, P, I, P, I, I, D, P]
        lib.sd_cast_shade.restype = I
        lib.sd_tof.argtypes = [P, I, P, I, P, P, P, I, D, D, P, P, P]
        lib.sd_tof.restype = I
        if lib.sd_render_abi() != _RENDER_ABI:
            _log.warning("sim._render_c is stale (kernel ABI %s, need %s); using the fallback renderers", lib.sd_render_abi(), _RENDER_ABI)
            return None
        lib.sd_track_ground.argtypes = [P, P, I, I, I, I, P, D, P, I, I, I, P, P, P, I, P, P, P, P, I]
        lib.sd_track_ground.restype = I
        lib.sd_tof_edges.argtypes = [P, I, I, I, ctypes.c_float, ctypes.c_float, P, P, P, I]
        lib.sd_tof_edges.restype = I
        lib.sd_depth_range.argtypes = [P, I, ctypes.c_float, ctypes.c_float]
        lib.sd_depth_range.restype = None
        lib.sd_shade_label.argtypes = [P, I, P, I, P, P, P, I, I, I, P, I, I, I, I, I, D, P, I, P]
        lib.sd_shade_label.restype = I
    except AttributeError as exc:  # an old build without these kernels
        _log.warning("sim._render_c lacks a kernel (%s); using the fallback renderers", exc)
        return None
    return lib


def native_renderers() -> bool:
    """Whether the renderers use the C kernels (False: the NumPy/OpenCV fallback)."""
    return _native_lib() is not None


def _need(name: str, a, dtype, shape: tuple[int, ...]) -> int:
    """The data pointer of ``a`` after checking it is a C-contiguous ``dtype`` array of ``shape``."""
    if not isinstance(a, np.ndarray) or a.dtype != dtype or a.shape != shape or not a.flags.c_contiguous:
        got = f"{a.dtype} {a.shape}" if isinstance(a, np.ndarray) else type(a).__name__
        raise ValueError(f"native renderer: {name} must be a C-contiguous {np.dtype(dtype)} array of shape {shape}, got {got}")
    return a.ctypes.data


class _NativeWorld:
    """A world's shafts packed for the C kernels: a (S, 16) float64 table and (K, 4) wall segments."""

    def __init__(self, world: World) -> None:
        shafts = world.shafts
        if len(shafts) > _MAX_SHAFTS:
            raise ValueError(f"native renderer: at most {_MAX_SHAFTS} shafts, got {len(shafts)}")
        rows, segs = [], []
        for s in shafts:
            seg = np.asarray(s.segments(), dtype=np.float64).reshape(-1, 4)
            lad = s.ladder
            ux, uy = (float(v) for v in lad.direction_xy) if lad is not None else (0.0, 0.0)
            rows.append([
                s.center_xy_m[0], s.center_xy_m[1], s.depth_m, s.water_depth_m, s.opening_radius_m, s.min_radius_m,
                s.max_radius_m, s.radius_at(float(s.depth_m) - float(s.water_depth_m)), 1.0 if lad is not None else 0.0,
                lad.depth_m if lad is not None else 0.0, lad.width_m / 2 if lad is not None else 0.0, ux, uy,
                float(sum(len(g) for g in segs)), float(len(seg)), 0.0,
            ])
            segs.append(seg)
        self.n = len(shafts)
        self.table = np.ascontiguousarray(np.array(rows, dtype=np.float64).reshape(self.n, _SH_STRIDE))
        self.segs = np.ascontiguousarray(np.concatenate(segs) if segs else np.zeros((0, 4)), dtype=np.float64)
        if not (np.all(np.isfinite(self.table)) and np.all(np.isfinite(self.segs))):
            raise ValueError("native renderer: the world's shafts have non-finite values")
        self._args = (self.table.ctypes.data, self.n, self.segs.ctypes.data, len(self.segs))  # the arrays live as long as self

    def args(self) -> tuple:
        return self._args


def _free_frame(pool: list, shape: tuple[int, int], dtype) -> np.ndarray | None:
    """A frame of ``pool`` that nobody else references any more (None: let the caller allocate).

    A frame a caller still holds (or a view of it) has more references than the pool's own, so it is
    never overwritten; reusing released frames spares the allocation and, with glibc's pinned mmap
    threshold (sewerdrone.memory), the page faults of a fresh frame-sized block every frame.
    """
    import sys

    for a in pool:
        if sys.getrefcount(a) == 3:  # the list's, the loop variable's and getrefcount's argument
            return a
    if len(pool) < 4:
        pool.append(np.empty(shape, dtype=dtype))
        return pool[-1]
    return None


def _pose_args(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``t`` (3,) and ``R`` (3, 3) as contiguous float64 (kept alive by the caller while C runs)."""
    o = np.ascontiguousarray(t, dtype=np.float64).reshape(3)
    Rm = np.ascontiguousarray(R, dtype=np.float64).reshape(3, 3)
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(Rm))):
        raise ValueError("native renderer: the pose must be finite")
    return o, Rm


def _native_cast_shade(nw: _NativeWorld, R: np.ndarray, t: np.ndarray, rays_3n: np.ndarray, idx: np.ndarray | None, only: int) -> np.ndarray:
    """Grey values (M,) uint8 of rays ``rays_3n[:, idx]`` (all if idx is None) cast into shaft
    ``only`` (or the world, −1) and shaded as :func:`_shade_shaft` does."""
    lib = _native_lib()
    nrays = rays_3n.shape[1] if isinstance(rays_3n, np.ndarray) and rays_3n.ndim == 2 else -1
    p_rays = _need("rays_3n", rays_3n, np.float32, (3, nrays))
    if idx is None:
        p_idx, n = None, nrays
    else:
        idx = np.ascontiguousarray(idx, dtype=np.int32)
        n = len(idx)
        if n and (int(idx.min()) < 0 or int(idx.max()) >= nrays):
            raise ValueError(f"native renderer: ray indices must lie in [0, {nrays})")
        p_idx = idx.ctypes.data
    if not -1 <= only < nw.n:
        raise ValueError(f"native renderer: shaft index {only} out of range")
    o, Rm = _pose_args(R, t)
    out = np.empty(n, dtype=np.uint8)
    if n == 0:
        return out
    rc = lib.sd_cast_shade(*nw.args(), o.ctypes.data, Rm.ctypes.data, p_rays, nrays, p_idx, n, int(only), float(SKY_GRAY), out.ctypes.data)
    if rc != 0:
        raise ValueError("native renderer: sd_cast_shade refused its arguments")
    return out


# ---------------------------------------------------------------------------------------------
# Tracking camera
# ---------------------------------------------------------------------------------------------


class OpeningBoxes:
    """Where the shafts' openings fall in a fisheye (or pinhole) image: the pixel box of each opening's
    edge circle, projected through the lens model tabulated θ → θd (the tracking renderer draws and
    ray-casts only inside these boxes).

    Parameters
    ----------
    world : World
    K : ndarray (3, 3)
        The camera matrix.
    width : int
        Image width (px).
    theta_max : float
        Widest angle off the axis a pixel sees (rad): openings beyond it are not projected.
    D : ndarray or None
        Equidistant fisheye coefficients k1..k4 (None: a pinhole).
    """

    RING_POINTS = 64  # samples of an opening's edge projected for its pixel box
    RING_MARGIN_PX = 3  # ... and the box's margin (the projected circle bulges between samples)

    def __init__(self, world: World, K: np.ndarray, width: int, theta_max: float, D: np.ndarray | None) -> None:
        self.K = K
        self.width = int(width)
        self.min_cot = 1.0 / math.tan(theta_max)
        self.theta_tab = np.linspace(0.0, theta_max, 2048)
        if D is not None:
            t2 = self.theta_tab**2
            k1, k2, k3, k4 = (float(v) for v in D)
            self.theta_d_tab = self.theta_tab * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
        else:
            self.theta_d_tab = np.tan(self.theta_tab)
        ang = np.linspace(0.0, 2.0 * math.pi, self.RING_POINTS, endpoint=False)
        ring = np.column_stack((np.cos(ang), np.sin(ang), np.zeros_like(ang)))
        self.rings_map = [ring * s.opening_radius_m + (s.center_xy_m[0], s.center_xy_m[1], 0.0) for s in world.shafts]
        # all the rings in one array: one projection per frame for every opening (boxes)
        self.rings_all = np.concatenate(self.rings_map) if world.shafts else np.zeros((0, 3))

    def box(self, i: int, R: np.ndarray, t: np.ndarray, r0: int, r1: int) -> tuple[int, int, int, int] | None:
        """Pixel box (r0, r1, c0, c1) holding the image of the opening of shaft ``i``; None if empty.

        The opening is a disc on the street; when all of it lies in front of the camera within the
        field of view its image is bounded by the projection of its edge circle (sampled densely,
        plus a margin). Otherwise the box is the whole ground band ``r0:r1``.
        """
        p = (self.rings_map[i] - t) @ R  # optical frame: R^T (p − t), row-wise
        px, py, pz = p[:, 0], p[:, 1], p[:, 2]
        rxy = np.hypot(px, py)
        if pz.min() > 0 and bool(np.all(pz > self.min_cot * rxy)):
            # the lens: image radius = f · θd(θ), θ = atan2(r_xy, z) (θd tabulated)
            scale = np.interp(np.arctan2(rxy, pz), self.theta_tab, self.theta_d_tab)
            scale /= np.maximum(rxy, 1e-12)
            u = px * scale
            v = py * scale
            fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
            m = self.RING_MARGIN_PX
            c0, c1 = int(math.floor(fx * u.min() + cx - m)), int(math.ceil(fx * u.max() + cx + m)) + 1
            rr0, rr1 = int(math.floor(fy * v.min() + cy - m)), int(math.ceil(fy * v.max() + cy + m)) + 1
            c0, c1 = max(0, c0), min(self.width, c1)
            rr0, rr1 = max(r0, rr0), min(r1, rr1)
        else:
            c0, c1, rr0, rr1 = 0, self.width, r0, r1
        if c1 <= c0 or rr1 <= rr0:
            return None
        return rr0, rr1, c0, c1

    def boxes(self, R: np.ndarray, t: np.ndarray, r0: int, r1: int) -> list:
        """:meth:`box` of every shaft, with the ring points of all of them projected at once
        (the same per-point arithmetic; one set of NumPy calls per frame instead of one per shaft)."""
        n = len(self.rings_map)
        if n == 0:
            return []
        k = self.RING_POINTS
        p = (self.rings_all - t) @ R
        px, py, pz = p[:, 0], p[:, 1], p[:, 2]
        rxy = np.hypot(px, py)
        front = (pz > 0) & (pz > self.min_cot * rxy)
        whole = front.reshape(n, k).all(axis=1)
        out: list = []
        if whole.any():
            scale = np.interp(np.arctan2(rxy, pz), self.theta_tab, self.theta_d_tab)
            scale /= np.maximum(rxy, 1e-12)
            uv = (p[:, :2] * scale[:, None]).reshape(n, k, 2)  # (px · scale, py · scale) per point
            (umin, vmin), (umax, vmax) = uv.min(axis=1).T, uv.max(axis=1).T
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        m = self.RING_MARGIN_PX
        for i, whole_i in enumerate(whole.tolist()):
            if whole_i:
                c0, c1 = int(math.floor(fx * umin[i] + cx - m)), int(math.ceil(fx * umax[i] + cx + m)) + 1
                rr0, rr1 = int(math.floor(fy * vmin[i] + cy - m)), int(math.ceil(fy * vmax[i] + cy + m)) + 1
                c0, c1 = max(0, c0), min(self.width, c1)
                rr0, rr1 = max(r0, rr0), min(r1, rr1)
            else:
                c0, c1, rr0, rr1 = 0, self.width, r0, r1
            out.append(None if c1 <= c0 or rr1 <= rr0 else (rr0, rr1, c0, c1))
        return out


class TrackingRenderer:
    """Renders the tracking camera's mono8 fisheye image of a world by geometry.

    Parameters
    ----------
    world : World
    camera_info : CameraInfo
        Usually :func:`tracking_camera_info`; any equidistant fisheye (or pinhole) info works
        whose pixels all look less than 90° off the axis.
    noise : bool
        Add sensor noise (σ ≈ 2.5 grey levels).
    seed : int
        Seed of the noise.
    """

    NOISE_SIGMA = 2.5
    HALF_RES_HOLE_PX = 3000  # holes larger than this are ray-cast at half resolution
    QUARTER_RES_HOLE_PX = 40000  # ... and larger than this at quarter resolution
    SMALL_HOLE_PX = 300  # holes smaller than this (far away) are not ray-cast: uniformly dark
    _LOWRES = 4  # below the street the whole image is ray-cast at 1/4 resolution
    _HORIZON_EPS = 1e-6  # rays whose map z is above −this see the sky

    def __init__(self, world: World, camera_info: CameraInfo, *, noise: bool = True, seed: int = 0) -> None:
        import cv2

        from sim.textures import build_ground_texture

        if not isinstance(world, World):
            raise ValueError(f"world must be a World, got {type(world).__name__}")
        self.world = world
        self.info = camera_info
        self.K = camera_info.K_matrix()
        self.D = camera_info.D_array()
        self.width, self.height = int(camera_info.width), int(camera_info.height)
        w, h = self.width, self.height
        rays = _cell_rays(w, h, self.K, self.D)
        if np.any(rays[:, 2] <= 1e-3):
            raise ValueError("camera_info: some pixels look 90° or more off the axis; the ground homography needs z > 0")
        self._rays_3n = np.ascontiguousarray(rays.T, dtype=np.float32)  # (3, N) unit, optical
        # Rays through the centres of 2×2 and 4×4 cells, for large holes.
        self._coarse_rays = {}
        for f in (2, 4):
            rays_f = _cell_rays(w, h, self.K, self.D, f)
            self._coarse_rays[f] = np.ascontiguousarray(rays_f.T, dtype=np.float32)
        xy = (rays[:, :2] / rays[:, 2:3]).astype(np.float32).reshape(h, w, 2)
        # pinhole-normalised ray coordinates (H, W), read by every frame: on huge pages
        xy_planes = _page_aligned((2, h, w), np.float32)
        xy_planes[0], xy_planes[1] = xy[..., 0], xy[..., 1]
        self._x, self._y = xy_planes[0], xy_planes[1]
        # Each row's range of x and y bounds the ray's map z per row (the horizon's rows).
        self._row_x = np.stack((self._x.min(axis=1), self._x.max(axis=1))).astype(float)
        self._row_y = np.stack((self._y.min(axis=1), self._y.max(axis=1))).astype(float)
        # Widest angle off the axis a pixel sees: openings beyond it are not projected; the openings'
        # pixel boxes through the lens model (θ → θd tabulated up to it)
        theta_max = float(np.arccos(np.clip(rays[:, 2].min(), -1.0, 1.0)))
        self._openings = OpeningBoxes(world, self.K, w, theta_max, self.D)
        # Per-frame buffers: the ray's map z and the texture coordinates of every pixel.
        self._den = np.empty((h, w), dtype=np.float32)
        self._mu = np.empty((h, w), dtype=np.float32)
        self._mv = np.empty((h, w), dtype=np.float32)
        self.texture = build_ground_texture(world)
        self._A = self.texture.map_to_texture()
        self._kernel3 = np.ones((3, 3), dtype=np.uint8)
        self.noise = bool(noise)
        self._rng = np.random.default_rng(seed)
        if self.noise:
            pad = 16
            bank = 128.0 + self.NOISE_SIGMA * self._rng.standard_normal((3, h + pad, w + pad))
            self._noise_bank = _page_aligned(bank.shape, np.uint8)
            np.copyto(self._noise_bank, np.clip(bank, 0, 255), casting="unsafe")
            self._pad = pad
        self._cv2 = cv2
        # The C kernels (sim/native/render.c) when built, else the NumPy/OpenCV code below.
        self._native = _NativeWorld(world) if native_renderers() and w <= _MAX_WIDTH else None
        if self._native is not None:
            self._label = np.zeros((h, w), dtype=np.uint8)
            # the frame is drawn here; render() returns a new array (noise, exposure or a copy), so
            # that a frame-sized block is not allocated (and, with glibc's pinned mmap threshold,
            # page-faulted in) twice per frame
            self._work = np.empty((h, w), dtype=np.uint8)
            self._out_pool: list[np.ndarray] = []
            g = self.texture.gray
            padded = np.full((g.shape[0] + 4, g.shape[1] + 4), int(self.texture.fill_gray), dtype=np.uint8)
            padded[2:-2, 2:-2] = g  # sd_track_ground's taps read the 2-texel border beyond it
            # vertical pairs (row r | row r + 1 << 8): a pixel's four taps are one 32-bit load
            self._tex_pairs = _page_aligned((padded.shape[0] - 1, padded.shape[1]), np.uint16)
            np.left_shift(padded[1:], 8, out=self._tex_pairs, dtype=np.uint16)
            self._tex_pairs |= padded[:-1]
            self._texgeo = np.array([self.texture.x_min_m, self.texture.y_max_m, self.texture.resolution_m], dtype=np.float64)
            th, tw = g.shape
            # the arrays every frame passes (never reallocated), checked once
            self._fixed_ptrs = (
                _need("x", self._x, np.float32, (h, w)), _need("y", self._y, np.float32, (h, w)),
                _need("texture pairs", self._tex_pairs, np.uint16, (th + 3, tw + 4)), _need("texgeo", self._texgeo, np.float64, (3,)),
                _need("label", self._label, np.uint8, (h, w)),
            )

    @property
    def native(self) -> bool:
        """Whether this renderer uses the C kernels (False: the NumPy/OpenCV fallback)."""
        return self._native is not None

    # -- per frame ------------------------------------------------------------------------------

    def render(self, T_map_optical: np.ndarray, *, exposure: float = 1.0, motion_blur_px: float = 0.0,
               out: np.ndarray | None = None) -> np.ndarray:
        """The mono8 image (H, W) uint8 seen from ``T_map_optical``.

        ``exposure`` scales brightness (1 = nominal); ``motion_blur_px`` is the length of a
        horizontal box blur (0 = none). ``out``: a writable C-contiguous (H, W) uint8 array the
        image is written into (e.g. a payload's pixels) and returned; by default a new array (or a
        released one of the renderer's pool).
        """
        cv2 = self._cv2
        T = _check_pose(T_map_optical)
        if out is not None and not (isinstance(out, np.ndarray) and out.dtype == np.uint8 and out.shape == (self.height, self.width)
                                    and out.flags.c_contiguous and out.flags.writeable):
            got = f"{out.dtype} {out.shape}" if isinstance(out, np.ndarray) else type(out).__name__
            raise ValueError(f"out must be a writable C-contiguous uint8 array of shape {(self.height, self.width)}, got {got}")
        if not (math.isfinite(exposure) and 0 < exposure <= 10):
            raise ValueError(f"exposure must be within (0, 10], got {exposure}")
        if not (math.isfinite(motion_blur_px) and 0 <= motion_blur_px <= 100):
            raise ValueError(f"motion_blur_px must be within [0, 100], got {motion_blur_px}")
        R, t = T[:3, :3], T[:3, 3]
        if self._native is not None and self.noise and exposure == 1.0 and motion_blur_px < 1.5 and t[2] > 1e-3:
            # sd_track_ground adds the noise as it draws (the same draws of the same bank, the same
            # saturate(v + noise − 128) as the addWeighted below), straight into the frame returned
            crop = self._noise_crop()
            if out is None:
                out = _free_frame(self._out_pool, (self.height, self.width), np.uint8)
            if out is None:
                out = np.empty((self.height, self.width), dtype=np.uint8)
            return self._render_above(R, t, noise=crop, dst=out)
        if t[2] > 1e-3:
            img = self._render_above(R, t)
        else:
            img = self._render_below(R, t)
        if motion_blur_px >= 1.5:
            img = cv2.blur(img, (int(round(motion_blur_px)), 1))
        given = out
        if self.noise:
            crop = self._noise_crop()
            if out is None and self._native is not None:
                out = _free_frame(self._out_pool, (self.height, self.width), np.uint8)
            img = cv2.addWeighted(img, float(exposure), crop, 1.0, -128.0, dst=out)  # (OpenCV's SIMD beats a C loop here)
        elif exposure != 1.0:
            img = cv2.convertScaleAbs(img, dst=out, alpha=float(exposure))
        elif out is not None:
            np.copyto(out, img)
            img = out
        elif self._native is not None and img is self._work:
            img = img.copy()  # the work buffer is reused by the next frame
        if given is not None and img is not given:  # (OpenCV gave a new array)
            np.copyto(given, img)
            img = given
        return img

    def _noise_crop(self) -> np.ndarray:
        """This frame's noise: a (H, W) crop (a view) of a random frame of the bank at a random offset."""
        k = int(self._rng.integers(len(self._noise_bank)))
        r0, c0 = (int(v) for v in self._rng.integers(0, self._pad, size=2))
        return self._noise_bank[k, r0 : r0 + self.height, c0 : c0 + self.width]

    def _render_above(self, R: np.ndarray, t: np.ndarray, noise: np.ndarray | None = None, dst: np.ndarray | None = None) -> np.ndarray:
        """The image above the street; with ``noise`` (native only) drawn with the noise into ``dst``."""
        cv2 = self._cv2
        h, w = self.height, self.width
        tx, ty, tz = (float(v) for v in t)
        # Ground point of the map ray d: (tx dz − tz dx, ty dz − tz dy, dz) ~ (x, y, 1). The third
        # row of H is R's third row: den = R[2] · (x, y, 1) is the ray's map z (< 0: ground).
        M_ground = np.array([[-tz, 0.0, tx], [0.0, -tz, ty], [0.0, 0.0, 1.0]])
        H = self._A @ M_ground @ R
        a, b, c = (float(v) for v in R[2])
        # Lower bound of den per row (from each row's x, y ranges): rows that see no ground are sky.
        # (a · min or a · max by a's sign: the same values as min(a · x0, a · x1), fewer passes)
        rx, ry = self._row_x, self._row_y
        lo = a * rx[0 if a >= 0 else 1]
        lo += b * ry[0 if b >= 0 else 1]
        lo += c
        ground_rows = np.flatnonzero(lo < -self._HORIZON_EPS)
        if noise is not None:
            r0, r1 = (0, 0) if len(ground_rows) == 0 else (int(ground_rows[0]) // 8 * 8, min(h, -(-(int(ground_rows[-1]) + 1) // 8) * 8))
            return self._render_above_native(dst, H, r0, r1, R, t, noise)
        img = self._work if self._native is not None else np.empty((h, w), dtype=np.uint8)
        if len(ground_rows) == 0:
            img[:] = SKY_GRAY
            return img
        # 8-aligned (the coarse hole casting's cell grid); extra rows are sky rows, masked below.
        r0, r1 = int(ground_rows[0]) // 8 * 8, min(h, -(-(int(ground_rows[-1]) + 1) // 8) * 8)
        if self._native is not None:
            return self._render_above_native(img, H, r0, r1, R, t)
        img[:r0] = SKY_GRAY
        img[r1:] = SKY_GRAY
        hi = np.maximum(a * rx[0], a * rx[1]) + np.maximum(b * ry[0], b * ry[1]) + c
        x, y = self._x[r0:r1], self._y[r0:r1]
        den, mu, mv = self._den[r0:r1], self._mu[r0:r1], self._mv[r0:r1]
        cv2.addWeighted(x, a, y, b, c, dst=den)
        # Texture coordinates (col, row) = (H[0] · p, H[1] · p) / den, each in two passes.
        cv2.addWeighted(x, float(H[0, 0]), y, float(H[0, 1]), float(H[0, 2]), dst=mu)
        cv2.divide(mu, den, dst=mu)
        cv2.addWeighted(x, float(H[1, 0]), y, float(H[1, 1]), float(H[1, 2]), dst=mv)
        cv2.divide(mv, den, dst=mv)
        tex = self.texture
        band = img[r0:r1]
        cv2.remap(tex.gray, mu, mv, cv2.INTER_LINEAR, dst=band, borderMode=cv2.BORDER_CONSTANT, borderValue=tex.fill_gray)
        # Rows that see the horizon: rays at or above it get the sky (they map to mirrored points).
        mixed = np.flatnonzero(hi[r0:r1] >= -self._HORIZON_EPS)
        if len(mixed):
            m0, m1 = int(mixed[0]), int(mixed[-1]) + 1
            sky = cv2.compare(den[m0:m1], -self._HORIZON_EPS, cv2.CMP_GE)
            band[m0:m1][sky.view(bool)] = SKY_GRAY
        self._draw_holes(img, r0, r1, R, t)
        return img

    def _render_above_native(self, img: np.ndarray, H: np.ndarray, r0: int, r1: int, R: np.ndarray, t: np.ndarray,
                             noise: np.ndarray | None = None) -> np.ndarray:
        """The street and the holes as the fallback computes them: sd_track_ground fuses the texture
        coordinates, the sky, the bilinear sampling (cv2.remap's arithmetic) and the labels of the
        pixels inside each opening's box; with ``noise`` ((H, W) uint8, rows of any stride) it also
        adds the sensor noise to every pixel (the holes' pixels get theirs as they are shaded)."""
        lib = _native_lib()
        h, w = self.height, self.width
        boxes, circles = [], []
        for i, s, (br0, br1, c0, c1) in self._hole_boxes(R, t, r0, r1):
            boxes.append((br0, br1, c0, c1, i))
            circles.append((s.center_xy_m[0], s.center_xy_m[1], s.opening_radius_m))
        nb = len(boxes)
        boxes_a = np.ascontiguousarray(np.array(boxes, dtype=np.int32).reshape(nb, 5))
        circles_a = np.ascontiguousarray(np.array(circles, dtype=np.float64).reshape(nb, 3))
        counts = np.zeros(nb, dtype=np.int32)
        Hm = np.ascontiguousarray(H, dtype=np.float64)
        if Hm.shape != (3, 3) or not np.all(np.isfinite(Hm)):
            raise ValueError("native renderer: the ground homography must be a finite (3, 3) matrix")
        th, tw = self.texture.gray.shape
        if not 0 <= r0 <= r1 <= h:
            raise ValueError(f"native renderer: ground rows {r0}..{r1} outside the image")
        p_noise, noise_stride = None, 0
        if noise is not None:
            if not (isinstance(noise, np.ndarray) and noise.dtype == np.uint8 and noise.shape == (h, w) and noise.strides[1] == 1
                    and noise.strides[0] >= w):
                raise ValueError(f"native renderer: noise must be a (H, W) uint8 array of contiguous rows, got {getattr(noise, 'shape', noise)}")
            p_noise, noise_stride = noise.ctypes.data, int(noise.strides[0])
        p_x, p_y, p_tex, p_geo, p_label = self._fixed_ptrs
        rc = lib.sd_track_ground(
            p_x, p_y, w, h, int(r0), int(r1), Hm.ctypes.data, float(self._HORIZON_EPS), p_tex, tw, th, int(SKY_GRAY), p_geo,
            boxes_a.ctypes.data, circles_a.ctypes.data, nb, _need("img", img, np.uint8, (h, w)), p_label, counts.ctypes.data,
            p_noise, noise_stride,
        )
        if rc != 0:
            raise ValueError("native renderer: sd_track_ground refused its arguments")
        if noise is None:
            img[:r0] = SKY_GRAY
            img[r1:] = SKY_GRAY
        for (br0, br1, c0, c1, i), n_in in zip(boxes, counts.tolist()):
            if n_in < self.SMALL_HOLE_PX:
                continue  # a far hole: the texture's uniform dark
            if n_in > self.HALF_RES_HOLE_PX:
                f = 4 if n_in > self.QUARTER_RES_HOLE_PX else 2
                inside = self._label[br0:br1, c0:c1] == i + 1
                self._shade_box_coarse(img, inside, (br0, br1, c0, c1), i, R, t, f, noise)
            else:
                # the labelled pixels cast, shaded (and noised) in one call: as _shade_rays of their rays
                o, Rm = _pose_args(R, t)
                done = lib.sd_shade_label(
                    *self._native.args(), o.ctypes.data, Rm.ctypes.data, _need("rays_3n", self._rays_3n, np.float32, (3, h * w)), h * w,
                    w, h, p_label, br0, br1, c0, c1, i, float(SKY_GRAY), p_noise, noise_stride, img.ctypes.data,
                )
                if done != n_in:
                    raise ValueError(f"native renderer: sd_shade_label shaded {done} pixels of {n_in}")
        return img

    def _hole_box(self, i: int, R: np.ndarray, t: np.ndarray, r0: int, r1: int) -> tuple[int, int, int, int] | None:
        """Pixel box (r0, r1, c0, c1) of the opening of shaft ``i`` (:meth:`OpeningBoxes.box`)."""
        return self._openings.box(i, R, t, r0, r1)

    def _hole_box_list(self, R: np.ndarray, t: np.ndarray, r0: int, r1: int) -> list:
        """The boxes of every opening at once (:meth:`OpeningBoxes.boxes`)."""
        return self._openings.boxes(R, t, r0, r1)

    def _hole_boxes(self, R: np.ndarray, t: np.ndarray, band_r0: int, band_r1: int):
        """``(i, shaft, (r0, r1, c0, c1))`` per opening worth drawing in the band: its image box grown
        to 8-aligned edges (the coarse casting's cell grid; the band is 8-aligned too), clipped to the
        band and the image. Boxes of fewer than ``SMALL_HOLE_PX`` pixels (far holes) are left out.
        Both renderers (native and fallback) draw the same holes from this."""
        w = self.width
        for i, (s, box) in enumerate(zip(self.world.shafts, self._hole_box_list(R, t, band_r0, band_r1))):
            if box is None:
                continue
            r0, r1, c0, c1 = box
            if (r1 - r0) * (c1 - c0) < self.SMALL_HOLE_PX:
                continue
            r0, c0 = r0 // 8 * 8, c0 // 8 * 8
            r1, c1 = min(band_r1, -(-r1 // 8) * 8), min(w, -(-c1 // 8) * 8)
            yield i, s, (r0, r1, c0, c1)

    def _draw_holes(self, img: np.ndarray, band_r0: int, band_r1: int, R: np.ndarray, t: np.ndarray) -> None:
        """Ray-cast the pixels that look into an open shaft and shade them.

        For every shaft, only the box around the projection of its opening is examined: the
        exact test (the pixel's ground point lies inside the opening, and below the horizon)
        picks the pixels to shade, so the edge is geometric, not the texture's. Holes of fewer
        than ``SMALL_HOLE_PX`` pixels (far away) keep the texture's uniform dark; more than
        ``HALF_RES_HOLE_PX`` inside pixels are cast at half resolution (quarter beyond
        ``QUARTER_RES_HOLE_PX``) and upsampled.
        """
        tex = self.texture
        res = tex.resolution_m
        w = self.width
        for i, s, (r0, r1, c0, c1) in self._hole_boxes(R, t, band_r0, band_r1):
            mu, mv, den = self._mu[r0:r1, c0:c1], self._mv[r0:r1, c0:c1], self._den[r0:r1, c0:c1]
            ex = mu * res + (tex.x_min_m - s.center_xy_m[0])
            ey = mv * (-res) + (tex.y_max_m - s.center_xy_m[1])
            inside = ex * ex + ey * ey < s.opening_radius_m**2
            # Rays at or above the horizon map to mirrored ground points: not inside.
            inside &= den < -self._HORIZON_EPS
            n_in = int(np.count_nonzero(inside))
            if n_in < self.SMALL_HOLE_PX:
                continue  # a far hole: uniformly dark
            if n_in > self.HALF_RES_HOLE_PX:
                f = 4 if n_in > self.QUARTER_RES_HOLE_PX else 2
                self._shade_box_coarse(img, inside, (r0, r1, c0, c1), i, R, t, f)
            else:
                rr, cc = np.nonzero(inside)
                flat = (rr + r0) * w + (cc + c0)
                img.reshape(-1)[flat] = self._shade_rays(flat, i, self._rays_3n, R, t)

    def _shade_box_coarse(self, img: np.ndarray, inside: np.ndarray, box, i: int, R: np.ndarray, t: np.ndarray, f: int,
                          noise: np.ndarray | None = None) -> None:
        """Shade the ``inside`` pixels of the 8-aligned ``box`` from rays cast on an f× coarser grid
        (with ``noise``, the (H, W) sensor noise added to them)."""
        cv2 = self._cv2
        r0, r1, c0, c1 = box
        wf = self.width // f
        cells = cv2.resize(inside.view(np.uint8), ((c1 - c0) // f, (r1 - r0) // f), interpolation=cv2.INTER_AREA)
        # One more ring of cells, so that upsampling has values on both sides of the edge.
        cells = cv2.dilate(cv2.compare(cells, 0, cv2.CMP_GT), self._kernel3)
        jj, kk = np.nonzero(cells)
        flat = (jj + r0 // f) * wf + (kk + c0 // f)
        low = np.zeros(cells.shape, dtype=np.uint8)
        low[jj, kk] = self._shade_rays(flat, i, self._coarse_rays[f], R, t)
        # Cell centres sit at pixel f·k + (f − 1)/2, which is how cv2.resize aligns an upsampling.
        up = cv2.resize(low, (c1 - c0, r1 - r0), interpolation=cv2.INTER_LINEAR)
        target = img[r0:r1, c0:c1]
        target[inside] = up[inside] if noise is None else _with_noise(up[inside], noise[r0:r1, c0:c1][inside])

    def _shade_rays(self, ray_idx: np.ndarray, i: int, rays_3n: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Grey values (M,) uint8 of the optical rays ``rays_3n[:, ray_idx]`` into shaft ``i``."""
        if self._native is not None:
            return _native_cast_shade(self._native, R, t, rays_3n, ray_idx, i)
        d = np.dot(R.astype(np.float32), rays_3n[:, ray_idx])  # map directions (3, M), rows contiguous
        origin = (float(t[0]), float(t[1]), float(t[2]))
        t_s, c_s = _cast_shaft_xyz(self.world.shafts[i], origin, d[0], d[1], d[2])
        hits = RayHits(t_s, c_s, np.full(len(ray_idx), i, dtype=np.int16))
        return np.clip(_shade_shaft(hits, d[2], t), 0, 255).astype(np.uint8)

    def _render_below(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Below the street (in a shaft) every pixel sees the shaft: ray-cast at 1/4 resolution."""
        cv2 = self._cv2
        f = self._LOWRES
        if self._native is not None:
            low = _native_cast_shade(self._native, R, t, self._coarse_rays[f], None, -1).reshape(self.height // f, self.width // f)
            return cv2.resize(low, (self.width, self.height), dst=self._work, interpolation=cv2.INTER_LINEAR)
        d = np.dot(R.astype(np.float32), self._coarse_rays[f])
        hits = self.world.cast_rays_xyz(t, d[0], d[1], d[2])
        low = np.clip(_shade_shaft(hits, d[2], t), 0, 255).astype(np.uint8).reshape(self.height // f, self.width // f)
        return cv2.resize(low, (self.width, self.height), interpolation=cv2.INTER_LINEAR)


# ---------------------------------------------------------------------------------------------
# ToF camera
# ---------------------------------------------------------------------------------------------


class TofRenderer:
    """Renders the ToF camera's depth image (optical z, metres) of a world by ray casting.

    Parameters
    ----------
    world : World
    camera_info : CameraInfo
        Usually :func:`tof_camera_info`; a pinhole camera with ``depth_min_m``/``depth_max_m``.
    seed : int
        Seed of the noise, flying pixels and dropouts.
    dropout_prob : float
        Probability that a frame is lost (``render`` returns None).
    noise : bool
        Depth noise (σ = 1 cm + 0.5 % of the depth) and flying pixels at depth edges.
    """

    FLYING_EDGE_M = 0.06  # a jump larger than this (+3 % of the depth) between neighbours is an edge
    FLYING_KEEP = 0.35  # share of edge pixels that stay as flying pixels; the rest are dropped
    WATER_DROP = 0.05  # share of water pixels without a return (specular surface)

    def __init__(self, world: World, camera_info: CameraInfo, *, seed: int = 0, dropout_prob: float = 0.0, noise: bool = True) -> None:
        if not isinstance(world, World):
            raise ValueError(f"world must be a World, got {type(world).__name__}")
        if not (isinstance(dropout_prob, (int, float)) and 0.0 <= dropout_prob <= 1.0):
            raise ValueError(f"dropout_prob must be within [0, 1], got {dropout_prob!r}")
        self.world = world
        self.info = camera_info
        self.width, self.height = int(camera_info.width), int(camera_info.height)
        self.K = camera_info.K_matrix()
        rays = _cell_rays(self.width, self.height, self.K, camera_info.D_array())
        self._rays = rays  # (N, 3) unit, optical
        self._rx, self._ry, self._rz = (np.ascontiguousarray(rays[:, k], dtype=np.float32) for k in range(3))
        self._ray_z = rays[:, 2].copy()
        self._rays_3n = np.ascontiguousarray(rays.T, dtype=np.float32)  # (3, N)
        h, w = self.height, self.width
        self._edge_thr0 = tuple(np.full(shape, self.FLYING_EDGE_M, dtype=np.float32) for shape in ((h - 1, w), (h, w - 1)))
        import cv2

        self._cv2 = cv2
        self.depth_min_m = float(camera_info.depth_min_m or 0.5)
        self.depth_max_m = float(camera_info.depth_max_m or 4.0)
        if not 0 < self.depth_min_m < self.depth_max_m:
            raise ValueError(f"camera_info depth range must satisfy 0 < min < max, got {self.depth_min_m}, {self.depth_max_m}")
        min_cos = float(self._ray_z.min())
        if min_cos <= 0.05:
            raise ValueError("camera_info: the ToF renderer needs a pinhole field of view under ~170°")
        self._max_range_m = self.depth_max_m / min_cos + 0.5
        self.dropout_prob = float(dropout_prob)
        self.noise = bool(noise)
        self._rng = np.random.default_rng(seed)
        # Standard normal samples read at a random offset per frame (cheaper than drawing anew).
        self._normal_bank = self._rng.standard_normal(4 * len(rays)).astype(np.float32)
        self._native = _NativeWorld(world) if native_renderers() else None
        if self._native is not None:
            self._z = np.empty(len(rays), dtype=np.float32)
            self._code = np.empty(len(rays), dtype=np.int8)
            self._out_pool: list[np.ndarray] = []
            # sd_tof_edges' output: the farther pixel's index, the nearer and the farther depth per edge
            self._edge_idx = np.empty(len(rays), dtype=np.int32)
            self._edge_near = np.empty(len(rays), dtype=np.float32)
            self._edge_far = np.empty(len(rays), dtype=np.float32)

    @property
    def native(self) -> bool:
        """Whether this renderer uses the C kernels (False: the NumPy/OpenCV fallback)."""
        return self._native is not None

    def render(self, T_map_optical: np.ndarray) -> np.ndarray | None:
        """Depth (H, W) float32 metres = optical z, NaN where invalid; None for a dropped frame."""
        T = _check_pose(T_map_optical)
        rng = self._rng
        if self.dropout_prob > 0 and rng.random() < self.dropout_prob:
            return None
        R, t = T[:3, :3], T[:3, 3]
        if self._native is not None:
            return self._render_native(R, t, rng)
        # Map directions of the optical unit rays: one (3, 3) @ (3, N) product, rows contiguous.
        d = np.dot(R.astype(np.float32), self._rays_3n)
        hits = self.world.cast_rays_xyz(t, d[0], d[1], d[2], max_range_m=self._max_range_m)
        z = np.multiply(hits.range_m, self._rz, dtype=np.float32)  # optical z; inf where nothing was hit
        n = len(z)
        with np.errstate(invalid="ignore"):
            z[~(z <= self.depth_max_m * 1.5)] = np.nan  # no return, or far beyond the range
        if self.noise:
            # σ = 1 cm + 0.5 % of the depth (doubled on water), times standard normal samples read
            # at a random offset of the bank (cheaper than drawing anew).
            sigma = np.minimum(z, 10.0)
            sigma *= 0.005
            sigma += 0.01
            water = hits.surface == Surface.FLOOR
            any_water = bool(water.any())
            if any_water:
                sigma[water] *= 2.0
            k = int(rng.integers(0, len(self._normal_bank) - n))
            sigma *= self._normal_bank[k : k + n]
            z += sigma
            if any_water:
                idx = np.flatnonzero(water)
                z[idx[rng.random(len(idx)) < self.WATER_DROP]] = np.nan
            img = z.reshape(self.height, self.width)
            img = self._flying_pixels(img, rng)
        else:
            img = z.reshape(self.height, self.width)
        # Outside the valid range is invalid.
        with np.errstate(invalid="ignore"):
            img[~((img >= self.depth_min_m) & (img <= self.depth_max_m))] = np.nan
        return img

    def _render_native(self, R: np.ndarray, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``render`` through sd_tof (ray casting, optical z, depth noise); the random draws are the
        fallback's, in its order (bank offset, water drops, flying pixels)."""
        lib = _native_lib()
        n = self.width * self.height
        o, Rm = _pose_args(R, t)
        z, code = self._z, self._code  # scratch: the frame returned is one copy of z
        p_bank = None
        if self.noise:
            k = int(rng.integers(0, len(self._normal_bank) - n))
            p_bank = _need("normal bank", self._normal_bank, np.float32, (len(self._normal_bank),)) + 4 * k  # samples k … k + n − 1
        rc = lib.sd_tof(
            *self._native.args(), o.ctypes.data, Rm.ctypes.data, _need("rays_3n", self._rays_3n, np.float32, (3, n)), n,
            float(self._max_range_m), float(self.depth_max_m * 1.5), p_bank,
            _need("z", z, np.float32, (n,)), _need("code", code, np.int8, (n,)),
        )
        if rc != 0:
            raise ValueError("native renderer: sd_tof refused its arguments")
        if self.noise:
            water = np.flatnonzero(code == Surface.FLOOR)
            if len(water):
                z[water[rng.random(len(water)) < self.WATER_DROP]] = np.nan
        src = z.reshape(self.height, self.width)
        img = _free_frame(self._out_pool, (self.height, self.width), np.float32)
        if img is None:
            img = src.copy()
        else:
            np.copyto(img, src)
        if self.noise:
            self._flying_pixels_native(src, rng, img)
        lib.sd_depth_range(_need("depth", img, np.float32, (self.height, self.width)), n, self.depth_min_m, self.depth_max_m)
        return img

    def _flying_pixels_native(self, img: np.ndarray, rng: np.random.Generator, out: np.ndarray) -> None:
        """:meth:`_flying_pixels` with the edges found by sd_tof_edges (the same test in float32, the
        edges in the same order), the random draws and the mixing as there."""
        lib = _native_lib()
        h, w = self.height, self.width
        p_img = _need("depth", img, np.float32, (h, w))
        idx, near_a, far_a = self._edge_idx, self._edge_near, self._edge_far
        flat = out.reshape(-1)
        for axis in (0, 1):
            m = lib.sd_tof_edges(p_img, h, w, axis, float(np.float32(self.FLYING_EDGE_M)), 0.03, idx.ctypes.data, near_a.ctypes.data,
                                 far_a.ctypes.data, len(idx))
            if m < 0:
                raise ValueError("native renderer: sd_tof_edges refused its arguments")
            if m == 0:
                continue
            near, far = near_a[:m], far_a[:m]
            keep = rng.random(m) < self.FLYING_KEEP
            mix = rng.uniform(0.1, 0.9, m).astype(np.float32)
            flat[idx[:m]] = np.where(keep, near + mix * (far - near), np.nan)

    def _flying_pixels(self, img: np.ndarray, rng: np.random.Generator, out: np.ndarray | None = None) -> np.ndarray:
        """At depth edges the far-side pixel mixes both sides (a flying pixel) or is dropped.

        NaN pixels (no return, dropped) are never either side of an edge. Edges are found in
        ``img``; the changed pixels go to ``out`` (a copy of ``img``, made when needed if None).
        """
        cv2 = self._cv2
        thr1 = 0.03
        for axis in (0, 1):
            a = img[:-1, :] if axis == 0 else img[:, :-1]
            b = img[1:, :] if axis == 0 else img[:, 1:]
            # |a − b| > FLYING_EDGE_M + 3 % of the nearer side; NaN compares false.
            jump = cv2.absdiff(a, b)
            thr = cv2.min(a, b)
            cv2.scaleAdd(thr, thr1, self._edge_thr0[axis], dst=thr)
            edge = cv2.compare(jump, thr, cv2.CMP_GT)
            if cv2.countNonZero(edge) == 0:
                continue
            pts = cv2.findNonZero(edge).reshape(-1, 2)  # (M, 2) column, row
            ii, jj = pts[:, 1], pts[:, 0]
            ia, ja = ii, jj
            ib, jb = (ii + 1, jj) if axis == 0 else (ii, jj + 1)
            za, zb = img[ia, ja], img[ib, jb]
            far_is_a = za > zb
            fi = np.where(far_is_a, ia, ib)
            fj = np.where(far_is_a, ja, jb)
            near = np.where(far_is_a, zb, za)
            far = np.where(far_is_a, za, zb)
            keep = rng.random(len(fi)) < self.FLYING_KEEP
            mix = rng.uniform(0.1, 0.9, len(fi)).astype(np.float32)
            vals = np.where(keep, near + mix * (far - near), np.nan)
            if out is None:
                out = img.copy()
            out[fi, fj] = vals
        return img if out is None else out


# ---------------------------------------------------------------------------------------------
# Speed
# ---------------------------------------------------------------------------------------------


def render_benchmark(world: World | None = None, *, frames: int = 300, seed: int = 0) -> dict:
    """Per-frame CPU time (ms, this thread) of both renderers along a demo-like flight.

    The flight: take-off spot at 2 m → over the first shaft → down to 1 m above its floor.
    Returns ``{"tracking_ms": {"median", "p90", "max"}, "tof_ms": {...}, "frames": n}``.
    """
    import time

    import cv2

    cv2.setNumThreads(1)
    if world is None:
        from sim.scenario import default_scenario

        world = default_scenario()
    if not world.shafts:
        raise ValueError("world must have a shaft to fly to")
    s = world.shafts[0]
    tr_info, tof_info = tracking_camera_info(), tof_camera_info()
    tracking = TrackingRenderer(world, tr_info, seed=seed)
    tof = TofRenderer(world, tof_info, seed=seed)
    from sewerdrone.geometry import T_map_base

    cx, cy = s.center_xy_m
    third = max(1, frames // 3)
    poses = []
    for i in range(frames):
        f = i / max(1, frames - 1)
        if i < third:
            a = i / third
            p = (a * (cx - 0.0), a * cy, 2.0)
        elif i < 2 * third:
            a = (i - third) / third
            p = (cx, cy, 2.0 - 2.0 * a)
        else:
            a = (i - 2 * third) / max(1, frames - 2 * third)
            p = (cx, cy, -a * (s.depth_m - 1.0))
        yaw = 0.05 * math.sin(7 * f)
        q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        poses.append(T_map_base(p, q))
    out = {}
    for name, renderer, info in (("tracking_ms", tracking, tr_info), ("tof_ms", tof, tof_info)):
        T_bo = info.T_base_optical_matrix()
        times = []
        renderer.render(poses[0] @ T_bo)
        for T in poses:
            t0 = time.thread_time()
            renderer.render(T @ T_bo)
            times.append((time.thread_time() - t0) * 1e3)
        a = np.asarray(times)
        out[name] = {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)), "max": float(a.max())}
    out["frames"] = frames
    return out
