"""Synthesized test images: ground shapes the simulator's street does not draw, seen by the tracking
camera that flies, with their exact ground truth.

The simulator (:class:`sim.cameras.TrackingRenderer`) renders its world: open shafts, its distractor
kinds and a textured street. The detection tests and ``bench detection`` also need flat discs of any
grey with or without a frame ring and straight-edged patches, with the ellipse each one must give:
that is what :class:`FisheyeRenderer` draws. It has no camera of its own: the camera is the one
description (:func:`sewerdrone.cameras.tracking_camera_info`, the calibration the simulator renders
with and publishes), and every pixel's ray comes from the same lens model
(:func:`sewerdrone.geometry.pixel_rays`), intersected with the ground plane ``z = 0`` for each pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from onboard.detection.conics import conic_to_ellipse, plane_homography
from sewerdrone.cameras import tracking_camera_info
from sewerdrone.geometry import T_map_base, matrix_to_quat_wxyz, pixel_rays, rot_z
from sewerdrone.messages import CameraInfo, Ellipse

__all__ = [
    "FisheyeRenderer",
    "GroundDisc",
    "GroundRect",
    "GroundScene",
    "SynthFrame",
    "disc_truth",
    "pose_T_map_optical",
    "random_scene_frame",
    "tracking_camera_info",  # the core's, re-exported for the tests and bench detection
]


def pose_T_map_optical(camera_info: CameraInfo, position_m, yaw_rad: float = 0.0) -> np.ndarray:
    """``T_map_optical`` of the camera on a level vehicle at ``position_m`` (map) with ``yaw_rad``."""
    wxyz = matrix_to_quat_wxyz(rot_z(yaw_rad))
    return T_map_base(np.asarray(position_m, dtype=float), wxyz) @ camera_info.T_base_optical_matrix()


@dataclass(frozen=True)
class GroundDisc:
    """A disc on the ground: a manhole lid (with an optional frame ring) or a round distractor.

    ``intensity`` is the lid's grey level, ``ring_m`` the width of a frame ring of grey ``ring_intensity``
    around it (0 for none).
    """

    center_xy_m: tuple[float, float]
    diameter_m: float
    intensity: float = 60.0
    ring_m: float = 0.0
    ring_intensity: float = 120.0


@dataclass(frozen=True)
class GroundRect:
    """A rectangle on the ground (a drain grate, a patch): a straight-edged distractor."""

    center_xy_m: tuple[float, float]
    size_m: tuple[float, float]
    yaw_rad: float = 0.0
    intensity: float = 90.0


@dataclass(frozen=True)
class GroundScene:
    """Ground of grey ``ground_intensity`` with a paving texture of amplitude ``texture`` and tiles of
    ``tile_m``, and discs and rectangles on it; rays above the horizon see ``sky_intensity``."""

    discs: tuple[GroundDisc, ...] = ()
    rects: tuple[GroundRect, ...] = ()
    ground_intensity: float = 165.0
    texture: float = 12.0
    tile_m: float = 0.5
    sky_intensity: float = 210.0
    seed: int = 0


class FisheyeRenderer:
    """Renders :class:`GroundScene` frames as the raw fisheye camera sees them."""

    def __init__(self, camera_info: CameraInfo) -> None:
        self.camera_info = camera_info
        w, h = camera_info.width, camera_info.height
        u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        rays = pixel_rays(np.column_stack((u.ravel(), v.ravel())), camera_info.K_matrix(), camera_info.D_array())
        self.rays = rays  # (H·W, 3) unit rays in the optical frame
        self.f_px = float(camera_info.K_matrix()[0, 0])

    def render(
        self, scene: GroundScene, T_map_optical: np.ndarray, *, noise_sigma: float = 2.0, blur_sigma: float = 0.7, rng: np.random.Generator | None = None
    ) -> np.ndarray:
        """One raw frame (H, W) uint8."""
        import cv2

        ci = self.camera_info
        R, t = T_map_optical[:3, :3], T_map_optical[:3, 3]
        d = self.rays @ R.T
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = -t[2] / d[:, 2]
        hit = np.isfinite(lam) & (lam > 0) & (lam < 200.0)
        lam = np.where(hit, lam, 1.0)
        X = t[0] + lam * d[:, 0]
        Y = t[1] + lam * d[:, 1]
        # Size of one pixel on the ground (geometric mean of its two footprints), for anti-aliasing.
        pix_m = lam / self.f_px / np.sqrt(np.maximum(np.abs(d[:, 2]), 1e-3))
        img = np.full(X.shape, scene.ground_intensity, dtype=np.float64)
        if scene.texture > 0:
            img += _paving(X, Y, scene, pix_m)
        for r in scene.rects:
            c, s = math.cos(r.yaw_rad), math.sin(r.yaw_rad)
            dx, dy = X - r.center_xy_m[0], Y - r.center_xy_m[1]
            lx, ly = c * dx + s * dy, -s * dx + c * dy
            sd = np.maximum(np.abs(lx) - r.size_m[0] / 2, np.abs(ly) - r.size_m[1] / 2)
            alpha = np.clip(0.5 - sd / pix_m, 0, 1)
            img = img * (1 - alpha) + r.intensity * alpha
        for disc in scene.discs:
            dist = np.hypot(X - disc.center_xy_m[0], Y - disc.center_xy_m[1])
            rad = disc.diameter_m / 2
            if disc.ring_m > 0:
                alpha = np.clip(0.5 - (dist - rad - disc.ring_m) / pix_m, 0, 1)
                img = img * (1 - alpha) + disc.ring_intensity * alpha
            alpha = np.clip(0.5 - (dist - rad) / pix_m, 0, 1)
            img = img * (1 - alpha) + disc.intensity * alpha
        img = np.where(hit, img, scene.sky_intensity).reshape(ci.height, ci.width)
        if blur_sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), blur_sigma)
        if noise_sigma > 0:
            rng = rng if rng is not None else np.random.default_rng(scene.seed)
            img = img + rng.normal(0.0, noise_sigma, img.shape)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _paving(X: np.ndarray, Y: np.ndarray, scene: GroundScene, pix_m: np.ndarray) -> np.ndarray:
    """Paving: tiles of slightly different grey with darker joints, faded where a tile is sub-pixel."""
    tile = scene.tile_m
    ix, iy = np.floor(X / tile), np.floor(Y / tile)
    h = np.sin(ix * 12.9898 + iy * 78.233 + scene.seed) * 43758.5453
    shade = (h - np.floor(h) - 0.5) * 2 * scene.texture
    fx, fy = X / tile - ix, Y / tile - iy
    joint_m = np.minimum(np.minimum(fx, 1 - fx), np.minimum(fy, 1 - fy)) * tile
    joint = np.clip(1.0 - (joint_m - 0.005) / np.maximum(pix_m, 1e-6), 0, 1)
    fade = np.clip(tile / (4 * pix_m) - 1, 0, 1)  # tiles smaller than ~4 px blend into grey
    return (shade - 1.5 * scene.texture * joint) * fade


def disc_truth(
    disc_center_xy_m: tuple[float, float], diameter_m: float, K: np.ndarray, T_map_optical: np.ndarray
) -> tuple[Ellipse, tuple[float, float]]:
    """Exact image (pinhole ``K``) of a ground circle: its ellipse and the image of its centre."""
    H = plane_homography(K, T_map_optical, 0.0)
    x0, y0 = disc_center_xy_m
    r = diameter_m / 2
    Q = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [-x0, -y0, x0 * x0 + y0 * y0 - r * r]])
    Hi = np.linalg.inv(H)
    C = Hi.T @ Q @ Hi
    ce = conic_to_ellipse(C / np.abs(C).max())
    if not ce:
        raise ValueError(f"the circle is not imaged as an ellipse: {ce.reason}")
    c = H @ np.array([x0, y0, 1.0])
    return Ellipse(ce.cx, ce.cy, ce.a, ce.b, ce.angle_rad, 1.0), (float(c[0] / c[2]), float(c[1] / c[2]))


@dataclass(frozen=True)
class SynthFrame:
    """One synthetic frame with its truth: the manholes' ellipses in the undistorted image of
    ``K_undistorted`` (exact) and the images of their centres."""

    frame: np.ndarray = field(repr=False)
    T_map_optical: np.ndarray = field(repr=False)
    truth_ellipses: tuple[Ellipse, ...]
    truth_centers_px: tuple[tuple[float, float], ...]
    truth_centers_map_m: tuple[tuple[float, float], ...]
    truth_diameters_m: tuple[float, ...]


def random_scene_frame(
    renderer: FisheyeRenderer,
    K_undistorted: np.ndarray,
    rng: np.random.Generator,
    *,
    position_range_m: tuple[tuple[float, float], tuple[float, float]] = ((1.0, 4.0), (-1.5, 1.5)),
    altitude_m: float = 2.0,
    distractors: bool = True,
    noise_sigma: float = 2.0,
) -> SynthFrame:
    """A frame of one manhole (600–800 mm, with or without frame ring) ahead of the drone at a random
    offset, plus distractors (a 0.3 m and a 1.5 m disc, a grate) placed off to the side.

    Truth lists only the manholes whose circle is fully inside the undistorted image.
    """
    (xlo, xhi), (ylo, yhi) = position_range_m
    dx, dy = rng.uniform(xlo, xhi), rng.uniform(ylo, yhi)
    yaw = rng.uniform(-0.3, 0.3)
    man_xy = (0.0, 0.0)
    # Vehicle behind the manhole by (dx, dy) in its own heading.
    c, s = math.cos(yaw), math.sin(yaw)
    pos = np.array([man_xy[0] - (c * dx - s * dy), man_xy[1] - (s * dx + c * dy), altitude_m])
    T = pose_T_map_optical(renderer.camera_info, pos, yaw)
    diameter = float(rng.uniform(0.6, 0.8))
    ring = float(rng.choice([0.0, 0.06]))
    discs = [GroundDisc(man_xy, diameter, intensity=float(rng.uniform(40, 90)), ring_m=ring, ring_intensity=float(rng.uniform(110, 140)))]
    rects: list[GroundRect] = []
    if distractors:
        side = 1.0 if rng.random() < 0.5 else -1.0
        fwd = np.array([c, s])
        left = np.array([-s, c])
        p1 = man_xy + 1.4 * side * left + rng.uniform(-0.5, 0.5) * fwd
        p2 = man_xy - 2.2 * side * left + rng.uniform(0.5, 1.5) * fwd
        p3 = man_xy + rng.uniform(1.2, 2.0) * fwd + rng.uniform(-0.8, 0.8) * left
        discs.append(GroundDisc(tuple(p1), 0.3, intensity=float(rng.uniform(50, 100))))
        discs.append(GroundDisc(tuple(p2), 1.5, intensity=float(rng.uniform(100, 130))))
        rects.append(GroundRect(tuple(p3), (0.5, 0.3), float(rng.uniform(0, math.pi)), intensity=70.0))
    scene = GroundScene(tuple(discs), tuple(rects), seed=int(rng.integers(0, 1000)))
    frame = renderer.render(scene, T, noise_sigma=noise_sigma, rng=rng)
    ells, cpx, cmap, diams = [], [], [], []
    w, h = renderer.camera_info.width, renderer.camera_info.height
    for disc in discs[:1]:
        for dia in ([disc.diameter_m, disc.diameter_m + 2 * disc.ring_m] if disc.ring_m > 0 else [disc.diameter_m]):
            e, cc = disc_truth(disc.center_xy_m, dia, K_undistorted, T)
            if e.cx_px - e.a_px < 0 or e.cx_px + e.a_px > w or e.cy_px - e.a_px < 0 or e.cy_px + e.a_px > h:
                continue
            ells.append(e)
            cpx.append(cc)
            cmap.append(tuple(disc.center_xy_m))
            diams.append(dia)
    return SynthFrame(frame, T, tuple(ells), tuple(cpx), tuple(cmap), tuple(diams))
