"""Shared forward models for the detection tests."""

from __future__ import annotations

import math

import numpy as np

from sewerdrone.messages import Ellipse

SHIFT = 4  # cv2 drawing: 4 fractional bits


def draw_ellipse(img: np.ndarray, e: Ellipse, value: int, *, thickness: int = -1, start_deg: float = 0.0, end_deg: float = 360.0) -> np.ndarray:
    """Draw an ellipse (filled or as an arc stroke) with sub-pixel centre and axes, anti-aliased."""
    import cv2

    s = 1 << SHIFT
    cv2.ellipse(
        img,
        (int(round(e.cx_px * s)), int(round(e.cy_px * s))),
        (int(round(e.a_px * s)), int(round(e.b_px * s))),
        math.degrees(e.angle_rad),
        start_deg,
        end_deg,
        int(value),
        thickness,
        cv2.LINE_AA,
        SHIFT,
    )
    return img


def noisy(img: np.ndarray, sigma: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.clip(img.astype(float) + rng.normal(0, sigma, img.shape), 0, 255).astype(np.uint8)


def angle_diff(a: float, b: float) -> float:
    """Difference of two axis angles modulo π."""
    return abs((a - b + math.pi / 2) % math.pi - math.pi / 2)


def best_match(found, truth: Ellipse):
    """The found ellipse nearest to ``truth`` by centre, or None."""
    if not found:
        return None
    return min(found, key=lambda e: math.hypot(e.cx_px - truth.cx_px, e.cy_px - truth.cy_px))


def assert_close(e: Ellipse, truth: Ellipse, *, center_px: float = 1.0, axis_frac: float = 0.03, angle_rad: float = 0.05) -> None:
    assert e is not None, "no ellipse found"
    assert math.hypot(e.cx_px - truth.cx_px, e.cy_px - truth.cy_px) < center_px, (e, truth)
    assert abs(e.a_px - truth.a_px) < axis_frac * truth.a_px + (0.8 if axis_frac else 0.15), (e, truth)
    assert abs(e.b_px - truth.b_px) < axis_frac * truth.b_px + (0.8 if axis_frac else 0.15), (e, truth)
    if truth.b_px < 0.95 * truth.a_px:
        assert angle_diff(e.angle_rad, truth.angle_rad) < angle_rad, (e, truth)
    assert e.a_px >= e.b_px


def render_exact(e: Ellipse, fg: float, bg: float, shape=(480, 640), ss: int = 8) -> np.ndarray:
    """An ellipse rendered by exact area coverage (ss×ss supersampling), float image."""
    h, w = shape
    ys, xs = np.mgrid[0 : h * ss, 0 : w * ss]
    x = (xs + 0.5) / ss - 0.5
    y = (ys + 0.5) / ss - 0.5
    c, s = math.cos(e.angle_rad), math.sin(e.angle_rad)
    u = c * (x - e.cx_px) + s * (y - e.cy_px)
    v = -s * (x - e.cx_px) + c * (y - e.cy_px)
    cov = ((u / e.a_px) ** 2 + (v / e.b_px) ** 2 <= 1).reshape(h, ss, w, ss).mean(axis=(1, 3))
    return bg + (fg - bg) * cov
