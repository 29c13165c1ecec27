"""Conics of ellipses, and the homography between the image and a horizontal plane of ``map``.

A conic is the symmetric 3×3 matrix ``C`` with ``x^T C x = 0`` for homogeneous pixels
``x = (u, v, 1)``. The pinhole image of a plane ``z = z0`` is the homography ``H = K [r1 r2 z0·r3 + t]``
(``R, t`` of ``T_optical_map``), so a conic on the plane is ``Q = H^T C H`` and the image of a plane
point ``(X, Y)`` is ``H (X, Y, 1)``. Under perspective the centre of an imaged circle is *not* the
ellipse's centre: it is ``H (X0, Y0, 1)`` with ``(X0, Y0)`` the centre of ``Q`` — equivalently the pole
``C^{-1} l`` of the plane's vanishing line ``l = H^{-T} (0, 0, 1)`` with respect to the image conic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sewerdrone.geometry import invert_transform
from sewerdrone.messages import Ellipse


def ellipse_to_conic(e: Ellipse) -> np.ndarray:
    """The conic (3, 3) of an ellipse, scaled so that ``F = -1`` at unit scale (``det`` sign fixed)."""
    a, b, t = float(e.a_px), float(e.b_px), float(e.angle_rad)
    if not (a > 0 and b > 0):
        raise ValueError(f"ellipse semi-axes must be positive, got a={a}, b={b}")
    c, s = math.cos(t), math.sin(t)
    # (R^T (x - c))^T diag(1/a², 1/b²) (R^T (x - c)) = 1
    M = np.array([[c, -s], [s, c]]) @ np.diag([1 / a**2, 1 / b**2]) @ np.array([[c, s], [-s, c]])
    x0 = np.array([e.cx_px, e.cy_px], dtype=float)
    C = np.empty((3, 3))
    C[:2, :2] = M
    C[:2, 2] = C[2, :2] = -M @ x0
    C[2, 2] = x0 @ M @ x0 - 1.0
    return C


@dataclass(frozen=True)
class ConicEllipse:
    """Centre, semi-axes (``a ≥ b``) and angle of a conic, in the conic's units; falsy with a reason
    when the conic is not a real ellipse."""

    cx: float
    cy: float
    a: float
    b: float
    angle_rad: float
    reason: str = ""

    def __bool__(self) -> bool:
        return not self.reason


def conic_to_ellipse(C: np.ndarray) -> ConicEllipse:
    """Geometric parameters of a conic (3, 3)."""
    C = np.asarray(C, dtype=float)
    if C.shape != (3, 3) or not np.all(np.isfinite(C)):
        raise ValueError(f"C must be a finite (3, 3) matrix, got shape {C.shape}")
    C = (C + C.T) / 2
    if np.trace(C[:2, :2]) < 0:
        C = -C  # make the quadratic part positive so the smaller eigenvalue is the major axis
    M = C[:2, :2]
    det = float(np.linalg.det(M))
    if det <= 1e-18 * max(float(np.abs(M).max()) ** 2, 1e-300):
        return ConicEllipse(math.nan, math.nan, math.nan, math.nan, math.nan, "conic is not an ellipse (hyperbola or parabola)")
    center = np.linalg.solve(M, -C[:2, 2])
    f0 = float(C[2, 2] + C[2, :2] @ center)
    w, v = np.linalg.eigh(M)  # ascending
    with np.errstate(all="ignore"):
        ax = -f0 / w
    if not np.all(ax > 0):
        return ConicEllipse(math.nan, math.nan, math.nan, math.nan, math.nan, "conic is an imaginary ellipse")
    a, b = math.sqrt(ax[0]), math.sqrt(ax[1])  # the smaller eigenvalue carries the major axis
    ang = math.atan2(v[1, 0], v[0, 0])
    ang = (ang + math.pi / 2) % math.pi - math.pi / 2
    return ConicEllipse(float(center[0]), float(center[1]), a, b, ang)


def plane_homography(K: np.ndarray, T_map_optical: np.ndarray, plane_z_m: float = 0.0) -> np.ndarray:
    """``H`` (3, 3) mapping plane points ``(X, Y, 1)`` of ``z = plane_z_m`` in ``map`` to pixels of ``K``."""
    T = invert_transform(np.asarray(T_map_optical, dtype=float))
    R, t = T[:3, :3], T[:3, 3]
    return np.asarray(K, dtype=float) @ np.column_stack((R[:, 0], R[:, 1], plane_z_m * R[:, 2] + t))


def ellipse_from_points(uv: np.ndarray) -> Ellipse:
    """The exact ellipse through many points (N ≥ 5, N, 2) by linear least squares on the conic."""
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    s = max(float(np.abs(uv).max()), 1.0)
    x, y = uv[:, 0] / s, uv[:, 1] / s
    A = np.column_stack((x * x, x * y, y * y, x, y, np.ones_like(x)))
    _, _, vt = np.linalg.svd(A)
    a, b, c, d, e, f = vt[-1]
    C = np.array([[a, b / 2, d / 2], [b / 2, c, e / 2], [d / 2, e / 2, f]])
    S = np.diag([1 / s, 1 / s, 1.0])
    ce = conic_to_ellipse(S @ C @ S)
    if not ce:
        raise ValueError(f"uv: the points do not lie on an ellipse ({ce.reason})")
    return Ellipse(ce.cx, ce.cy, ce.a, ce.b, ce.angle_rad, 1.0)
