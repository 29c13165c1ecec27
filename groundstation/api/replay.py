"""``/api/replay``: transport controls when the app replays a mission log (404 when live).

Status and events need a viewer token; the controls (play, pause, speed, seek, step) the operator's:
a viewer watches, the operator drives the replay everyone sees."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, Field

from groundstation.api.deps import error_responses, Ctx, Operator, Viewer
from groundstation.replay_api import MAX_SPEED, MIN_SPEED
from groundstation.state import jsonable

router = APIRouter(prefix="/api/replay", tags=["replay"], responses=error_responses(401, 403, 404, 422))


class SpeedBody(BaseModel):
    model_config = {"extra": "forbid"}
    speed: float = Field(ge=MIN_SPEED, le=MAX_SPEED)


class SeekBody(BaseModel):
    model_config = {"extra": "forbid"}
    t_ns: int = Field(ge=0, le=2**63 - 1)


class StepBody(BaseModel):
    model_config = {"extra": "forbid"}
    n_frames: int = Field(1, ge=-10000, le=10000)


def _replay(ctx: Any) -> Any:
    if ctx.replay is None:
        raise HTTPException(404, "not replaying: this ground station is live")
    return ctx.replay


async def _call(ctx: Any, fn: Any, *args: Any) -> dict[str, Any]:
    try:
        await run_in_threadpool(fn, *args)
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from exc
    return jsonable(await run_in_threadpool(ctx.replay.status))


@router.get("/status", summary="Position, range, playing, speed")
async def status(ctx: Ctx, _: Viewer) -> dict[str, Any]:
    return jsonable(await run_in_threadpool(_replay(ctx).status))


@router.get("/events", summary="Events for the timeline")
async def events(ctx: Ctx, _: Viewer) -> dict[str, Any]:
    return {"events": jsonable(await run_in_threadpool(_replay(ctx).events))}


@router.post("/play")
async def play(ctx: Ctx, _: Operator) -> dict[str, Any]:
    return await _call(ctx, _replay(ctx).play)


@router.post("/pause")
async def pause(ctx: Ctx, _: Operator) -> dict[str, Any]:
    return await _call(ctx, _replay(ctx).pause)


@router.post("/speed")
async def speed(body: SpeedBody, ctx: Ctx, _: Operator) -> dict[str, Any]:
    return await _call(ctx, _replay(ctx).set_speed, body.speed)


@router.post("/seek")
async def seek(body: SeekBody, ctx: Ctx, _: Operator) -> dict[str, Any]:
    r = _replay(ctx)
    st = await run_in_threadpool(r.status)
    lo, hi = int(st.get("start_ns", 0)), int(st.get("end_ns", 2**63 - 1))
    if not lo <= body.t_ns <= hi:
        raise HTTPException(422, f"t_ns {body.t_ns} lies outside the log [{lo}, {hi}]")
    return await _call(ctx, r.seek, body.t_ns)


@router.post("/step")
async def step(body: StepBody, ctx: Ctx, _: Operator) -> dict[str, Any]:
    return await _call(ctx, _replay(ctx).step, body.n_frames)
