"""A drone's state as the page shows it: the JSON of ``GET /api/drones/{id}/state`` and of the
websocket's ``state`` messages, built from one :class:`groundstation.state.DroneData`.

Pure functions of the data and the time; the caller holds the state's lock while they read.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sewerdrone import messages as m
from groundstation.wire import jsonable


def lateral_json(d: Any) -> dict | None:
    """The live lateral deviation by the one definition of :mod:`sewerdrone.metrics`: the vehicle from the
    ToF-fitted axis (the page has no truth of the shaft), with the reference it is measured from."""
    from sewerdrone.metrics import lateral_deviation

    sh, vs = d.shaft, d.vehicle
    if sh is None or vs is None or not getattr(sh, "ok", False):
        return None
    dev, ref = lateral_deviation(np.asarray(vs.position_m[:2], dtype=float), fitted_axis_xy_m=tuple(sh.axis_xy_m))
    return {"deviation_m": round(float(dev[0]), 4), "reference": ref}


def detections_json(drone_id: str, msg: m.Detections) -> dict[str, Any]:
    """The websocket's ``detections`` message."""
    return {"type": "detections", "drone": drone_id, "stamp": str(msg.header.stamp_ns), "data": jsonable(msg)}


def mission_summary(d: Any, now: float, *, report_url: str | None, report_reason: str) -> dict[str, Any]:
    """The mission so far: outcome, depth reached below the street, deviations, report link."""
    S = m.MissionStateName
    aborted = [x for x in d.deviations if x["state"] in (S.ABORT.value, S.FAILSAFE.value)]
    if aborted:
        outcome, ok = f"{aborted[-1]['state'].lower()}: {aborted[-1]['reason']}", False
    elif d.reached_bottom:
        outcome, ok = "inspection done: reached the bottom of the shaft and climbed out", True
    elif d.mission is not None and d.mission.state == S.LANDED:
        outcome, ok = f"landed without reaching the bottom: {d.mission.reason}", False
    else:
        outcome, ok = "in progress", None
    depth = None if d.min_z_m is None else round(max(0.0, -d.min_z_m), 3)
    return {"outcome": outcome, "ok": ok, "depth_reached_m": depth, "reached_bottom": d.reached_bottom,
            "deviations": list(d.deviations[-20:]),
            "duration_s": None if d.mission_start_mono is None else round(now - d.mission_start_mono, 1),
            "report_url": report_url, "report_reason": "" if report_url else report_reason}


def drone_snapshot(d: Any, now: float, *, replay: bool, report_url: str | None, report_reason: str) -> dict[str, Any]:
    """The drone's state as JSON data for the page (``now``: the state's clock, s)."""
    vehicle = jsonable(d.vehicle) if d.vehicle else None
    if vehicle is not None and d.vehicle_mono is not None:
        vehicle["message_age_s"] = round(now - d.vehicle_mono, 3)
        vehicle["heartbeat_age_total_s"] = round(d.vehicle.heartbeat_age_s + (now - d.vehicle_mono), 3)
    health = {}
    for node, h in d.health.items():
        hj = jsonable(h)
        hj["age_s"] = round(now - d.health_mono.get(node, now), 3)
        health[node] = hj
    det = d.latest_detections
    return {
        "type": "state",
        "drone": d.drone_id,
        "replay": replay,
        "link": {
            "alive": d.alive,
            "nodes": sorted(d.alive_tokens),
            "lost_for_s": None if d.lost_at_mono is None else round(now - d.lost_at_mono, 3),
            "last_message_age_s": None if d.last_message_mono is None else round(now - d.last_message_mono, 3),
        },
        "vehicle": vehicle,
        "mission": jsonable(d.mission) if d.mission else None,
        "health": health,
        "streams": {k: {**v.summary(now), "standby": k.endswith(("/image", "/depth")) and k.rsplit("/", 1)[0] in d.standby} for k, v in sorted(d.streams.items())},
        "frame": {"stamp": str(d.frame_stamp_ns), "w": d.frame_size[0], "h": d.frame_size[1],
                  "undistorted": d.frame_undistorted} if d.frame_jpeg else None,
        "detections": {"stamp": str(det.header.stamp_ns), "algorithm": det.algorithm,
                       "candidates": len(det.candidates), "manholes": len(det.manholes),
                       "selected_track_id": det.selected_track_id, "processing_ms": det.processing_ms,
                       "reason": det.reason} if det else None,
        "plan": jsonable(d.plan) if d.plan else None,
        "shaft": jsonable(d.shaft) if d.shaft else None,
        "lateral": lateral_json(d),
        "target": d.target,
        "truth": jsonable(d.truth) if d.truth else None,
        "log": [jsonable(e) for e in list(d.log_events)[-40:]],
        "acks": list(d.acks)[-20:],
        "summary": mission_summary(d, now, report_url=report_url, report_reason=report_reason),
    }
