"""The street's look: one orthographic grey texture of the plane z = 0, built once per world.

The texture is a map-aligned raster (``resolution_m`` per pixel, 1 cm by default): column
``(x − x_min_m) / resolution_m``, row ``(y_max_m − y) / resolution_m`` (rows grow towards −y).
It holds asphalt, road markings, kerbs and kerb stones, pavement tiles, grass, the open shafts'
bright rims around dark holes, closed covers, drain grates, planters, round shadows and the world's
flat markings (discs with an optional frame ring, rectangles; their edges anti-aliased by the exact
share of each texel they cover, from 4 × 4 samples per texel along the edge). The
tracking camera samples it through the ground homography (:mod:`sim.cameras`); the inside of an
open shaft is rendered there by ray casting, so the hole here is only a dark placeholder.

Everything is deterministic for a world (its ``seed``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from sim.world import DiscMarking, Distractor, RectMarking, Shaft, World

__all__ = ["GroundTexture", "build_ground_texture", "HOLE_GRAY", "RIM_GRAY"]

_log = logging.getLogger(__name__)

HOLE_GRAY = 14
RIM_GRAY = 195
_MAX_SIDE_PX = 5000


@dataclass(frozen=True)
class GroundTexture:
    """A grey raster of the street.

    Attributes
    ----------
    gray : ndarray (H, W) uint8
    x_min_m, y_max_m : float
        ``map`` coordinates of the top-left pixel's centre.
    resolution_m : float
        Pixel size (m).
    fill_gray : int
        What lies beyond the raster (the asphalt's mean; the raster fades to it at its border).
    """

    gray: np.ndarray
    x_min_m: float
    y_max_m: float
    resolution_m: float
    fill_gray: int

    def map_to_texture(self) -> np.ndarray:
        """(3, 3) affine map from homogeneous ``map`` (x, y, 1) to texture (col, row, 1)."""
        s = 1.0 / self.resolution_m
        return np.array([[s, 0.0, -self.x_min_m * s], [0.0, -s, self.y_max_m * s], [0.0, 0.0, 1.0]])

    def sample(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        """Nearest-pixel grey values at map points (for tests and debugging)."""
        col = np.rint((np.asarray(x_m) - self.x_min_m) / self.resolution_m).astype(int)
        row = np.rint((self.y_max_m - np.asarray(y_m)) / self.resolution_m).astype(int)
        h, w = self.gray.shape
        ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        out = np.full(np.shape(col), self.fill_gray, dtype=np.uint8)
        out[ok] = self.gray[row[ok], col[ok]]
        return out


def _bounds(world: World) -> tuple[float, float, float, float]:
    xs, ys = [0.0], [0.0]
    for s in world.shafts:
        r = s.opening_radius_m + s.rim_width_m
        xs += [s.center_xy_m[0] - r, s.center_xy_m[0] + r]
        ys += [s.center_xy_m[1] - r, s.center_xy_m[1] + r]
    for d in world.distractors:
        r = d.diameter_m / 2
        xs += [d.center_xy_m[0] - r, d.center_xy_m[0] + r]
        ys += [d.center_xy_m[1] - r, d.center_xy_m[1] + r]
    for mk in world.markings:
        r = mk.outer_radius_m
        xs += [mk.center_xy_m[0] - r, mk.center_xy_m[0] + r]
        ys += [mk.center_xy_m[1] - r, mk.center_xy_m[1] + r]
    m = world.ground.margin_m
    return min(xs) - m, max(xs) + m, min(ys) - m, max(ys) + m


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], scale_px: float) -> np.ndarray:
    """Zero-mean, unit-ish noise (H, W) float32 with features about ``scale_px`` pixels large."""
    import cv2

    h, w = shape
    sh, sw = max(2, int(math.ceil(h / scale_px)) + 2), max(2, int(math.ceil(w / scale_px)) + 2)
    small = rng.standard_normal((sh, sw), dtype=np.float32)
    big = cv2.resize(small, (int(round(sw * scale_px)), int(round(sh * scale_px))), interpolation=cv2.INTER_CUBIC)
    return np.ascontiguousarray(big[:h, :w])


class _Canvas:
    """The float raster and the map ↔ pixel conversions used while drawing."""

    def __init__(self, x_min: float, y_max: float, res: float, shape: tuple[int, int], rng: np.random.Generator):
        self.x_min, self.y_max, self.res = x_min, y_max, res
        self.img = np.zeros(shape, dtype=np.float32)
        self.rng = rng

    def window(self, cx: float, cy: float, r: float):
        """Slices and the local map coordinates (dx, dy) of a square window of half-size ``r``."""
        h, w = self.img.shape
        c0 = max(0, int(math.floor((cx - r - self.x_min) / self.res)))
        c1 = min(w, int(math.ceil((cx + r - self.x_min) / self.res)) + 1)
        r0 = max(0, int(math.floor((self.y_max - (cy + r)) / self.res)))
        r1 = min(h, int(math.ceil((self.y_max - (cy - r)) / self.res)) + 1)
        if c1 <= c0 or r1 <= r0:
            return None
        xs = self.x_min + np.arange(c0, c1, dtype=np.float32) * self.res - cx
        ys = self.y_max - np.arange(r0, r1, dtype=np.float32) * self.res - cy
        dx, dy = np.meshgrid(xs, ys)
        return (slice(r0, r1), slice(c0, c1)), dx, dy

    def coverage(self, dist: np.ndarray, radius: float) -> np.ndarray:
        """Anti-aliased coverage (0..1) of a disc of ``radius`` given distances from its centre."""
        return np.clip((radius - dist) / self.res + 0.5, 0.0, 1.0)

    def blend(self, sl, value: np.ndarray | float, alpha: np.ndarray) -> None:
        self.img[sl] = self.img[sl] * (1.0 - alpha) + value * alpha


def _rows_of(c: _Canvas, y_lo: float, y_hi: float) -> slice:
    h = c.img.shape[0]
    r0 = int(np.clip(math.floor((c.y_max - y_hi) / c.res), 0, h))
    r1 = int(np.clip(math.ceil((c.y_max - y_lo) / c.res), 0, h))
    return slice(r0, r1)


def _draw_street(c: _Canvas, world: World, fill: float) -> None:
    """Kerbs with kerb stones, pavement tiles and grass beyond, dashed lane markings."""
    g = world.ground
    h, w = c.img.shape
    xs = c.x_min + np.arange(w, dtype=np.float32) * c.res
    curbs = sorted(g.curbs_y_m)
    for y_c in curbs:
        # The pavement lies away from the road: below the lowest kerb when there are two, else
        # on the side away from take-off.
        outward = -1.0 if (len(curbs) > 1 and y_c == curbs[0]) or (len(curbs) == 1 and y_c < 0) else 1.0
        stone_w = 0.15
        # Gutter: a darker band on the road side.
        y0, y1 = sorted((y_c - outward * 0.06, y_c))
        c.img[_rows_of(c, y0, y1), :] *= 0.72
        # Kerb stones: bright granite, 1 m long, joints between them, each stone its own shade.
        y0, y1 = sorted((y_c, y_c + outward * stone_w))
        rows = _rows_of(c, y0, y1)
        stone = np.floor(xs / 1.0).astype(np.int64)
        shade = 168.0 + 14.0 * np.sin(stone * 12.9898) * np.cos(stone * 4.1414)
        joint = (np.mod(xs, 1.0) < 0.012).astype(np.float32)
        band = shade * (1 - joint) + 70.0 * joint
        n = rows.stop - rows.start
        if n > 0:
            c.img[rows, :] = band[None, :] + 6.0 * c.rng.standard_normal((n, w), dtype=np.float32)
        # Pavement tiles (0.3 m) out to sidewalk_width_m, then grass.
        y_s0 = y_c + outward * stone_w
        y_s1 = y_s0 + outward * g.sidewalk_width_m
        lo, hi = sorted((y_s0, y_s1))
        rows = _rows_of(c, lo, hi)
        n = rows.stop - rows.start
        if n > 0:
            ys = c.y_max - np.arange(rows.start, rows.stop, dtype=np.float32) * c.res
            tx = np.floor(xs / 0.3).astype(np.int64)
            ty = np.floor(ys / 0.3).astype(np.int64)
            tile = 145.0 + 10.0 * np.sin(tx[None, :] * 7.31 + ty[:, None] * 3.77) * np.cos(tx[None, :] * 1.93 - ty[:, None] * 5.11)
            jx = np.mod(xs, 0.3) < 0.01
            jy = np.mod(ys, 0.3) < 0.01
            jm = (jx[None, :] | jy[:, None]).astype(np.float32)
            c.img[rows, :] = tile * (1 - jm) + 85.0 * jm + 5.0 * c.rng.standard_normal((n, w), dtype=np.float32)
        y_g0 = y_s1
        y_g1 = y_g0 + outward * 100.0
        lo, hi = sorted((y_g0, y_g1))
        rows = _rows_of(c, lo, hi)
        n = rows.stop - rows.start
        if n > 0:
            c.img[rows, :] = _grass(c, (n, w))
    for y_l in g.lane_lines_y_m:
        rows = _rows_of(c, y_l - 0.06, y_l + 0.06)
        n = rows.stop - rows.start
        if n <= 0:
            continue
        dash = (np.mod(xs, 6.0) < 3.0).astype(np.float32)
        wear = np.clip(0.85 + 0.25 * c.rng.standard_normal((n, w), dtype=np.float32), 0.0, 1.0)
        alpha = dash[None, :] * wear
        c.img[rows, :] = c.img[rows, :] * (1 - alpha) + 215.0 * alpha


def _grass(c: _Canvas, shape: tuple[int, int]) -> np.ndarray:
    return 88.0 + 16.0 * _smooth_noise(c.rng, shape, 30) + 22.0 * c.rng.standard_normal(shape, dtype=np.float32)


def _draw_grass_patches(c: _Canvas, world: World) -> None:
    g = world.ground
    keep_out = [(s.center_xy_m, s.max_radius_m + s.rim_width_m + 0.5) for s in world.shafts]
    keep_out += [(d.center_xy_m, d.diameter_m / 2 + 0.4) for d in world.distractors]
    keep_out += [(mk.center_xy_m, mk.outer_radius_m + 0.4) for mk in world.markings]
    h, w = c.img.shape
    x_lo, x_hi = c.x_min + 1.0, c.x_min + w * c.res - 1.0
    y_lo, y_hi = c.y_max - h * c.res + 1.0, c.y_max - 1.0
    placed = 0
    for _ in range(200):
        if placed >= g.grass_patches:
            break
        cx, cy = float(c.rng.uniform(x_lo, x_hi)), float(c.rng.uniform(y_lo, y_hi))
        a, b = float(c.rng.uniform(0.8, 2.0)), float(c.rng.uniform(0.5, 1.2))
        if any(math.dist((cx, cy), p) < r + a for p, r in keep_out) or math.hypot(cx, cy) < a + 1.0:
            continue
        win = c.window(cx, cy, a + 0.2)
        if win is None:
            continue
        sl, dx, dy = win
        ang = float(c.rng.uniform(0, math.pi))
        u = dx * math.cos(ang) + dy * math.sin(ang)
        v = -dx * math.sin(ang) + dy * math.cos(ang)
        rr = np.sqrt((u / a) ** 2 + (v / b) ** 2)
        # Irregular outline: the radius wobbles with the angle.
        theta = np.arctan2(v, u)
        wob = 1.0 + 0.08 * np.sin(3 * theta + cx) + 0.05 * np.sin(7 * theta + cy)
        alpha = np.clip((wob - rr) * b / c.res + 0.5, 0.0, 1.0)  # ≈ metric distance to the outline
        c.blend(sl, _grass(c, dx.shape), alpha)
        keep_out.append(((cx, cy), a))
        placed += 1


def _draw_shaft_opening(c: _Canvas, s: Shaft) -> None:
    r0, rim = s.opening_radius_m, s.rim_width_m
    win = c.window(s.center_xy_m[0], s.center_xy_m[1], r0 + rim + 0.05)
    if win is None:
        return
    sl, dx, dy = win
    dist = np.hypot(dx, dy)
    ring = c.coverage(dist, r0 + rim) - c.coverage(dist, r0)
    rim_val = RIM_GRAY + 8.0 * c.rng.standard_normal(dist.shape, dtype=np.float32)
    # A thin dark joint where the frame meets the asphalt.
    joint = c.coverage(dist, r0 + rim + 0.012) - c.coverage(dist, r0 + rim)
    c.blend(sl, 60.0, joint)
    c.blend(sl, rim_val, ring)
    # The hole's dark marker starts one texel inside the opening, under rim-coloured texels, so
    # that bilinear samples of ground points outside the opening never mix it in; the renderer
    # decides what is inside geometrically.
    inner = c.coverage(dist, r0) - c.coverage(dist, r0 - c.res)
    c.blend(sl, rim_val, inner)
    c.blend(sl, float(HOLE_GRAY), c.coverage(dist, r0 - c.res))


def _draw_distractor(c: _Canvas, d: Distractor) -> None:
    r = d.diameter_m / 2
    win = c.window(d.center_xy_m[0], d.center_xy_m[1], r + 0.1)
    if win is None:
        return
    sl, dx, dy = win
    dist = np.hypot(dx, dy)
    noise = c.rng.standard_normal(dist.shape, dtype=np.float32)
    if d.kind == "shadow":
        soft = max(0.03, 0.12 * r)
        alpha = np.clip((r - dist) / soft + 0.5, 0.0, 1.0)
        c.img[sl] *= 1.0 - 0.45 * alpha
    elif d.kind == "closed_cover":
        frame = 0.05
        # Cast-iron lid: a raised diamond pattern, a ring of text-like bumps, two pick holes.
        u, v = (dx + dy) / 0.05, (dx - dy) / 0.05
        diamonds = ((np.floor(u) + np.floor(v)) % 2).astype(np.float32)
        lid = 78.0 + 26.0 * diamonds + 6.0 * noise
        ring_band = (np.abs(dist - 0.6 * r) < 0.02).astype(np.float32)
        lid = lid * (1 - ring_band) + 120.0 * ring_band
        for sx in (-0.5, 0.5):
            hole = c.coverage(np.hypot(dx - sx * r, dy), 0.015)
            lid = lid * (1 - hole) + 20.0 * hole
        c.blend(sl, 150.0 + 8.0 * noise, c.coverage(dist, r))
        c.blend(sl, lid, c.coverage(dist, r - frame))
    elif d.kind == "drain_grate":
        frame = 0.03
        slots = (np.mod(dx, 0.045) < 0.02).astype(np.float32)
        grate = 125.0 * (1 - slots) + 12.0 * slots + 5.0 * noise
        c.blend(sl, 140.0 + 6.0 * noise, c.coverage(dist, r))
        c.blend(sl, grate, c.coverage(dist, r - frame))
    elif d.kind == "planter":
        wall = 0.12
        plants = 70.0 + 30.0 * _smooth_noise(c.rng, dist.shape, 6) + 25.0 * noise
        c.blend(sl, 182.0 + 7.0 * noise, c.coverage(dist, r))
        c.blend(sl, 52.0 + 8.0 * noise, c.coverage(dist, r - wall))
        c.blend(sl, plants, c.coverage(dist, r - wall - 0.08) * np.clip(0.5 + _smooth_noise(c.rng, dist.shape, 12), 0, 1))


_SUB = 4  # samples per texel side where a marking's edge crosses it


def _supersampled(c: _Canvas, dx: np.ndarray, dy: np.ndarray, signed_distance) -> np.ndarray:
    """Coverage (0..1) of the shape whose signed distance (m, < 0 inside) ``signed_distance(dx, dy)``
    gives, over the window's texels: 0 or 1 away from the edge, the share of ``_SUB`` × ``_SUB``
    samples inside for texels within one texel of it."""
    sd = signed_distance(dx, dy)
    alpha = (sd < 0).astype(np.float32)
    edge = np.abs(sd) < c.res  # a texel's square reaches at most res/√2 from its centre
    if edge.any():
        offs = (np.arange(_SUB, dtype=np.float32) + 0.5) / _SUB - 0.5
        ox, oy = (g.ravel() * c.res for g in np.meshgrid(offs, offs))
        ex, ey = dx[edge][:, None] + ox[None, :], dy[edge][:, None] + oy[None, :]
        alpha[edge] = (signed_distance(ex, ey) < 0).mean(axis=1)
    return alpha


def _draw_marking(c: _Canvas, mk: DiscMarking | RectMarking) -> None:
    win = c.window(mk.center_xy_m[0], mk.center_xy_m[1], mk.outer_radius_m + 2 * c.res)
    if win is None:
        return
    sl, dx, dy = win
    if isinstance(mk, DiscMarking):
        r = mk.diameter_m / 2
        if mk.ring_m > 0:
            c.blend(sl, float(mk.ring_gray), _supersampled(c, dx, dy, lambda x, y: np.hypot(x, y) - (r + mk.ring_m)))
        c.blend(sl, float(mk.gray), _supersampled(c, dx, dy, lambda x, y: np.hypot(x, y) - r))
        return
    co, si = math.cos(mk.yaw_rad), math.sin(mk.yaw_rad)
    hx, hy = mk.size_m[0] / 2, mk.size_m[1] / 2

    def box(x, y):
        return np.maximum(np.abs(co * x + si * y) - hx, np.abs(-si * x + co * y) - hy)

    c.blend(sl, float(mk.gray), _supersampled(c, dx, dy, box))


def _hole_mask(world: World, c: _Canvas) -> np.ndarray:
    """Boolean raster (H, W): pixel centres inside an open shaft's opening."""
    mask = np.zeros(c.img.shape, dtype=bool)
    for s in world.shafts:
        win = c.window(s.center_xy_m[0], s.center_xy_m[1], s.opening_radius_m + 0.02)
        if win is None:
            continue
        sl, dx, dy = win
        mask[sl] |= np.hypot(dx, dy) < s.opening_radius_m - 1.5 * c.res
    return mask


def build_ground_texture(world: World) -> GroundTexture:
    """Rasterise the street of ``world`` (deterministic for ``world.seed``)."""
    g = world.ground
    x0, x1, y0, y1 = _bounds(world)
    res = g.resolution_m
    side = max(x1 - x0, y1 - y0) / res
    if side > _MAX_SIDE_PX:
        res = max(x1 - x0, y1 - y0) / _MAX_SIDE_PX
        _log.warning("scene is %.0f m across: ground texture at %.3f m/px instead of %.3f", max(x1 - x0, y1 - y0), res, g.resolution_m)
    w = int(math.ceil((x1 - x0) / res)) + 1
    h = int(math.ceil((y1 - y0) / res)) + 1
    rng = np.random.default_rng(world.seed)
    c = _Canvas(x0, y1, res, (h, w), rng)
    px_per_m = 1.0 / res
    # Asphalt: large-scale shade, medium mottling, aggregate grain and a few bright stones.
    noise = 0.55 * _smooth_noise(rng, (h, w), 2.0 * px_per_m)
    noise += 0.35 * _smooth_noise(rng, (h, w), 0.3 * px_per_m)
    noise += 0.30 * _smooth_noise(rng, (h, w), max(1.5, 0.03 * px_per_m))
    c.img[:] = g.asphalt_gray + g.asphalt_contrast * noise
    c.img += 0.35 * g.asphalt_contrast * rng.standard_normal((h, w), dtype=np.float32)
    stones = rng.random((h, w), dtype=np.float32) < 0.004
    c.img[stones] += 2.0 * g.asphalt_contrast
    fill = float(g.asphalt_gray)
    _draw_street(c, world, fill)
    _draw_grass_patches(c, world)
    for d in world.distractors:
        if d.kind != "shadow":
            _draw_distractor(c, d)
    for mk in world.markings:
        _draw_marking(c, mk)
    for s in world.shafts:
        _draw_shaft_opening(c, s)
    for d in world.distractors:
        if d.kind == "shadow":
            _draw_distractor(c, d)
    # Fade to the fill grey over the outer 1.5 m so the raster's edge shows no line.
    fade_px = max(1.0, 1.5 / res)
    wx = np.clip(np.minimum(np.arange(w), np.arange(w)[::-1]) / fade_px, 0.0, 1.0).astype(np.float32)
    wy = np.clip(np.minimum(np.arange(h), np.arange(h)[::-1]) / fade_px, 0.0, 1.0).astype(np.float32)
    c.img -= fill
    c.img *= wy[:, None]
    c.img *= wx[None, :]
    c.img += fill
    # Only the holes may be as dark as HOLE_GRAY: the tracking renderer finds them by it.
    hole = c.img <= HOLE_GRAY + 0.5
    np.clip(c.img, HOLE_GRAY + 2, 255, out=c.img)
    gray = c.img.astype(np.uint8)
    gray[hole & _hole_mask(world, c)] = HOLE_GRAY
    return GroundTexture(gray=gray, x_min_m=x0, y_max_m=y1, resolution_m=res, fill_gray=int(round(fill)))
