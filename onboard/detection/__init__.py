"""Phase 1 perception: undistortion, ellipse detection (contour baseline and AAMED), the metric manhole
filter with the true circle centre, tracking across frames, and the operator's target.

Public entry points (imported lazily so that ``import onboard.detection`` stays light for the CLI):

* :func:`detect_manholes` (``onboard.detection.manhole``): one raw fisheye frame → manholes.
* :func:`onboard.detection.aamed.detect_ellipses` and
  :func:`onboard.detection.contour.detect_ellipses_contour`: ellipse detectors on a grayscale image.
* :class:`ManholeTracker`, :func:`resolve_target`, :class:`DetectionNode`, :class:`Undistorter`.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "detect_manholes": "onboard.detection.manhole",
    "ManholeResult": "onboard.detection.manhole",
    "ManholeParams": "onboard.detection.manhole",
    "Undistorter": "onboard.detection.undistort",
    "EllipseResult": "onboard.detection.result",
    "ManholeTracker": "onboard.detection.tracking",
    "TrackerParams": "onboard.detection.tracking",
    "resolve_target": "onboard.detection.target",
    "DetectionNode": "onboard.detection.node",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'onboard.detection' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
