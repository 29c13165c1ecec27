"""Turning the operator's choice (a track id or a clicked pixel) into a goal in ``map``."""

from __future__ import annotations

import math
from typing import Protocol, Sequence

import numpy as np

from sewerdrone.messages import Ellipse, TargetReply, TargetRequest


class _TrackLike(Protocol):
    track_id: int
    confirmed: bool
    ellipse: Ellipse
    center_map_m: tuple[float, float, float]


def ellipse_radius(ellipse: Ellipse, uv: tuple[float, float]) -> float:
    """Normalised radius of a pixel w.r.t. an ellipse: < 1 inside, 1 on it, > 1 outside."""
    c, s = math.cos(ellipse.angle_rad), math.sin(ellipse.angle_rad)
    dx, dy = uv[0] - ellipse.cx_px, uv[1] - ellipse.cy_px
    x, y = c * dx + s * dy, -s * dx + c * dy
    return math.hypot(x / max(ellipse.a_px, 1e-9), y / max(ellipse.b_px, 1e-9))


def resolve_target(
    request: TargetRequest,
    tracks: Sequence[_TrackLike],
    *,
    vehicle_position_m: Sequence[float],
    max_distance_m: float,
    geofence_radius_m: float,
    K_undistorted: np.ndarray,
    margin_px: float = 6.0,
) -> TargetReply:
    """Accept or reject the operator's target request.

    Parameters
    ----------
    request : TargetRequest
        By ``track_id`` (> 0), else by ``pixel_uv`` in the undistorted tracking image.
    tracks : sequence of Track or Manhole
        The tracker's tracks; only confirmed ones can be chosen.
    vehicle_position_m : (3,) float
        The vehicle's position in ``map`` now.
    max_distance_m : float
        Largest horizontal distance from the vehicle to the goal.
    geofence_radius_m : float
        The goal must lie within this horizontal radius of the take-off point (the ``map`` origin).
    K_undistorted : (3, 3) float
        Camera matrix of the undistorted image (its size bounds the clicked pixel).
    margin_px : float
        A click this far outside a manhole's ellipse still selects it.

    Returns
    -------
    TargetReply
        Accepted with the track id and the goal (the circle centre on the ground, ``map``), or rejected
        with the reason.
    """
    rid = request.request_id

    def reject(reason: str, track_id: int = 0) -> TargetReply:
        return TargetReply(request_id=rid, accepted=False, reason=reason, track_id=track_id)

    chosen = None
    if request.track_id > 0:
        chosen = next((t for t in tracks if t.track_id == request.track_id), None)
        if chosen is None:
            return reject(f"track {request.track_id} unknown", request.track_id)
        if not chosen.confirmed:
            return reject(f"track {request.track_id} is not confirmed yet", request.track_id)
    elif request.pixel_uv is not None:
        u, v = (float(x) for x in request.pixel_uv)
        K = np.asarray(K_undistorted, dtype=float).reshape(3, 3)
        w, h = 2 * K[0, 2] + 1, 2 * K[1, 2] + 1
        if not (math.isfinite(u) and math.isfinite(v)) or not (0 <= u < w and 0 <= v < h):
            return reject(f"pixel ({u:.0f}, {v:.0f}) is outside the {w:.0f}×{h:.0f} image")
        best, best_r = None, math.inf
        for t in tracks:
            if not t.confirmed:
                continue
            r = ellipse_radius(t.ellipse, (u, v))
            limit = 1.0 + margin_px / max(t.ellipse.b_px, 1.0)
            if r <= limit and r < best_r:
                best, best_r = t, r
        if best is None:
            return reject("no manhole at this pixel")
        chosen = best
    else:
        return reject("the request names no track and no pixel")
    goal = tuple(float(x) for x in chosen.center_map_m)
    if not all(math.isfinite(x) for x in goal):
        return reject(f"track {chosen.track_id} has no position on the ground", chosen.track_id)
    vp = [float(x) for x in vehicle_position_m]
    dist = math.hypot(goal[0] - vp[0], goal[1] - vp[1])
    if dist > max_distance_m:
        return reject(f"goal {dist:.1f} m away exceeds max {max_distance_m:g} m", chosen.track_id)
    if math.hypot(goal[0], goal[1]) > geofence_radius_m:
        return reject(
            f"goal ({goal[0]:.1f}, {goal[1]:.1f}) m is outside the geofence ({geofence_radius_m:g} m around take-off)",
            chosen.track_id,
        )
    return TargetReply(
        request_id=rid,
        accepted=True,
        reason=f"track {chosen.track_id} at ({goal[0]:.2f}, {goal[1]:.2f}) m",
        track_id=chosen.track_id,
        goal_m=goal,
    )
