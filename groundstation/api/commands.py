"""``POST /api/drones/{id}/commands``: take off, start descent, hold, resume, abort, land.

Each becomes a :class:`Command` sent as a Zenoh request; the drone's :class:`CommandAck` is the
answer. Commands are rate-limited per operator except HOLD and ABORT, which always go through.
"""

from __future__ import annotations

import time
import uuid

from fastapi import APIRouter
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, Field

from groundstation.api.deps import error_responses, Ctx, Operator, known_drone, rate_limit, refuse_in_replay
from sewerdrone import messages as m
from sewerdrone.errors import LinkError, LinkTimeout, NoReply

router = APIRouter(prefix="/api/drones", tags=["commands"], responses=error_responses(401, 403, 404, 409, 422, 429))

#: Never rate-limited: the operator must always be able to stop the drone.
SAFETY_COMMANDS = frozenset({m.CommandName.HOLD, m.CommandName.ABORT})


class CommandBody(BaseModel):
    model_config = {"extra": "forbid"}
    command: m.CommandName = Field(description="takeoff, start_descent, hold, resume, abort or land")


class CommandResult(BaseModel):
    drone_id: str
    request_id: str
    command: m.CommandName
    delivered: bool = Field(description="False when the drone did not answer (timeout or link error)")
    accepted: bool
    reason: str
    state: str | None = None
    rtt_ms: float


@router.post("/{drone_id}/commands", response_model=CommandResult, summary="Send a command; returns the drone's ack",
             responses={401: {"description": "no operator token"}, 404: {"description": "unknown drone"},
                        409: {"description": "replaying"}, 429: {"description": "rate limit"}})
async def send_command(drone_id: str, body: CommandBody, ctx: Ctx, client: Operator) -> CommandResult:
    refuse_in_replay(ctx)
    known_drone(ctx, drone_id)
    if body.command not in SAFETY_COMMANDS:
        rate_limit(ctx, client, "commands")
    cmd = m.Command(request_id=uuid.uuid4().hex, operator="operator", command=body.command)
    ctx.record(drone_id, m.Keys.OPERATOR_COMMAND, cmd)
    t0 = time.perf_counter()
    timeout = ctx.settings.request_timeout_s
    delivered, bad = True, None
    try:
        ack = await run_in_threadpool(ctx.link.request, m.key(drone_id, m.Keys.COMMAND), cmd, timeout_s=timeout)
        if not isinstance(ack, m.CommandAck):
            bad = f"unexpected reply type {type(ack).__name__}"
    except NoReply:
        delivered, bad = False, (f"no reply from {drone_id}: nothing answers there, or the router refused the command "
                                 "(in a fleet a ground station may command only the drones its certificate allows)")
    except LinkTimeout:
        delivered, bad = False, f"no reply from {drone_id} within {timeout:.1f} s"
    except LinkError as exc:
        delivered, bad = False, f"link error: {exc}"
    rtt_ms = (time.perf_counter() - t0) * 1000.0
    if bad is not None:
        with ctx.state.locked():
            d = ctx.state.data(drone_id)
            st = d.mission.state if d is not None and d.mission is not None else m.MissionStateName.IDLE
        ack = m.CommandAck(request_id=cmd.request_id, command=body.command, accepted=False, reason=bad, state=st)
        state_name = None
    else:
        state_name = ack.state.value
    ctx.state.record_reply(drone_id, ack, request={"kind": "command", "command": body.command.value})
    ctx.record(drone_id, m.Keys.OPERATOR_COMMAND_ACK, ack)
    return CommandResult(drone_id=drone_id, request_id=cmd.request_id, command=body.command, delivered=delivered,
                         accepted=ack.accepted, reason=ack.reason, state=state_name, rtt_ms=round(rtt_ms, 3))
