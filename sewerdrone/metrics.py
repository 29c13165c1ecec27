"""One definition of each mission metric, shared by ``sewerdrone evaluate``, the mission report and
the live page.

Lateral deviation in the shaft
    The horizontal distance (m) of the body from the shaft's reference axis, over the samples taken
    while the body is inside the shaft (below the street, within the opening). The reference is the
    *true* axis of the free space when the simulator's truth is at hand (``reference="true axis"``:
    evaluate, a recorded evaluation mission), else the ToF-fitted axis (``"ToF-fitted axis"``: a
    flight log without truth); :func:`lateral_deviation` returns which, and every figure says it.
    Per mission: RMS and maximum (:func:`deviation_stats`).

Over missions
    ``goal_error_p95_m`` (95th percentile of the accepted goal's horizontal distance from the true
    axis), ``lateral_rms_median_m`` (median of the per-mission RMS), ``lateral_max_p99_m`` (99th
    percentile of the per-mission maximum): :func:`summary_metrics`. Missions without a value (no goal,
    never in the shaft) are left out of that figure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

__all__ = [
    "TRUE_AXIS",
    "FITTED_AXIS",
    "DeviationStats",
    "deviation_stats",
    "goal_error_m",
    "lateral_deviation",
    "percentile",
    "summary_metrics",
]

TRUE_AXIS = "true axis"
FITTED_AXIS = "ToF-fitted axis"


@dataclass(frozen=True)
class DeviationStats:
    """RMS and maximum (m) of one mission's in-shaft lateral deviation, its sample count and reference."""

    rms_m: float
    max_m: float
    samples: int
    reference: str

    def __bool__(self) -> bool:
        return self.samples > 0


def lateral_deviation(
    xy_m: np.ndarray, *, true_axis_xy_m: Sequence[float] | None = None, fitted_axis_xy_m: Sequence[float] | None = None,
) -> tuple[np.ndarray, str]:
    """Horizontal distances (N,) in m of the positions ``xy_m`` (N, 2) from the reference axis, and
    which axis: the true one when given, else the ToF-fitted one. ValueError when neither is given."""
    xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
    if true_axis_xy_m is not None:
        axis, ref = true_axis_xy_m, TRUE_AXIS
    elif fitted_axis_xy_m is not None:
        axis, ref = fitted_axis_xy_m, FITTED_AXIS
    else:
        raise ValueError("true_axis_xy_m or fitted_axis_xy_m must be given")
    a = np.asarray(axis, dtype=float).reshape(2)
    return np.hypot(xy[:, 0] - a[0], xy[:, 1] - a[1]), ref


def deviation_stats(dev_m: Iterable[float], reference: str = TRUE_AXIS) -> DeviationStats:
    """RMS and max of in-shaft deviations (m); NaN with 0 samples when there are none."""
    d = np.asarray([v for v in dev_m if v is not None and math.isfinite(v)], dtype=float)
    if not len(d):
        return DeviationStats(math.nan, math.nan, 0, reference)
    return DeviationStats(float(np.sqrt(np.mean(d * d))), float(d.max()), int(len(d)), reference)


def goal_error_m(goal_xy_m: Sequence[float] | None, true_axis_xy_m: Sequence[float]) -> float:
    """Horizontal distance (m) of an accepted goal from the true axis; NaN without a goal."""
    if goal_xy_m is None:
        return math.nan
    g = np.asarray(goal_xy_m, dtype=float)[:2]
    a = np.asarray(true_axis_xy_m, dtype=float)[:2]
    return float(np.hypot(*(g - a)))


def percentile(values: Iterable[float], q: float) -> float:
    """The ``q``-th percentile of the finite values; NaN when there are none."""
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    return float(np.percentile(a, q)) if len(a) else math.nan


def summary_metrics(goal_errors_m: Iterable[float], lateral_rms_m: Iterable[float], lateral_max_m: Iterable[float]) -> dict:
    """The evaluation's figures over missions (see the module docstring)."""
    return {
        "goal_error_p95_m": percentile(goal_errors_m, 95),
        "lateral_rms_median_m": percentile(lateral_rms_m, 50),
        "lateral_max_p99_m": percentile(lateral_max_m, 99),
    }
