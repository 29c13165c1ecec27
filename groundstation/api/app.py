"""The ground station's web app: ``create_app(settings, *, link=None, replay=None) -> FastAPI``.

Nothing is built at import time: every app owns its link subscriptions, its state, its 3D scene
and its tokens, so tests build as many as they like and swap parts through arguments.

Routes: the page ``/`` (``?token=`` sets the login cookie), ``/login``, ``/ui/*`` (static files),
``/api/session``, ``/api/drones`` (state, frames), ``/api/drones/{id}/targets`` and ``/commands``
(operator token), ``/api/missions``, ``/api/replay/*`` (replay only), ``/ws/live``, the 3D view
``/viser/`` + ``/viser-ws``, OpenAPI at ``/docs``. Bad requests get 4xx with a ``detail`` message.
"""

from __future__ import annotations

import html
import logging
import time
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlencode

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from groundstation.api import commands, drones, live, missions, replay as replay_routes, scene as scene_routes, targets
from groundstation.api.deps import AppContext, caller
from groundstation.api.security import COOKIE, RateLimiter, Role, Tokens
from groundstation.settings import GroundStationSettings
from groundstation.state import GroundStationState
from sewerdrone.errors import DecodeError, SettingsError

log = logging.getLogger(__name__)

UI_DIR = Path(__file__).resolve().parent.parent / "ui"
VERSION = "0.1.0"


def _error_text(exc: RequestValidationError) -> str:
    parts = []
    for e in exc.errors():
        loc = ".".join(str(x) for x in e.get("loc", ()) if x != "body") or "body"
        parts.append(f"{loc}: {e.get('msg', 'invalid')}")
    return "; ".join(parts) or "invalid request"


