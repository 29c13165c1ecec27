"""``/ws/live?drone=ID``: the live feed of one drone for one browser.

Text messages are JSON (``drones``, ``state``, ``detections``, ``plan``, ``replay``); binary messages
are frames (:func:`groundstation.state.frame_message`: tracking camera and ToF depth as JPEG). Each
browser has its own :class:`LiveFeed` holding the newest item per kind: a slow browser skips frames,
it never delays the link or another browser.

Flow control: a page that answers each tracking frame with ``{"type": "ack"}`` (decoded and drawn, or
dropped) gets at most ``MAX_FRAMES_IN_FLIGHT`` frames ahead of its acks; the newest frame waits here
meanwhile. Without it a busy browser's socket buffers fill with frames it draws seconds late.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from starlette.concurrency import run_in_threadpool

from groundstation.api.security import Role, origin_allowed, presented_token
from groundstation.state import LiveFeed, jsonable
from sewerdrone.settings import SettingsError, check_name

log = logging.getLogger(__name__)
router = APIRouter(tags=["live"])

STATE_MIN_PERIOD_S = 0.2  # 5 states a second: enough for a person, cheap for the camera
TICK_PERIOD_S = 1.0
REPLAY_PERIOD_S = 0.25
MAX_FRAMES_IN_FLIGHT = 2
ACK_LOST_S = 1.0  # no ack for this long: the acks were lost (a reloading page), send again


class _Flow:
    """Tracking frames sent and not yet acknowledged by the page (flow control, see the docstring)."""

    __slots__ = ("acks", "in_flight", "held", "last_sent")

    def __init__(self) -> None:
        self.acks = False  # the page acknowledges frames (else: no flow control)
        self.in_flight = 0
        self.held: bytes | None = None
        self.last_sent = 0.0


def ws_role(ws: WebSocket) -> Role:
    ctx = ws.app.state.gs
    return ctx.tokens.role(presented_token(ws.headers, ws.cookies, ws.query_params))


def ws_origin_ok(ws: WebSocket) -> bool:
    ctx = ws.app.state.gs
    return origin_allowed(ws.headers.get("origin"), ws.headers.get("host"), ctx.settings.cors_origins)


@router.websocket("/ws/live")
async def live(ws: WebSocket) -> None:
    ctx = ws.app.state.gs
    if not ws_origin_ok(ws):
        await ws.close(code=4403, reason="origin not allowed")
        return
    role = ws_role(ws)
    if role < Role.VIEWER:
        await ws.close(code=4401, reason="a viewer or operator token is required")
        return
    drone = ws.query_params.get("drone") or None
    if drone is not None:
        try:
            check_name("drone", drone)
        except SettingsError as exc:
            await ws.close(code=4400, reason=str(exc)[:120])
            return
    else:
        ids = ctx.state.drone_ids()
        drone = ids[0] if len(ids) == 1 else None
    await ws.accept()
    loop = asyncio.get_running_loop()
    feed = LiveFeed(loop, drone)
    await ws.send_text(json.dumps({"type": "hello", "drone": drone, "role": role.name.lower(),
                                   "replay": ctx.replay is not None}))
    ctx.state.add_feed(feed)
    flow = _Flow()
    tasks = [asyncio.create_task(_sender(ws, feed, ctx, flow)), asyncio.create_task(_ticker(feed, ctx))]
    try:
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                break
            # the page sends {"type": "ack"} per tracking frame (may send {"type": "ping"}); anything else is ignored
            text = msg.get("text")
            if text and len(text) < 256 and '"ack"' in text:
                flow.acks = True
                flow.in_flight = max(0, flow.in_flight - 1)
                if flow.held is not None:
                    feed.put("_wake", None)
    except WebSocketDisconnect:
        pass
    finally:
        ctx.state.remove_feed(feed)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)


async def _sender(ws: WebSocket, feed: LiveFeed, ctx: Any, flow: _Flow | None = None) -> None:
    last_state = 0.0
    loop = asyncio.get_running_loop()
    flow = flow or _Flow()
    try:
        while True:
            await feed.wait()
            for kind, item in feed.take():
                if kind == "_wake":
                    continue
                if kind == "tracking":
                    now = time.monotonic()
                    if flow.acks and flow.in_flight >= MAX_FRAMES_IN_FLIGHT and now - flow.last_sent < ACK_LOST_S:
                        flow.held = item  # the page is busy: the newest frame waits (older ones are dropped)
                        continue
                    if now - flow.last_sent >= ACK_LOST_S:
                        flow.in_flight = 0
                    flow.held = None
                    flow.in_flight += 1
                    flow.last_sent = now
                    await ws.send_bytes(item)
                    continue
                if kind == "tof":
                    await ws.send_bytes(item)
                    continue
                if kind == "state":
                    now = time.monotonic()
                    if now - last_state < STATE_MIN_PERIOD_S:
                        delay = STATE_MIN_PERIOD_S - (now - last_state)
                        loop.call_later(delay, feed.put, "state", item)
                        continue
                    last_state = now
                    if hasattr(item, "build"):
                        try:
                            item = item.build()
                        except KeyError:
                            continue
                await ws.send_text(json.dumps(item, separators=(",", ":")))
            if flow.held is not None and (flow.in_flight < MAX_FRAMES_IN_FLIGHT
                                          or time.monotonic() - flow.last_sent >= ACK_LOST_S):
                item, flow.held = flow.held, None
                flow.in_flight = min(flow.in_flight, MAX_FRAMES_IN_FLIGHT - 1) + 1
                flow.last_sent = time.monotonic()
                await ws.send_bytes(item)
    except (WebSocketDisconnect, RuntimeError, ConnectionError):
        return
    except asyncio.CancelledError:
        raise
    except Exception:
        log.exception("live feed sender failed")


async def _ticker(feed: LiveFeed, ctx: Any) -> None:
    """Ages and link state change without messages: refresh them; push the replay position."""
    last_tick = 0.0
    try:
        while True:
            now = time.monotonic()
            if now - last_tick >= TICK_PERIOD_S:
                last_tick = now
                feed.put("drones", ctx.state.drones())
                if feed.drone_id and ctx.state.known(feed.drone_id):
                    feed.put("state", _Lazy(ctx.state, feed.drone_id))
            if ctx.replay is not None:
                try:
                    st = await run_in_threadpool(ctx.replay.status)
                    feed.put("replay", {"type": "replay", "status": jsonable(st)})
                except Exception as exc:
                    feed.put("replay", {"type": "replay", "error": str(exc)})
                await asyncio.sleep(REPLAY_PERIOD_S)
            else:
                await asyncio.sleep(TICK_PERIOD_S)
    except asyncio.CancelledError:
        raise


class _Lazy:
    def __init__(self, state: Any, drone_id: str) -> None:
        self.state, self.drone_id = state, drone_id

    def build(self) -> dict[str, Any]:
        return self.state.snapshot(self.drone_id)
