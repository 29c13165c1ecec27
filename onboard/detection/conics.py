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

from sewerdrone.messages import Ellipse


def ellipse_to_conic(e: Ellipse) -> np.ndarray:
    """The conic (3, 3) of an ellipse, scaled so that ``F = -1`` at unit scale (``det`` sign fixed)."""
    A, B, C, D, E, F = ellipse_coefficients(e)
    return np.array([[A, B, D], [B, C, E], [D, E, F]])


def ellipse_coefficients(e: Ellipse) -> tuple[float, float, float, float, float, float]:
    """:func:`ellipse_to_conic`'s conic as its six coefficients ``(A, B, C, D, E, F)`` of the matrix
    ``[[A, B, D], [B, C, E], [D, E, F]]``, in plain floats (a frame's candidates are a few: scalar
    arithmetic is cheaper than NumPy's per-call overhead)."""
    a, b, t = float(e.a_px), float(e.b_px), float(e.angle_rad)
    if not (a > 0 and b > 0):
        raise ValueError(f"ellipse semi-axes must be positive, got a={a}, b={b}")
    x0, y0 = float(e.cx_px), float(e.cy_px)
    c, s = math.cos(t), math.sin(t)
    ia, ib = 1.0 / (a * a), 1.0 / (b * b)
    # M = R diag(1/a², 1/b²) R^T: (R^T (x - c))^T diag(1/a², 1/b²) (R^T (x - c)) = 1
    m00, m01, m11 = c * c * ia + s * s * ib, c * s * (ia - ib), s * s * ia + c * c * ib
    mx, my = m00 * x0 + m01 * y0, m01 * x0 + m11 * y0  # M x0
    return m00, m01, m11, -mx, -my, x0 * mx + y0 * my - 1.0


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
    (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = C.tolist()
    return coefficients_to_ellipse((c00, (c01 + c10) / 2, c11, (c02 + c20) / 2, (c12 + c21) / 2, c22))


def coefficients_to_ellipse(coefficients: tuple[float, float, float, float, float, float]) -> ConicEllipse:
    """:func:`conic_to_ellipse` of a symmetric conic given by its six finite coefficients ``(A, B, C, D,
    E, F)`` (see :func:`ellipse_coefficients`), in closed form: the quadratic part's eigenvalues are
    ``(A + C)/2 ± hypot((A − C)/2, B)``, its larger one's eigenvector at ``atan2(2B, A − C)/2``."""
    A, B, C, D, E, F = coefficients
    if A + C < 0:  # make the quadratic part positive so the smaller eigenvalue is the major axis
        A, B, C, D, E, F = -A, -B, -C, -D, -E, -F
    det = A * C - B * B
    m = max(abs(A), abs(B), abs(C))
    if det <= 1e-18 * max(m * m, 1e-300):
        return ConicEllipse(math.nan, math.nan, math.nan, math.nan, math.nan, "conic is not an ellipse (hyperbola or parabola)")
    x0, y0 = (B * E - C * D) / det, (B * D - A * E) / det  # centre: −M⁻¹ (D, E)
    # the conic's value at the centre, as the whole quadratic (stationary there: an error in the centre
    # does not enter to first order, as it does in the shorter F + D·x0 + E·y0 of a flat conic)
    f0 = x0 * (A * x0 + 2 * (B * y0 + D)) + y0 * (C * y0 + 2 * E) + F
    w_large = (A + C) / 2 + math.hypot((A - C) / 2, B)
    w_small = det / w_large  # from the product, not the difference: no cancellation for a flat conic
    if not (-f0 / w_small > 0 and -f0 / w_large > 0):
        return ConicEllipse(math.nan, math.nan, math.nan, math.nan, math.nan, "conic is an imaginary ellipse")
    ang = math.atan2(2 * B, A - C) / 2 + math.pi / 2  # the major axis: the smaller eigenvalue's direction
    ang = (ang + math.pi / 2) % math.pi - math.pi / 2
    return ConicEllipse(x0, y0, math.sqrt(-f0 / w_small), math.sqrt(-f0 / w_large), ang)


def plane_homography(K: np.ndarray, T_map_optical: np.ndarray, plane_z_m: float = 0.0) -> np.ndarray:
    """``H`` (3, 3) mapping plane points ``(X, Y, 1)`` of ``z = plane_z_m`` in ``map`` to pixels of ``K``:
    ``K [r1 r2 z0·r3 + t]`` with ``R = R_map_opticalᵀ`` and ``t = −R t_map_optical`` (in plain floats:
    per frame, NumPy's small-array calls cost more than the arithmetic)."""
    T = np.asarray(T_map_optical, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_map_optical must be a finite (4, 4) homogeneous transform, got shape {T.shape}")
    Km = np.asarray(K, dtype=float)
    if Km.shape != (3, 3):
        raise ValueError(f"K must be a (3, 3) camera matrix, got shape {Km.shape}")
    (r00, r01, r02, tx), (r10, r11, r12, ty), (r20, r21, r22, tz), _ = T.tolist()
    z = float(plane_z_m)
    # the columns r1, r2 of T_optical_map's rotation are the rows of T_map_optical's; its translation −Rᵀ t
    cols = ((r00, r01, r02), (r10, r11, r12),
            (z * r20 - (r00 * tx + r10 * ty + r20 * tz), z * r21 - (r01 * tx + r11 * ty + r21 * tz),
             z * r22 - (r02 * tx + r12 * ty + r22 * tz)))
    return np.array([[k0 * c[0] + k1 * c[1] + k2 * c[2] for c in cols] for k0, k1, k2 in Km.tolist()])


def conic_through(H: tuple, coefficients: tuple[float, float, float, float, float, float]) -> tuple[float, float, float, float, float, float]:
    """The conic ``H^T C H`` (six coefficients, scaled so the largest magnitude is 1) of the conic ``C``
    (six coefficients) through the homography ``H`` (3 rows of 3 floats): an image conic carried onto
    the plane of :func:`plane_homography`."""
    A, B, C, D, E, F = coefficients
    (h00, h01, h02), (h10, h11, h12), (h20, h21, h22) = H
    # CH = C H (row by row), then Q_ij = Σ_k H_ki (CH)_kj for the upper triangle
    a0, a1, a2 = A * h00 + B * h10 + D * h20, A * h01 + B * h11 + D * h21, A * h02 + B * h12 + D * h22
    b0, b1, b2 = B * h00 + C * h10 + E * h20, B * h01 + C * h11 + E * h21, B * h02 + C * h12 + E * h22
    d0, d1, d2 = D * h00 + E * h10 + F * h20, D * h01 + E * h11 + F * h21, D * h02 + E * h12 + F * h22
    q = (h00 * a0 + h10 * b0 + h20 * d0, h00 * a1 + h10 * b1 + h20 * d1, h01 * a1 + h11 * b1 + h21 * d1,
         h00 * a2 + h10 * b2 + h20 * d2, h01 * a2 + h11 * b2 + h21 * d2, h02 * a2 + h12 * b2 + h22 * d2)
    scale = max(abs(q[0]), abs(q[1]), abs(q[2]), abs(q[3]), abs(q[4]), abs(q[5]), 1e-300)
    return (q[0] / scale, q[1] / scale, q[2] / scale, q[3] / scale, q[4] / scale, q[5] / scale)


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
