"""The result every ellipse detector returns, and the input checks they share."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sewerdrone.messages import Ellipse


@dataclass(frozen=True)
class EllipseResult:
    """Ellipses found in one image, best score first; falsy (with ``reason``) when there are none.

    Attributes
    ----------
    ellipses : tuple of Ellipse
        Centre (x right, y down, px), semi-axes ``a_px ≥ b_px``, ``angle_rad`` of the major axis from +x
        towards +y, score in [0, 1].
    reason : str
        Empty when ellipses were found, else why not.
    timings_ms : dict
        Time per stage (for benchmarks), milliseconds.
    """

    ellipses: tuple[Ellipse, ...] = ()
    reason: str = ""
    timings_ms: dict = field(default_factory=dict, compare=False)

    def __bool__(self) -> bool:
        return len(self.ellipses) > 0

    def __len__(self) -> int:
        return len(self.ellipses)


def check_gray(gray: np.ndarray, name: str = "gray") -> np.ndarray:
    """Validate a mono8 image (H, W) uint8; ValueError naming ``name`` otherwise."""
    if not isinstance(gray, np.ndarray):
        raise ValueError(f"{name} must be a numpy array (H, W) uint8, got {type(gray).__name__}")
    if gray.ndim != 2:
        raise ValueError(f"{name} must be 2-D (H, W) uint8, got shape {gray.shape}")
    if gray.dtype != np.uint8:
        raise ValueError(f"{name} must have dtype uint8, got {gray.dtype}")
    if gray.shape[0] < 8 or gray.shape[1] < 8:
        raise ValueError(f"{name} must be at least 8×8 pixels, got shape {gray.shape}")
    return np.ascontiguousarray(gray)


def normalize_ellipse(cx: float, cy: float, a: float, b: float, angle_rad: float, score: float = 0.0) -> Ellipse:
    """An :class:`Ellipse` with ``a ≥ b`` and the angle wrapped to [-π/2, π/2)."""
    if b > a:
        a, b = b, a
        angle_rad += np.pi / 2
    angle_rad = (angle_rad + np.pi / 2) % np.pi - np.pi / 2
    return Ellipse(float(cx), float(cy), float(a), float(b), float(angle_rad), float(score))
