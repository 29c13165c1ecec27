"""The drone's airframe: one definition of its size and footprint, read by everything that needs it.

The thesis (§3) gives the drone's outer size: 257.8 mm wide and 217.8 mm high. Its layout is ours:
a quadrotor in X, four 4-inch (101.6 mm) propellers whose discs reach the 257.8 mm square on both
body axes, a centre body 200 mm long (cameras at the front) and 80 mm wide, and four 16 mm arms from
the centre to the motors. The **footprint** is the outline of the union of these parts seen from
above (a polygon in ``base_link`` x–y, FLU: x forward, y left), the **body** the prism of the footprint
over the full height, centred on the body's origin (the position the vehicle reports). On the body
axes it reaches 128.9 mm (half the width); across the diagonals, at the propeller tips, 161.3 mm
(``radius_m``), where a box of the same width would reach 182.3 mm and a 257.8 mm cylinder 128.9 mm.

Users: the simulator's contact check (:meth:`sim.world.World.contacts`, the body with roll, pitch and
yaw against wall, ladder, street and floor), the descent planner's clearance (``radius_m``: the disc
that holds the footprint at any yaw), the evaluation's clearance metric, the ground station's 3D view
and the mission report.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

__all__ = ["AIRFRAME", "Airframe", "strip_gap_m"]


@dataclass(frozen=True)
class Airframe:
    """Size and layout of the drone (metres, ``base_link``: FLU).

    Attributes
    ----------
    width_m : float
        Outer width across the propellers, along both body axes (the thesis: 257.8 mm).
    height_m : float
        Outer height (the thesis: 217.8 mm); the body spans ``±height_m / 2`` about its origin.
    prop_diameter_m : float
        Propeller disc diameter; the discs' centres sit at ``(±a, ±a)`` with
        ``a = width_m / 2 − prop_diameter_m / 2``, so the discs reach the outer width.
    body_length_m, body_width_m : float
        The centre body (a rectangle about the origin, length along x).
    arm_width_m : float
        Width of the arms from the centre to the motors.
    outline_step_m : float
        Largest spacing of the footprint polygon's vertices.
    """

    width_m: float = 0.2578
    height_m: float = 0.2178
    prop_diameter_m: float = 0.1016
    body_length_m: float = 0.20
    body_width_m: float = 0.08
    arm_width_m: float = 0.016
    outline_step_m: float = 0.004

    def __post_init__(self) -> None:
        for name in ("width_m", "height_m", "prop_diameter_m", "body_length_m", "body_width_m", "arm_width_m", "outline_step_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if self.prop_diameter_m >= self.width_m / 2:
            raise ValueError(f"prop_diameter_m must be under half the width ({self.width_m / 2}), got {self.prop_diameter_m}")
        if max(self.body_length_m, self.body_width_m) > self.width_m:
            raise ValueError("body_length_m and body_width_m must not exceed width_m")

    # -- sizes ----------------------------------------------------------------------------------

    @property
    def half_width_m(self) -> float:
        """Half the outer width (m): how far the footprint reaches along a body axis."""
        return self.width_m / 2

    @property
    def half_height_m(self) -> float:
        return self.height_m / 2

    @property
    def motor_xy_m(self) -> np.ndarray:
        """Propeller disc centres (4, 2) in ``base_link`` x–y: front-left, rear-left, rear-right, front-right."""
        a = self.width_m / 2 - self.prop_diameter_m / 2
        return np.array([[a, a], [-a, a], [-a, -a], [a, -a]])

    @cached_property
    def footprint_xy_m(self) -> np.ndarray:
        """The footprint polygon (N, 2) in ``base_link`` x–y, counter-clockwise, not closed.

        The outline of the union of the propeller discs, the centre body and the arms, traced on a
        0.25 mm grid and simplified to within 0.2 mm; vertices at most ``outline_step_m`` apart.
        """
        import cv2

        res = 0.00025
        ext = self.width_m / 2 + 0.004
        n = int(math.ceil(2 * ext / res)) + 1
        mask = np.zeros((n, n), dtype=np.uint8)

        def px(xy) -> tuple[int, int]:  # (col, row) of a point in 16× fixed point: col ~ x, row ~ y
            return int(round((xy[0] + ext) / res * 16)), int(round((xy[1] + ext) / res * 16))

        r_px = int(round(self.prop_diameter_m / 2 / res * 16))
        for c in self.motor_xy_m:
            cv2.circle(mask, px(c), r_px, 255, -1, lineType=cv2.LINE_8, shift=4)
            # the arm: a rectangle from the centre to the motor
            d = c / np.linalg.norm(c)
            nrm = np.array([-d[1], d[0]]) * self.arm_width_m / 2
            quad = np.array([px(p) for p in (nrm, c + nrm, c - nrm, -nrm)], dtype=np.int32)
            cv2.fillPoly(mask, [quad], 255, lineType=cv2.LINE_8, shift=4)
        bl, bw = self.body_length_m / 2, self.body_width_m / 2
        body = np.array([px(p) for p in ((bl, bw), (-bl, bw), (-bl, -bw), (bl, -bw))], dtype=np.int32)
        cv2.fillPoly(mask, [body], 255, lineType=cv2.LINE_8, shift=4)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        outer = max(contours, key=cv2.contourArea)
        simple = cv2.approxPolyDP(outer, 0.0002 / res, True).reshape(-1, 2).astype(float)
        xy = simple * res - ext  # pixel centres → metres (pixel i is centred on i · res − ext)
        # the traced outline runs through the outermost pixel centres: half a pixel inside the edge
        xy += xy / np.maximum(np.linalg.norm(xy, axis=1, keepdims=True), 1e-9) * (res / 2)
        if _signed_area(xy) < 0:
            xy = xy[::-1]
        # densify: no edge longer than outline_step_m
        out = []
        for p, q in zip(xy, np.roll(xy, -1, axis=0)):
            k = max(1, int(math.ceil(float(np.linalg.norm(q - p)) / self.outline_step_m)))
            out.extend(p + (q - p) * (np.arange(k)[:, None] / k))
        poly = np.asarray(out)
        poly.setflags(write=False)
        return poly

    @cached_property
    def parts_xy_m(self) -> tuple[np.ndarray, ...]:
        """The footprint as convex parts (each (M, 2), counter-clockwise, ``base_link`` x–y): the four
        propeller discs (64-gons), the four arms and the centre body; their union is the footprint."""
        ang = np.linspace(0.0, 2.0 * math.pi, 64, endpoint=False)
        circle = np.column_stack((np.cos(ang), np.sin(ang))) * (self.prop_diameter_m / 2)
        parts = [c + circle for c in self.motor_xy_m]
        for c in self.motor_xy_m:
            d = c / np.linalg.norm(c)
            nrm = np.array([-d[1], d[0]]) * self.arm_width_m / 2
            parts.append(np.array([-nrm, c - nrm, c + nrm, nrm]))
        bl, bw = self.body_length_m / 2, self.body_width_m / 2
        parts.append(np.array([[bl, bw], [-bl, bw], [-bl, -bw], [bl, -bw]]))
        return tuple(parts)

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """A triangle mesh of the body in ``base_link``: ``(vertices (V, 3) float32, faces (F, 3) int32)``.

        Top and bottom faces from the convex parts (fans), the sides from the footprint's outline.
        """
        hh = self.half_height_m
        verts: list[np.ndarray] = []
        faces: list[np.ndarray] = []
        n0 = 0
        for part in self.parts_xy_m:
            m = len(part)
            for z, flip in ((hh, False), (-hh, True)):
                verts.append(np.column_stack((part, np.full(m, z))))
                k = np.arange(1, m - 1)
                tri = np.column_stack((np.zeros_like(k), k, k + 1)) + n0
                faces.append(tri[:, ::-1] if flip else tri)
                n0 += m
        fp = self.footprint_xy_m
        n = len(fp)
        verts.append(np.column_stack((fp, np.full(n, -hh))))
        verts.append(np.column_stack((fp, np.full(n, hh))))
        i = np.arange(n)
        j = (i + 1) % n
        b0, t0 = n0 + i, n0 + n + i
        b1, t1 = n0 + j, n0 + n + j
        faces.append(np.column_stack((b0, b1, t1)))
        faces.append(np.column_stack((b0, t1, t0)))
        return np.concatenate(verts).astype(np.float32), np.concatenate(faces).astype(np.int32)

    @cached_property
    def radius_m(self) -> float:
        """Circumradius (m): the farthest the footprint reaches from the body's origin (any yaw)."""
        return float(np.max(np.hypot(self.footprint_xy_m[:, 0], self.footprint_xy_m[:, 1])))

    @property
    def bounding_radius_m(self) -> float:
        """Radius (m) of the sphere about the origin that holds the whole body (any attitude)."""
        return math.hypot(self.radius_m, self.half_height_m)

    # -- the body in the world ------------------------------------------------------------------

    def body_rings_map(self, position_m, orientation_wxyz=(1.0, 0.0, 0.0, 0.0), *, levels: int = 5) -> np.ndarray:
        """The footprint at ``levels`` heights of the body, in ``map`` (L, N, 3).

        Level 0 is the body's bottom face (``z_base = −height_m / 2``), the last its top face; the
        rings between are evenly spaced. ``orientation_wxyz`` is the body's attitude (roll, pitch, yaw).
        """
        from sewerdrone.geometry import quat_wxyz_to_matrix

        if isinstance(levels, bool) or not isinstance(levels, int) or levels < 2:
            raise ValueError(f"levels must be an integer ≥ 2, got {levels!r}")
        p = np.asarray(position_m, dtype=float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"position_m must be 3 finite numbers, got {position_m!r}")
        R = quat_wxyz_to_matrix(orientation_wxyz)
        fp = self.footprint_xy_m
        zs = np.linspace(-self.half_height_m, self.half_height_m, levels)
        flat = fp @ R[:, :2].T  # (N, 3): the footprint's points rotated
        up = R[:, 2]
        return p[None, None, :] + flat[None, :, :] + zs[:, None, None] * up[None, None, :]


