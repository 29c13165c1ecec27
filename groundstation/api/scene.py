"""The 3D view on the page's port: viser's client build under ``/viser/`` and its websocket relayed
at ``/viser-ws`` (operator token required; the ``viser-v<version>`` subprotocol is passed through)."""

from __future__ import annotations

import asyncio
import logging
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from groundstation.api.live import ws_origin_ok, ws_role
from groundstation.api.security import Role

log = logging.getLogger(__name__)
router = APIRouter(tags=["3d"])
_CLOSING: set[asyncio.Future] = set()


@router.websocket("/viser-ws")
async def viser_relay(ws: WebSocket) -> None:
    ctx = ws.app.state.gs
    if ctx.scene is None:
        await ws.close(code=4404, reason="the 3D view is disabled")
        return
    if not ws_origin_ok(ws):
        await ws.close(code=4403, reason="origin not allowed")
        return
    if ws_role(ws) < Role.OPERATOR:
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
