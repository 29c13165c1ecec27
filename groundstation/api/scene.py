"""The 3D view on the page's port: viser's client build under ``/viser/`` and its websocket relayed
at ``/viser-ws`` (operator token required; the ``viser-v<version>`` subprotocol is passed through).

The page loads the 3D view from another site of the same server when it can (``localhost`` for a page
on ``127.0.0.1`` and the other way round), so the browser runs it in a process of its own: loading
and drawing the 3D scene then never holds up the page's camera. That frame has no cookie: it presents
a 3D ticket (``POST /api/scene/ticket``, operator only), which opens the 3D relay and nothing else."""

from __future__ import annotations

import asyncio
import logging
import secrets
import time
from typing import Any

from fastapi import APIRouter, Request, WebSocket, WebSocketDisconnect

from groundstation.api.deps import Operator

from groundstation.api.live import ws_origin_ok, ws_role
from groundstation.api.security import Role

log = logging.getLogger(__name__)
router = APIRouter(tags=["3d"])
_CLOSING: set[asyncio.Future] = set()
TICKET_LIFETIME_S = 12 * 3600.0  # as long as the login cookie
_TICKETS_KEPT = 64


def _tickets(app: Any) -> dict[str, float]:
    t = getattr(app.state, "scene_tickets", None)
    if t is None:
        t = app.state.scene_tickets = {}
    return t


@router.post("/api/scene/ticket", summary="A ticket that opens the 3D relay (for the 3D view's own frame)")
def scene_ticket(request: Request, _: Operator) -> dict[str, Any]:
    tickets = _tickets(request.app)
    now = time.monotonic()
    for k in [k for k, exp in tickets.items() if exp < now]:
        del tickets[k]
    while len(tickets) >= _TICKETS_KEPT:
        del tickets[next(iter(tickets))]
    ticket = secrets.token_urlsafe(24)
    tickets[ticket] = now + TICKET_LIFETIME_S
    return {"ticket": ticket, "expires_in_s": TICKET_LIFETIME_S}


def _ticket_ok(ws: WebSocket) -> bool:
    presented = ws.query_params.get("ticket")
    if not presented or len(presented) > 128:
        return False
    tickets = _tickets(ws.app)
    for k, exp in list(tickets.items()):
        if secrets.compare_digest(k.encode(), presented.encode()):
            return exp >= time.monotonic()
    return False


@router.websocket("/viser-ws")
async def viser_relay(ws: WebSocket) -> None:
    ctx = ws.app.state.gs
    if ctx.scene is None:
        await ws.close(code=4404, reason="the 3D view is disabled")
        return
    if not ws_origin_ok(ws):
        await ws.close(code=4403, reason="origin not allowed")
        return
    if ws_role(ws) < Role.OPERATOR and not _ticket_ok(ws):
        await ws.close(code=4401, reason="the operator's token is required for the 3D view")
        return
    protos = list(ws.scope.get("subprotocols") or [])
    proto = next((p for p in protos if p.startswith("viser-v")), None)
    if proto is None:
        await ws.close(code=4400, reason="expected a viser-v<version> subprotocol")
        return
    import websockets
    from websockets.asyncio.client import connect

    try:
        upstream = await connect(f"ws://127.0.0.1:{ctx.scene.port}", subprotocols=[proto], max_size=None,
                                 compression=None, open_timeout=15.0, close_timeout=1.0)  # generous: a loaded machine
    except (OSError, websockets.exceptions.WebSocketException, asyncio.TimeoutError) as exc:
        log.warning("3D relay could not reach viser: %s", exc)
        await ws.close(code=1011, reason="the 3D server is not reachable")
        return
    await ws.accept(subprotocol=upstream.subprotocol or proto)

    async def viser_to_browser() -> None:
        try:
            async for data in upstream:
                if isinstance(data, bytes):
                    await ws.send_bytes(data)
                else:
                    await ws.send_text(data)
        except (websockets.exceptions.ConnectionClosed, WebSocketDisconnect, RuntimeError):
            pass
        # viser went away: close the browser's socket, which ends the receive loop below
        try:
            await ws.close(code=1011, reason="the 3D server closed")
        except (RuntimeError, WebSocketDisconnect):
            pass

    pump = asyncio.create_task(viser_to_browser())
    try:
        # The handler's own task reads the browser (so cancellation always reaches it directly).
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                break
            if msg.get("bytes") is not None:
                await upstream.send(msg["bytes"])
            elif msg.get("text") is not None:
                await upstream.send(msg["text"])
    except (websockets.exceptions.ConnectionClosed, WebSocketDisconnect, RuntimeError):
        pass
    finally:
        pump.cancel()
        # Close viser's side in the background: the browser is gone, nobody needs to wait for it.
        closing = asyncio.ensure_future(upstream.close())
        _CLOSING.add(closing)
        closing.add_done_callback(_CLOSING.discard)