def _signed_area(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def strip_gap_m(poly_xy: np.ndarray, inner_m: float, half_width_m: float, *, distance: bool = True) -> float:
    """Signed gap (m) between closed polygons and the half-strip ``{x ≥ inner_m, |y| ≤ half_width_m}``.

    Used for the body against a ladder (x: radial from the shaft axis, y: tangential). Positive: the
    distance between them; ≤ 0: they overlap (minus the deepest vertex's depth inside the strip; 0 when
    only edges cross it).

    Parameters
    ----------
    poly_xy : (N, 2) or (L, N, 2) float
        A polygon's vertices (either orientation) in the strip's frame, or L polygons (the least gap
        of them is returned).
    inner_m, half_width_m : float
    distance : bool
        False: when apart, return ``inf`` instead of the distance (an overlap test only, cheaper).
    """
    P = np.asarray(poly_xy, dtype=float)
    if P.ndim == 2:
        P = P[None]
    if P.ndim != 3 or P.shape[2] != 2 or P.shape[1] < 3:
        raise ValueError(f"poly_xy must have shape (N ≥ 3, 2) or (L, N ≥ 3, 2), got {np.shape(poly_xy)}")
    hw = float(half_width_m)
    x, y = P[..., 0], P[..., 1]
    inside = (x >= inner_m) & (np.abs(y) <= hw)
    if inside.any():
        depth = np.minimum(x[inside] - inner_m, hw - np.abs(y[inside]))
        return -float(depth.max())
    d = np.roll(P, -1, axis=1) - P
    # Liang–Barsky: does an edge p + t d, t ∈ [0, 1], enter the strip?
    t0 = np.zeros(x.shape)
    t1 = np.ones(x.shape)
    ok = np.ones(x.shape, dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        for pk, qk in ((-d[..., 0], x - inner_m), (d[..., 1], hw - y), (-d[..., 1], hw + y)):
            par = pk == 0
            ok &= ~(par & (qk < 0))
            r = qk / pk
            np.maximum(t0, r, out=t0, where=~par & (pk < 0))
            np.minimum(t1, r, out=t1, where=~par & (pk > 0))
    if np.any(ok & (t0 <= t1)):
        return 0.0
    if not distance:
        return math.inf
    # apart: the distance is attained at a vertex of one of them (the polygons', or a strip corner)
    best = float(np.min(np.hypot(np.maximum(inner_m - x, 0.0), np.maximum(np.abs(y) - hw, 0.0))))
    dd = np.maximum(d[..., 0] ** 2 + d[..., 1] ** 2, 1e-18)
    for cy in (-hw, hw):
        ex, ey = inner_m - x, cy - y
        t = np.clip((ex * d[..., 0] + ey * d[..., 1]) / dd, 0.0, 1.0)
        best = min(best, float(np.min(np.hypot(ex - t * d[..., 0], ey - t * d[..., 1]))))
    return best


#: The drone of the thesis.
AIRFRAME = Airframe()