def create_app(settings: GroundStationSettings, *, link: Any = None, replay: Any = None) -> FastAPI:
    """Build the ground station's app.

    Parameters
    ----------
    settings : GroundStationSettings
        Validated settings; a missing operator token is generated (read it from ``app.state.gs.tokens``).
    link : Link-like or None
        The link to the drones; None opens a :class:`ZenohLink` from ``settings.link`` (closed with the
        app). In replay, a Link-like fed by the log (only ``subscribe``/``watch_liveliness`` are used).
    replay : ReplayControl or None
        Replay controls; with them ``/api/replay/*`` is served and commands and targets get 409.
    """
    if not isinstance(settings, GroundStationSettings):
        raise TypeError(f"settings must be GroundStationSettings, got {type(settings).__name__}")
    settings = settings.with_generated_tokens()
    tokens = Tokens(settings.token, settings.viewer_token)
    owns_link = link is None
    if link is None:
        from sewerdrone.link import ZenohLink

        link = ZenohLink(settings.link)
    scene = None
    try:
        if settings.enable_3d:
            from groundstation.scene3d import Scene3D

            scene = Scene3D(port=settings.viser_port)
        state = GroundStationState(link, drone_ids=settings.drone_ids, replay=replay is not None, scene=scene,
                                   clock=_log_clock(replay))
    except BaseException:
        if scene is not None:
            scene.close()
        if owns_link:
            link.close()
        raise
    ctx = AppContext(settings=settings, tokens=tokens, link=link, state=state, replay=replay, scene=scene,
                     limiter=RateLimiter(settings.command_rate_per_s, settings.command_burst), owns_link=owns_link)
    if settings.record and replay is None:
        ctx.recorder = _start_recorder(settings, link)
    if ctx.recorder is not None or getattr(replay, "path", None):
        state.report_url = "/api/missions/current/report"
    elif replay is not None:
        state.report_reason = "replay: no log file to report on"
    if replay is not None and hasattr(replay, "add_seek_listener"):
        def _on_seek(t_ns: int) -> None:
            paths = {}
            if hasattr(replay, "path_until"):
                for d in state.drone_ids():
                    paths[d] = replay.path_until(d, t_ns)
            state.rewind(paths)

        replay.add_seek_listener(_on_seek)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        try:
            yield
        finally:
            ctx.close()

    app = FastAPI(title="sewerdrone ground station", version=VERSION, lifespan=lifespan,
                  description="The operator's ground station: live camera with overlays, click to inspect, "
                              "commands, health, 3D view. Operator token: `Authorization: Bearer <token>`.")
    app.state.gs = ctx

    app.add_middleware(_ServerTiming)
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=list(settings.cors_origins), allow_credentials=True,
                           allow_methods=["GET", "POST"], allow_headers=["Authorization", "Content-Type"])

    # -- errors: 4xx with a message for anything the client got wrong -------------------------
    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse({"detail": _error_text(exc), "errors": _safe_errors(exc)}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code, headers=getattr(exc, "headers", None))

    @app.exception_handler(SettingsError)
    @app.exception_handler(DecodeError)
    async def _bad_value(request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=400)

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        log.exception("request %s %s failed", request.method, request.url.path)
        return JSONResponse({"detail": f"internal error ({type(exc).__name__}); see the ground station's log"},
                            status_code=500)

    # -- routers --------------------------------------------------------------------------------
    for r in (drones.router, targets.router, commands.router, missions.router, replay_routes.router, live.router,
              scene_routes.router):
        app.include_router(r)

    # -- the page ---------------------------------------------------------------------------------
    def _set_cookie(resp: Response, token: str) -> Response:
        # Secure over HTTPS: the browser then never sends the token over plain HTTP
        resp.set_cookie(COOKIE, token, httponly=True, samesite="strict", path="/", max_age=12 * 3600,
                        secure=settings.tls)
        return resp

    @app.get("/", include_in_schema=False)
    def index(request: Request) -> Response:
        tok = request.query_params.get("token")
        if tok is not None:
            rest = {k: v for k, v in request.query_params.items() if k != "token"}
            target = "/" + ("?" + urlencode(rest) if rest else "")
            if ctx.tokens.role(tok) == Role.NONE:
                return RedirectResponse("/login?error=1", status_code=303)
            return _set_cookie(RedirectResponse(target, status_code=303), tok)
        role, _ = caller(request)
        if role == Role.NONE:
            return RedirectResponse("/login", status_code=303)
        return FileResponse(UI_DIR / "index.html", headers={"Cache-Control": "no-store"})

    @app.get("/login", include_in_schema=False)
    def login_page(request: Request) -> HTMLResponse:
        err = request.query_params.get("error")
        msg = "<p class='err'>That token is not valid.</p>" if err else ""
        return HTMLResponse(_LOGIN_HTML.replace("{msg}", msg))

    @app.post("/login", include_in_schema=False)
    async def login(request: Request) -> Response:
        body = (await request.body())[:4096].decode(errors="replace")
        tok = (parse_qs(body).get("token") or [""])[0].strip()
        if ctx.tokens.role(tok) == Role.NONE:
            return RedirectResponse("/login?error=1", status_code=303)
        return _set_cookie(RedirectResponse("/", status_code=303), tok)

    @app.post("/api/logout", tags=["session"])
    def logout() -> Response:
        resp = JSONResponse({"ok": True})
        resp.delete_cookie(COOKIE, path="/", secure=settings.tls, httponly=True, samesite="strict")
        return resp

    @app.get("/api/session", tags=["session"], summary="Who am I, is this a replay, is the 3D view on")
    def session(request: Request) -> dict[str, Any]:
        role, _ = caller(request)
        return {"role": role.name.lower(), "replay": ctx.replay is not None, "three_d": ctx.scene is not None,
                "viser_version": getattr(ctx.scene, "version", None), "version": VERSION,
                "drones": ctx.state.drone_ids() if role >= Role.VIEWER else [],
                # in a fleet: the drones this ground station may command (None: every one)
                "may_command": None if settings.command_drones is None else
                               (list(settings.command_drones) if role >= Role.VIEWER else [])}

    @app.get("/api/health", tags=["session"], summary="Liveness of the ground station itself")
    def health() -> dict[str, Any]:
        return {"ok": True, "replay": ctx.replay is not None}

    @app.get("/favicon.ico", include_in_schema=False)
    def favicon() -> Response:
        return FileResponse(UI_DIR / "favicon.svg", media_type="image/svg+xml",
                            headers={"Cache-Control": "max-age=86400"})

    app.mount("/ui", StaticFiles(directory=UI_DIR), name="ui")
    if scene is not None:
        from groundstation.scene3d import viser_client_dir

        viser_index = _budgeted_viser_index(viser_client_dir() / "index.html")

        @app.get("/viser/", include_in_schema=False)
        @app.get("/viser/index.html", include_in_schema=False)
        def viser_page() -> HTMLResponse:
            return HTMLResponse(viser_index, headers={"Cache-Control": "no-store"})

        app.mount("/viser", StaticFiles(directory=viser_client_dir(), html=True), name="viser")
    return app


