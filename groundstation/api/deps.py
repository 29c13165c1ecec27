"""Shared dependencies of the routers: the app's context, the caller's role, drone lookup."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request, status
from pydantic import BaseModel

from groundstation.api.security import RateLimiter, Role, Tokens, client_key, presented_token
from groundstation.settings import GroundStationSettings
from groundstation.state import GroundStationState
from sewerdrone.settings import check_name
from sewerdrone import messages as m
from sewerdrone.errors import SettingsError

log = logging.getLogger(__name__)


@dataclass
class AppContext:
    """Everything one app instance owns (no globals): settings, link, state, replay, 3D scene."""

    settings: GroundStationSettings
    tokens: Tokens
    link: Any
    state: GroundStationState
    replay: Any = None
    scene: Any = None
    limiter: RateLimiter | None = None
    owns_link: bool = False
    closed: bool = False
    extra: dict[str, Any] = field(default_factory=dict)
    recorder: Any = None

    def record(self, drone_id: str, suffix: str, msg: Any) -> None:
        """Write an operator request or its reply into the mission log (when recording)."""
        if self.recorder is not None:
            try:
                self.recorder.write_message(m.key(drone_id, suffix), msg)
            except Exception:  # the log must never fail a command
                log.exception("could not record %s for %s", suffix, drone_id)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self.recorder is not None:
            self.recorder.close()
        self.state.close()
        if self.scene is not None:
            self.scene.close()
        if self.owns_link and self.link is not None:
            self.link.close()


def get_ctx(request: Request) -> AppContext:
    return request.app.state.gs


Ctx = Annotated[AppContext, Depends(get_ctx)]


def caller(request: Request) -> tuple[Role, str]:
    """The caller's role and rate-limit key from the bearer header or the cookie (never ``?token=``:
    only the page's first load and the websockets take the token from the URL)."""
    ctx: AppContext = request.app.state.gs
    tok = presented_token(request.headers, request.cookies)
    return ctx.tokens.role(tok), client_key(tok)


def require_viewer(request: Request) -> Role:
    role, _ = caller(request)
    if role < Role.VIEWER:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "a viewer or operator token is required",
                            headers={"WWW-Authenticate": "Bearer"})
    return role


def require_operator(request: Request) -> str:
    role, key = caller(request)
    if role == Role.NONE:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "the operator's token is required",
                            headers={"WWW-Authenticate": "Bearer"})
    if role < Role.OPERATOR:
        raise HTTPException(status.HTTP_403_FORBIDDEN, "the viewer token is read-only: the operator's token is required")
    return key


Viewer = Annotated[Role, Depends(require_viewer)]
Operator = Annotated[str, Depends(require_operator)]


def known_drone(ctx: AppContext, drone_id: str) -> str:
    """The drone id when the ground station knows it; 404 (unknown) or 422 (not a name) otherwise."""
    try:
        check_name("drone_id", drone_id)
    except SettingsError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT if hasattr(status, "HTTP_422_UNPROCESSABLE_CONTENT")
                            else 422, str(exc)) from exc
    if not ctx.state.known(drone_id):
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            f"unknown drone {drone_id!r}; known: {', '.join(ctx.state.drone_ids()) or 'none yet'}")
    return drone_id


def rate_limit(ctx: AppContext, client: str, kind: str) -> None:
    """429 with ``Retry-After`` when ``client`` sent too many requests of ``kind`` ("commands" or
    "targets"; one token bucket per kind and operator, ``command_rate_per_s``/``command_burst``).
    Callers exempt HOLD and ABORT: the operator must always be able to stop the drone."""
    if ctx.limiter is None:
        return
    if kind == "commands":
        limiter = ctx.limiter
    else:
        limiter = ctx.extra.get(f"limiter:{kind}")
        if limiter is None:
            limiter = ctx.extra.setdefault(f"limiter:{kind}", RateLimiter(ctx.limiter.rate, int(ctx.limiter.burst)))
    ok, wait_s = limiter.allow(client)
    if not ok:
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS,
                            f"too many {kind}: wait {wait_s:.1f} s (HOLD and ABORT are never limited)",
                            headers={"Retry-After": str(max(1, round(wait_s)))})


def refuse_in_replay(ctx: AppContext) -> None:
    if ctx.replay is not None:
        raise HTTPException(status.HTTP_409_CONFLICT, "replaying: commands are disabled")


class ErrorBody(BaseModel):
    detail: str


_ERROR_TEXT = {400: "bad value", 401: "no valid token", 403: "not allowed with this token", 404: "not found",
               409: "replaying: commands are disabled", 422: "invalid request", 429: "rate limit"}


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI entries for the 4xx answers a router gives (each a ``{"detail": message}``)."""
    every = sorted(set(codes) | {400, 422})  # malformed bodies and parameters, on every route
    return {c: {"model": ErrorBody, "description": _ERROR_TEXT.get(c, "error")} for c in every}
