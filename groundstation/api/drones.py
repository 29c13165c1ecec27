"""``/api/drones``: the drones found on the link and their latest state."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Response

from groundstation.api.deps import error_responses, Ctx, Viewer, known_drone
from groundstation.state import jsonable

router = APIRouter(prefix="/api/drones", tags=["drones"], responses=error_responses(401, 404, 422))


@router.get("", summary="Drones on the link (liveliness) or configured")
def list_drones(ctx: Ctx, _: Viewer) -> dict[str, Any]:
    return {"drones": ctx.state.drones()["drones"]}


@router.get("/{drone_id}/state", summary="Latest state of one drone (vehicle, mission, health, streams, acks)")
def drone_state(drone_id: str, ctx: Ctx, _: Viewer) -> dict[str, Any]:
    return ctx.state.snapshot(known_drone(ctx, drone_id))


@router.get("/{drone_id}/frame.jpg", summary="Latest undistorted tracking frame (JPEG)",
            responses={200: {"content": {"image/jpeg": {}}}})
def drone_frame(drone_id: str, ctx: Ctx, _: Viewer) -> Response:
    f = ctx.state.latest_frame(known_drone(ctx, drone_id))
    if f is None:
        raise HTTPException(404, f"no tracking frame from {drone_id} yet")
    return Response(f[0], media_type="image/jpeg", headers={"X-Stamp-Ns": str(f[1]), "Cache-Control": "no-store"})


@router.get("/{drone_id}/tof.jpg", summary="Latest ToF depth image, colourised (JPEG)",
            responses={200: {"content": {"image/jpeg": {}}}})
def drone_tof(drone_id: str, ctx: Ctx, _: Viewer) -> Response:
    f = ctx.state.latest_tof(known_drone(ctx, drone_id))
    if f is None:
        raise HTTPException(404, f"no ToF frame from {drone_id} yet")
    return Response(f[0], media_type="image/jpeg", headers={"X-Stamp-Ns": str(f[1]), "Cache-Control": "no-store"})


@router.get("/{drone_id}/detections/{stamp_ns}", summary="The detections of one tracking frame (by its stamp)")
def drone_detections(drone_id: str, stamp_ns: int, ctx: Ctx, _: Viewer) -> dict[str, Any]:
    det = ctx.state.detections_for(known_drone(ctx, drone_id), stamp_ns)
    if det is None:
        raise HTTPException(404, f"no detections of {drone_id} with stamp {stamp_ns} (only the last 64 are kept)")
    return jsonable(det)