class _ServerTiming:
    """``Server-Timing: app;dur=…`` on every HTTP response: the time from the request reaching the
    application to its response starting (ms). The browser shows it in its network panel and in the
    request's resource timing, which is how ``bench latency`` tells the ground station's own share of a
    click from the transport's."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope.get("type") != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()

        async def timed_send(message: Any) -> None:
            if message.get("type") == "http.response.start":
                dur = (time.perf_counter() - t0) * 1000.0
                message = dict(message)
                message["headers"] = [*message.get("headers", ()), (b"server-timing", f"app;dur={dur:.1f}".encode())]
            await send(message)

        await self.app(scope, receive, timed_send)


def _log_clock(replay: Any) -> Any:
    """In replay, the log's time (ages count in log time and stand still while paused); live, None."""
    if replay is None:
        return None
    if hasattr(replay, "log_time_s"):
        return replay.log_time_s
    return lambda: int(replay.status()["position_ns"]) / 1e9


def _budgeted_viser_index(path: Path) -> str:
    """viser's page with the render budget (``/ui/budget3d.js``) loaded before viser's own code: the
    3D view draws when the scene or the view changes, at most a few frames a second, never starving
    the camera of the same page."""
    text = path.read_text(encoding="utf-8")
    tag = '<script src="/ui/budget3d.js"></script>'
    i = text.find("<head>")
    if i < 0:
        return tag + text
    return text[: i + 6] + tag + text[i + 6 :]


def _start_recorder(settings: GroundStationSettings, link: Any) -> Any:
    """A mission log for this run: ``<log_dir>/mission-<UTC time>.mcap``, fed by the link."""
    import datetime
    from pathlib import Path

    from groundstation.logs.recorder import RECORD_JPEG_QUALITY, MissionRecorder

    directory = Path(settings.log_dir)
    directory.mkdir(parents=True, exist_ok=True)
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    path = directory / f"mission-{stamp}.mcap"
    n = 1
    while path.exists():
        n += 1
        path = directory / f"mission-{stamp}-{n}.mcap"
    recorder = MissionRecorder(path, metadata={"recorded_by": "groundstation", "drones": ",".join(settings.drone_ids)},
                               jpeg_quality=RECORD_JPEG_QUALITY,  # raw tracking frames as JPEG (the recorder says why)
                               # crash safety comes from the 1 s flush; big chunks keep the writer's
                               # in-memory chunk index small (32 KiB chunks grew it ~7 MB a minute)
                               chunk_size=1024 * 1024)
    recorder.attach(link)
    log.info("recording the mission into %s", path)
    return recorder


def _safe_errors(exc: RequestValidationError) -> list[dict[str, Any]]:
    out = []
    for e in exc.errors():
        out.append({"loc": [str(x) for x in e.get("loc", ())], "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))})
    return out


_LOGIN_HTML = """<!doctype html><html><head><meta charset="utf-8"><title>sewerdrone · login</title>
<link rel="stylesheet" href="/ui/style.css"></head><body class="login">
<form method="post" action="/login"><h1>sewerdrone ground station</h1>{msg}
<label>Token <input type="password" name="token" autofocus autocomplete="current-password"></label>
<button type="submit">Open</button>
<p class="hint">The token is printed by <code>sewerdrone groundstation</code> at start (with the page link).</p>
</form></body></html>"""
