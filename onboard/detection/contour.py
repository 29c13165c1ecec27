"""Thesis Algorithm 1 (§4.2.2.1): the OpenCV contour baseline for ellipse detection.

Bilateral filter → Canny → morphological closing with a disk → contours with ≥ 5 points → area range →
rotated-rectangle aspect ratio → ``cv2.fitEllipse``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from onboard.detection.result import EllipseResult, check_gray, normalize_ellipse


@dataclass(frozen=True)
class ContourParams:
    """Tunables of Algorithm 1.

    ``area_px`` is the contour area range in pixels (the thesis set it for 600–800 mm manholes at the
    flight altitude; the metric filter of :mod:`onboard.detection.manhole` is the real size check), and
    ``aspect_ratio`` the range of the rotated rectangle's short/long side ratio.
    """

    bilateral_d: int = 5  # 7 costs 5× the time (OpenCV switches to a slower kernel) for no gain here
    bilateral_sigma_color: float = 50.0
    bilateral_sigma_space: float = 5.0
    canny_low: float = 40.0
    canny_high: float = 120.0
    close_radius_px: int = 2
    min_points: int = 5
    area_px: tuple[float, float] = (300.0, 200_000.0)
    aspect_ratio: tuple[float, float] = (0.25, 1.0)
    min_fill: float = 0.8

    def __post_init__(self) -> None:
        if self.min_points < 5:
            raise ValueError(f"min_points must be ≥ 5 (fitEllipse needs 5), got {self.min_points}")
        if not (0 <= self.area_px[0] < self.area_px[1]):
            raise ValueError(f"area_px must be an increasing (lo, hi) range, got {self.area_px}")
        if not (0 < self.aspect_ratio[0] <= self.aspect_ratio[1] <= 1):
            raise ValueError(f"aspect_ratio must be a range within (0, 1], got {self.aspect_ratio}")
        if self.close_radius_px < 0:
            raise ValueError(f"close_radius_px must be ≥ 0, got {self.close_radius_px}")


def detect_ellipses_contour(gray: np.ndarray, *, params: ContourParams = ContourParams()) -> EllipseResult:
    """Ellipses in a grayscale image by thesis Algorithm 1.

    Parameters
    ----------
    gray : (H, W) uint8
        Undistorted grayscale image.
    params : ContourParams
        Tunables.

    Returns
    -------
    EllipseResult
        Ellipses by decreasing score (the score is the fraction of the fitted ellipse's area the contour
        fills, in [0, 1]); falsy with the reason when none passed.
    """
    import cv2

    gray = check_gray(gray)
    t0 = time.perf_counter()
    blur = cv2.bilateralFilter(gray, params.bilateral_d, params.bilateral_sigma_color, params.bilateral_sigma_space)
    edges = cv2.Canny(blur, params.canny_low, params.canny_high)
    if params.close_radius_px > 0:
        r = params.close_radius_px
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        edges = cv2.morphologyEx(edges, cv2.MORPH_CLOSE, disk)
    contours, _ = cv2.findContours(edges, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    t1 = time.perf_counter()
    found = []
    n_points = n_area = n_aspect = 0
    for c in contours:
        if len(c) < params.min_points:
            continue
        n_points += 1
        area = cv2.contourArea(c)
        if not (params.area_px[0] <= area <= params.area_px[1]):
            continue
        n_area += 1
        (_, _), (w, h), _ = cv2.minAreaRect(c)
        if max(w, h) <= 0:
            continue
        aspect = min(w, h) / max(w, h)
        if not (params.aspect_ratio[0] <= aspect <= params.aspect_ratio[1]):
            continue
        n_aspect += 1
        (cx, cy), (d1, d2), angle_deg = cv2.fitEllipse(c)
        ell_area = math.pi * d1 * d2 / 4.0
        if ell_area <= 0:
            continue
        # How much of the fitted ellipse the contour fills: rejects arcs, corners and zig-zags
        # (an addition to the thesis: without it every closed blob passes).
        fill = area / ell_area
        if fill < params.min_fill or fill > 1.0 / params.min_fill:
            continue
        score = min(fill, 1.0 / fill)
        found.append(normalize_ellipse(cx, cy, d1 / 2.0, d2 / 2.0, math.radians(angle_deg), score))
    # A closed edge ring gives an outer and an inner contour: keep one of each near-identical pair.
    found.sort(key=lambda e: -e.score)
    kept: list = []
    for e in found:
        if not any(_same(e, k) for k in kept):
            kept.append(e)
    t2 = time.perf_counter()
    timings = {"front_end": (t1 - t0) * 1e3, "fit": (t2 - t1) * 1e3}
    if not kept:
        if not contours:
            reason = "no edges in the image"
        elif n_points == 0:
            reason = f"no contour with ≥ {params.min_points} points"
        elif n_area == 0:
            reason = f"no contour with an area in {params.area_px} px²"
        elif n_aspect == 0:
            reason = f"no contour with an aspect ratio in {params.aspect_ratio}"
        else:
            reason = "no contour fills its fitted ellipse"
        return EllipseResult((), reason, timings)
    return EllipseResult(tuple(kept), "", timings)


def _same(e, k, tol: float = 0.1) -> bool:
    size = max(k.b_px, 1.0)
    return (
        math.hypot(e.cx_px - k.cx_px, e.cy_px - k.cy_px) < tol * size + 2.0
        and abs(e.a_px - k.a_px) < tol * k.a_px + 3.0
        and abs(e.b_px - k.b_px) < tol * k.b_px + 3.0
    )
