"""``POST /api/drones/{id}/targets``: the operator picks a manhole (a clicked pixel or a track id).

The request goes to the drone as a :class:`TargetRequest` (Zenoh request/reply); the drone decides
and answers accepted (with the goal in ``map``) or rejected with a reason. A click on empty ground
is the drone's to reject: the ground station never turns a click into motion on its own.
"""

from __future__ import annotations

import math
import time
import uuid

from fastapi import APIRouter, HTTPException
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, Field, field_validator, model_validator

from groundstation.api.deps import error_responses, Ctx, Operator, known_drone, rate_limit, refuse_in_replay
from groundstation.state import jsonable
from sewerdrone import messages as m
from sewerdrone.errors import LinkError, LinkTimeout, NoReply

router = APIRouter(prefix="/api/drones", tags=["targets"], responses=error_responses(401, 403, 404, 409, 422, 429))


class TargetBody(BaseModel):
    """A clicked pixel ``pixel_uv`` = (u, v) in the undistorted tracking image of the frame
    ``image_stamp_ns`` (a string is fine: JavaScript cannot hold ns stamps as numbers), or a
    ``track_id`` > 0."""

    model_config = {"extra": "forbid"}
    track_id: int = Field(0, ge=0, le=2**31 - 1)
    pixel_uv: tuple[float, float] | None = None
    image_stamp_ns: int = Field(0, ge=0, le=2**63 - 1)

    @field_validator("pixel_uv")
    @classmethod
    def _finite(cls, v: tuple[float, float] | None) -> tuple[float, float] | None:
        if v is not None and not all(math.isfinite(x) and -1e5 < x < 1e5 for x in v):
            raise ValueError("pixel_uv must be two finite numbers")
        return v

    @model_validator(mode="after")
    def _one_of(self) -> "TargetBody":
        if self.track_id == 0 and self.pixel_uv is None:
            raise ValueError("give pixel_uv (a clicked pixel) or track_id > 0")
        return self


class TargetResult(BaseModel):
    drone_id: str
    request_id: str
    delivered: bool = Field(description="False when the drone did not answer (timeout or link error)")
    accepted: bool
    reason: str
    track_id: int = 0
    goal_m: tuple[float, float, float] | None = None
    rtt_ms: float


@router.post("/{drone_id}/targets", response_model=TargetResult,
             summary="Ask the drone to inspect a manhole (reply: accepted with its goal, or rejected with a reason)",
             responses={401: {"description": "no operator token"}, 404: {"description": "unknown drone"},
                        409: {"description": "replaying"}, 422: {"description": "bad body or pixel off the image"},
                        429: {"description": "rate limit"}})
async def request_target(drone_id: str, body: TargetBody, ctx: Ctx, client: Operator) -> TargetResult:
    refuse_in_replay(ctx)
    known_drone(ctx, drone_id)
    rate_limit(ctx, client, "targets")  # as commands: a flood of clicks must not flood the drone
    if body.pixel_uv is not None:
        with ctx.state.locked():
            d = ctx.state.data(drone_id)
            w, h = d.frame_size if d is not None else (0, 0)
        u, v = body.pixel_uv
        if w and h and not (0 <= u < w and 0 <= v < h):
            raise HTTPException(422, f"pixel_uv ({u:.1f}, {v:.1f}) lies outside the {w}×{h} image")
    req = m.TargetRequest(request_id=uuid.uuid4().hex, operator="operator", track_id=body.track_id,
                          pixel_uv=body.pixel_uv, image_stamp_ns=body.image_stamp_ns)
    ctx.record(drone_id, m.Keys.OPERATOR_TARGET, req)
    t0 = time.perf_counter()
    timeout = ctx.settings.request_timeout_s
    delivered, reply = True, None
    try:
        reply = await run_in_threadpool(ctx.link.request, m.key(drone_id, m.Keys.TARGET), req, timeout_s=timeout)
        reason_if_bad = None if isinstance(reply, m.TargetReply) else f"unexpected reply type {type(reply).__name__}"
    except NoReply:
        delivered, reason_if_bad = False, (f"no reply from {drone_id}: nothing answers there, or the router refused the "
                                           "request (in a fleet a ground station may command only the drones its "
                                           "certificate allows)")
    except LinkTimeout:
        delivered, reason_if_bad = False, f"no reply from {drone_id} within {timeout:.1f} s"
    except LinkError as exc:
        delivered, reason_if_bad = False, f"link error: {exc}"
    rtt_ms = (time.perf_counter() - t0) * 1000.0
    if reason_if_bad is not None:
        reply = m.TargetReply(request_id=req.request_id, accepted=False, reason=reason_if_bad, track_id=body.track_id)
    ctx.state.record_reply(drone_id, reply, request={"kind": "target", **jsonable(body.model_dump())})
    ctx.record(drone_id, m.Keys.OPERATOR_TARGET_REPLY, reply)
    return TargetResult(drone_id=drone_id, request_id=req.request_id, delivered=delivered, accepted=reply.accepted,
                        reason=reply.reason, track_id=reply.track_id, goal_m=reply.goal_m, rtt_ms=round(rtt_ms, 3))
