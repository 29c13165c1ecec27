"""Synthesized test images: the simulator's street with flat markings on it, seen by the tracking
camera that flies, with their exact ground truth.

The detection tests and ``bench detection --synthetic`` need flat discs of any grey with or without
a frame ring and straight-edged patches on a plain street, and the ellipse each disc must give. This
module builds them as a :class:`sim.world.World` whose :class:`~sim.world.DiscMarking` and
:class:`~sim.world.RectMarking` the simulator paints into its street texture (:mod:`sim.textures`);
the frames are the simulator's own (:class:`sim.cameras.TrackingRenderer`, the one renderer of the
tracking camera). The truth comes from the camera model: :func:`disc_truth` is the exact image of a
ground circle in the undistorted (pinhole) image, for the one camera description
(:func:`sewerdrone.cameras.tracking_camera_info`, the calibration the simulator renders with).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from onboard.detection.conics import conic_to_ellipse, plane_homography
from sewerdrone.cameras import tracking_camera_info
from sewerdrone.geometry import T_map_base, matrix_to_quat_wxyz, rot_z
from sewerdrone.messages import CameraInfo, Ellipse
from sim.world import DiscMarking, GroundStyle, RectMarking, World

__all__ = [
    "PLAIN_STREET",
    "MarkedStreet",
    "disc_truth",
    "marked_street",
    "pose_T_map_optical",
    "random_marked_street",
    "tracking_camera_info",  # the core's, re-exported for the tests and bench detection
]

#: A plain street: light asphalt of little texture, no kerbs, lane lines or grass.
PLAIN_STREET = GroundStyle(asphalt_gray=165.0, asphalt_contrast=8.0, curbs_y_m=(), lane_lines_y_m=(), grass_patches=0)


def pose_T_map_optical(camera_info: CameraInfo, position_m, yaw_rad: float = 0.0) -> np.ndarray:
    """``T_map_optical`` of the camera on a level vehicle at ``position_m`` (map) with ``yaw_rad``."""
    wxyz = matrix_to_quat_wxyz(rot_z(yaw_rad))
    return T_map_base(np.asarray(position_m, dtype=float), wxyz) @ camera_info.T_base_optical_matrix()


def marked_street(markings, *, seed: int = 0, ground: GroundStyle = PLAIN_STREET) -> World:
    """A world of no shafts: the street ``ground`` with ``markings`` (DiscMarking, RectMarking)
    painted on it in their order; ``seed`` seeds the street's texture."""
    return World(shafts=(), markings=tuple(markings), seed=int(seed), ground=ground)


@dataclass(frozen=True)
class MarkedStreet:
    """A world of markings and which of its discs are the manholes a detector should find."""

    world: World
    manholes: tuple[DiscMarking, ...]


def random_marked_street(rng: np.random.Generator, *, seed: int = 0) -> MarkedStreet:
    """``bench detection --synthetic``'s scene: a manhole lid (600–800 mm, grey 30–70) at the origin
    in a bright 80 mm frame ring, and distractors 1–3 m ahead within ±3 m: a 0.3 m and a 1.5 m disc
    (grey 60–120) and a 0.5 × 0.3 m patch (grey 90), painted over the lid where they overlap it."""
    lid = DiscMarking((0.0, 0.0), float(rng.uniform(0.6, 0.8)), float(rng.uniform(30, 70)), ring_m=0.08, ring_gray=190.0)
    discs = [DiscMarking((float(rng.uniform(1, 3)), float(rng.uniform(-3, 3))), float(d), float(rng.uniform(60, 120))) for d in (0.3, 1.5)]
    rect = RectMarking((float(rng.uniform(1, 3)), float(rng.uniform(-3, 3))), (0.5, 0.3), 90.0, float(rng.uniform(0, 3)))
    return MarkedStreet(marked_street((rect, lid, *discs), seed=seed), (lid,))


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

