"""The link between the parts: publish/subscribe, request/reply and liveliness over Zenoh.

Nodes take a :class:`Link` (httpx-style transport injection): :class:`ZenohLink` in the product,
:class:`InMemoryLink` in unit tests. Payloads are messages of :mod:`sewerdrone.messages`; a payload
that does not decode is logged and counted (``decode_errors``), never raised into the node.

Callbacks run on the link's threads (Zenoh's): they must not block. Hand work to your own thread or
event loop.
"""

from __future__ import annotations

import fnmatch
import functools
import json
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

from sewerdrone import messages
from sewerdrone.errors import DecodeError, LinkError, LinkTimeout, NoReply, SettingsError
from sewerdrone.settings import LinkSettings

log = logging.getLogger(__name__)

MessageCallback = Callable[[str, Any], None]
QueryHandler = Callable[[str, Any], Any]
LivelinessCallback = Callable[[str, bool], None]


class Handle(Protocol):
    def close(self) -> None: ...


class Link(Protocol):
    """What nodes need from the transport."""

    decode_errors: int

    def publish(self, key_expr: str, msg: Any, *, video: bool = False) -> None:
        """Publish ``msg``; ``video`` marks latest-frame-wins data (dropped when congested)."""

    def subscribe(self, key_expr: str, callback: MessageCallback) -> Handle:
        """Call ``callback(key, message)`` for every decoded message on ``key_expr`` (wildcards ok)."""

    def declare_queryable(self, key_expr: str, handler: QueryHandler) -> Handle:
        """Answer requests on ``key_expr``: ``handler(key, request) -> reply message``."""

    def request(self, key_expr: str, msg: Any, *, timeout_s: float = 1.0) -> Any:
        """Send ``msg`` to the queryable on ``key_expr`` and return its reply; LinkTimeout if none."""

    def declare_token(self, key_expr: str) -> Handle:
        """Hold a liveliness token until the handle is closed (or the process dies)."""

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Handle:
        """``callback(key, alive)`` for tokens matching ``key_expr``, current ones included."""

    def close(self) -> None: ...


def _decode_or_log(link: Any, key_expr: str, payload: bytes) -> Any | None:
    try:
        return messages.decode(payload)
    except DecodeError as exc:
        link.decode_errors += 1
        log.warning("dropped a payload on %s: %s", key_expr, exc)
        return None


def _safe_call(fn: Callable, *args: Any) -> Any:
    try:
        return fn(*args)
    except Exception:  # a callback's failure must never kill the link's thread
        log.exception("callback %r failed", getattr(fn, "__qualname__", fn))
        return None


# ---------------------------------------------------------------------------------------------
# Zenoh
# ---------------------------------------------------------------------------------------------


def zenoh_config(settings: LinkSettings, *, listen: list[str] | None = None) -> Any:
    """A ``zenoh.Config`` from validated settings (multicast scouting off, explicit endpoints)."""
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(settings.mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("transport/link/tx/lease", str(int(settings.lease_ms)))
    cfg.insert_json5("transport/link/tx/keep_alive", "4")
    endpoints = settings.listen if listen is None else listen
    if settings.mode != "client":
        from sewerdrone.secure import check_authenticated_endpoints

        check_authenticated_endpoints(settings.extra_config, endpoints)
        cfg.insert_json5("listen/endpoints", json.dumps(list(endpoints)))
    cfg.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    for path, value in settings.extra_config.items():
        cfg.insert_json5(path, json.dumps(value))
    return cfg


class ZenohLink:
    """:class:`Link` on a real Zenoh session.

    In peer mode the first process on the machine listens on the rendezvous endpoint
    (``settings.listen``); when it is taken, this process listens on an ephemeral port and connects
    to it, and Zenoh's gossip connects the peers to each other.

    Authentication: with ``settings.extra_config`` from :func:`sewerdrone.secure.client_tls_config`
    (``SEWERDRONE_TLS_DIR``) every link is mutual TLS, in peer mode on loopback too (``tls/127.0.0.1:P``
    endpoints; a ``tcp/`` listener beside it is refused); a process without a certificate of that CA
    cannot join. Without it, any local process may connect to the peers' TCP ports.
    """

    def __init__(self, settings: LinkSettings) -> None:
        import zenoh

        self.settings = settings
        self.decode_errors = 0
        self._zenoh = zenoh
        self._lock = threading.Lock()
        self._publishers: dict[tuple[str, bool], Any] = {}
        self._handles: list[Any] = []
        try:
            self.session = zenoh.open(zenoh_config(settings))
        except SettingsError as exc:
            raise LinkError(f"could not open the Zenoh session: {exc}") from exc
        except zenoh.ZError as exc:
            if settings.mode != "peer" or "Address already in use" not in str(exc):
                raise LinkError(f"could not open the Zenoh session: {exc}") from exc
            fallback = [_ephemeral(e) for e in settings.listen]
            try:
                self.session = zenoh.open(zenoh_config(settings, listen=fallback))
            except zenoh.ZError as exc2:
                raise LinkError(f"could not open the Zenoh session: {exc2}") from exc2
        self._closed = False

    def _publisher(self, key_expr: str, video: bool) -> Any:
        z = self._zenoh
        with self._lock:
            pub = self._publishers.get((key_expr, video))
            if pub is None:
                if video:
                    pub = self.session.declare_publisher(
                        key_expr,
                        congestion_control=z.CongestionControl.DROP,
                        priority=z.Priority.DATA_LOW,
                        express=True,
                    )
                else:
                    pub = self.session.declare_publisher(
                        key_expr, congestion_control=z.CongestionControl.BLOCK, priority=z.Priority.DATA
                    )
                self._publishers[(key_expr, video)] = pub
            return pub

    def publish(self, key_expr: str, msg: Any, *, video: bool = False) -> None:
        payload = messages.encode(msg)
        try:
            self._publisher(key_expr, video).put(payload)
        except self._zenoh.ZError as exc:
            raise LinkError(f"publish on {key_expr} failed: {exc}") from exc

    def publish_raw(self, key_expr: str, payload: bytes) -> None:
        """Publish bytes as they are (for tests of malformed payloads and for replay)."""
        self._publisher(key_expr, False).put(payload)

    def has_subscribers(self, key_expr: str, *, exact: bool = False) -> bool:
        """Whether any subscriber matches ``key_expr`` now (Zenoh's matching status of a video publisher on
        it); True when Zenoh cannot say (publish then). Zenoh does not tell a catch-all subscriber from one
        naming the key: ``exact`` is accepted for :class:`InMemoryLink`'s signature and counts both."""
        try:
            return bool(self._publisher(key_expr, True).matching_status.matching)
        except Exception:
            return True

    def subscribe(self, key_expr: str, callback: MessageCallback) -> Handle:
        def on_sample(sample: Any) -> None:
            k = str(sample.key_expr)
            msg = _decode_or_log(self, k, sample.payload.to_bytes())
            if msg is not None:
                _safe_call(callback, k, msg)

        sub = self.session.declare_subscriber(key_expr, on_sample)
        return self._track(sub)

    def subscribe_raw(self, key_expr: str, callback: Callable[[str, bytes], None]) -> Handle:
        """Subscribe to payload bytes without decoding (the recorder keeps them as they came)."""

        def on_sample(sample: Any) -> None:
            _safe_call(callback, str(sample.key_expr), sample.payload.to_bytes())

        return self._track(self.session.declare_subscriber(key_expr, on_sample))

    def declare_queryable(self, key_expr: str, handler: QueryHandler) -> Handle:
        def on_query(query: Any) -> None:
            k = str(query.key_expr)
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                request = messages.decode(payload)
            except DecodeError as exc:
                self.decode_errors += 1
                log.warning("rejected a request on %s: %s", k, exc)
                query.reply_err(f"bad request: {exc}".encode())
                return
            reply = _safe_call(handler, k, request)
            if reply is None:
                query.reply_err(b"the handler failed; see the drone's log")
                return
            query.reply(k, messages.encode(reply))

        return self._track(self.session.declare_queryable(key_expr, on_query))

    def request(self, key_expr: str, msg: Any, *, timeout_s: float = 1.0) -> Any:
        z = self._zenoh
        t0 = time.monotonic()
        try:
            replies = self.session.get(
                key_expr,
                payload=messages.encode(msg),
                timeout=float(timeout_s),
                congestion_control=z.CongestionControl.BLOCK,
                priority=z.Priority.REAL_TIME,
            )
            for reply in replies:
                if reply.ok is not None:
                    return messages.decode(reply.ok.payload.to_bytes())
                err = reply.err.payload.to_bytes().decode(errors="replace")
                raise LinkError(f"request on {key_expr} failed: {err}")
        except z.ZError as exc:
            raise LinkError(f"request on {key_expr} failed: {exc}") from exc
        if time.monotonic() - t0 < 0.9 * float(timeout_s):
            # the query ended before its timeout with no reply: nothing answers there, or a router's
            # access control refused it (sewerdrone.fleet: a ground station without the right)
            raise NoReply(f"no reply on {key_expr}: no queryable answered (none is there, or the router's "
                          "access control refused the query)")
        raise LinkTimeout(f"no reply on {key_expr} within {timeout_s:.2f} s")

    def declare_token(self, key_expr: str) -> Handle:
        return self._track(self.session.liveliness().declare_token(key_expr))

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Handle:
        z = self._zenoh

        def on_sample(sample: Any) -> None:
            _safe_call(callback, str(sample.key_expr), sample.kind == z.SampleKind.PUT)

        return self._track(self.session.liveliness().declare_subscriber(key_expr, on_sample, history=True))

    def _track(self, handle: Any) -> Handle:
        wrapped = _ZenohHandle(handle, self)
        with self._lock:
            self._handles.append(wrapped)
        return wrapped

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with self._lock:
            handles, self._handles = self._handles, []
            pubs, self._publishers = list(self._publishers.values()), {}
        for h in handles:
            h.close()
        for p in pubs:
            try:
                p.undeclare()
            except Exception:
                pass
        try:
            self.session.close()
        except Exception:
            log.exception("closing the Zenoh session failed")

    def __enter__(self) -> "ZenohLink":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class _ZenohHandle:
    def __init__(self, inner: Any, link: ZenohLink) -> None:
        self._inner = inner
        self._link = link
        self._closed = False

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._inner.undeclare()
        except Exception:
            pass


def _ephemeral(endpoint: str) -> str:
    proto, _, addr = endpoint.partition("/")
    host = addr.rsplit(":", 1)[0]
    return f"{proto}/{host}:0"


def run_router(listen: list[str]) -> Any:
    """Open a Zenoh session in router mode listening on ``listen``; close it to stop."""
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"router"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        raise LinkError(f"could not start the Zenoh router on {listen}: {exc}") from exc


# ---------------------------------------------------------------------------------------------
# In memory (unit tests)
# ---------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=4096)
def key_matches(pattern: str, key_expr: str) -> bool:
    """Zenoh-style match: ``*`` is one chunk, ``**`` any number of chunks (results kept: a bus asks
    the same few pairs on every publish)."""
    p, k = pattern.split("/"), key_expr.split("/")

    def match(i: int, j: int) -> bool:
        if i == len(p):
            return j == len(k)
        if p[i] == "**":
            return any(match(i + 1, jj) for jj in range(j, len(k) + 1))
        if j == len(k):
            return False
        return (p[i] == "*" or fnmatch.fnmatchcase(k[j], p[i].replace("$*", "*"))) and match(i + 1, j + 1)

    return match(0, 0)


@dataclass
class _Bus:
    lock: threading.RLock = field(default_factory=threading.RLock)
    subs: list[tuple[str, Any, Any]] = field(default_factory=list)
    raw_subs: list[tuple[str, Any, Any]] = field(default_factory=list)
    queryables: list[tuple[str, Any, Any]] = field(default_factory=list)
    tokens: dict[int, tuple[str, Any]] = field(default_factory=dict)
    watchers: list[tuple[str, Any, Any]] = field(default_factory=list)
    # per key: the (callback, owner) of the subscribers and the raw subscribers' callbacks matching it,
    # as of the subscriptions now (emptied whenever a subscription comes or goes)
    routes: dict[str, tuple[tuple[tuple[Any, Any], ...], tuple[Any, ...]]] = field(default_factory=dict)


class InMemoryLink:
    """:class:`Link` within one process, for unit tests. Links made with :meth:`peer` share a bus.

    Every message still goes through the codec, so a test sees exactly what Zenoh would carry.
    Delivery is synchronous, on the publisher's thread. A payload is decoded once per publish and
    the message (frozen, its sequences tuples) is handed to every subscriber.
    """

    def __init__(self, bus: _Bus | None = None) -> None:
        self._bus = bus or _Bus()
        self.decode_errors = 0
        self._mine: list[Any] = []

    def peer(self) -> "InMemoryLink":
        """Another link on the same bus (another 'process')."""
        return InMemoryLink(self._bus)

    def publish(self, key_expr: str, msg: Any, *, video: bool = False) -> None:
        """Encode ``msg`` and deliver it; with nobody subscribed to ``key_expr`` only its type is checked
        (as :func:`messages.encode` checks it) and nothing is encoded: no one would read the bytes."""
        subs, raws = self._routes(key_expr)
        if not subs and not raws:
            messages.check_message_type(msg)
            return
        self.publish_raw(key_expr, messages.encode(msg))

    def _routes(self, key_expr: str) -> tuple[tuple[tuple[Any, Any], ...], tuple[Any, ...]]:
        bus = self._bus
        with bus.lock:
            hit = bus.routes.get(key_expr)
            if hit is None:
                hit = (tuple((cb, owner) for pat, cb, owner in bus.subs if key_matches(pat, key_expr)),
                       tuple(cb for pat, cb, _ in bus.raw_subs if key_matches(pat, key_expr)))
                if len(bus.routes) >= 4096:
                    bus.routes.clear()
                bus.routes[key_expr] = hit
        return hit

    def publish_raw(self, key_expr: str, payload: bytes) -> None:
        subs, raws = self._routes(key_expr)
        for cb in raws:
            _safe_call(cb, key_expr, payload)
        msg = error = None
        for cb, owner in subs:
            if msg is None and error is None:
                try:
                    msg = messages.decode(payload)
                except DecodeError as exc:
                    error = exc
            if error is not None:  # every subscriber's link counts it, as each would decode it
                owner.decode_errors += 1
                log.warning("dropped a payload on %s: %s", key_expr, error)
                continue
            _safe_call(cb, key_expr, msg)

    def subscribe(self, key_expr: str, callback: MessageCallback) -> Handle:
        return self._add(self._bus.subs, (key_expr, callback, self))

    def subscribe_raw(self, key_expr: str, callback: Callable[[str, bytes], None]) -> Handle:
        """Payload bytes without decoding (as :meth:`ZenohLink.subscribe_raw`)."""
        return self._add(self._bus.raw_subs, (key_expr, callback, self))

    def has_subscribers(self, key_expr: str, *, exact: bool = False) -> bool:
        """Whether any subscriber on the bus matches ``key_expr`` now (as :meth:`ZenohLink.has_subscribers`);
        ``exact``: only subscribers naming it without wildcards (not a recorder's catch-all ``sewerdrone/**``)."""
        with self._bus.lock:
            pats = [pat for pat, _, _ in self._bus.subs + self._bus.raw_subs]
        return any(key_matches(pat, key_expr) and not (exact and "*" in pat) for pat in pats)

    def declare_queryable(self, key_expr: str, handler: QueryHandler) -> Handle:
        return self._add(self._bus.queryables, (key_expr, handler, self))

    def request(self, key_expr: str, msg: Any, *, timeout_s: float = 1.0) -> Any:
        payload = messages.encode(msg)
        with self._bus.lock:
            handlers = [(h, owner) for pat, h, owner in self._bus.queryables if key_matches(pat, key_expr)]
        for handler, owner in handlers:
            try:
                request = messages.decode(payload)
            except DecodeError as exc:
                owner.decode_errors += 1
                raise LinkError(f"request on {key_expr} failed: bad request: {exc}") from exc
            reply = _safe_call(handler, key_expr, request)
            if reply is None:
                raise LinkError(f"request on {key_expr} failed: the handler failed")
            return messages.decode(messages.encode(reply))
        raise LinkTimeout(f"no reply on {key_expr} within {timeout_s:.2f} s")

    def declare_token(self, key_expr: str) -> Handle:
        token = object()
        with self._bus.lock:
            self._bus.tokens[id(token)] = (key_expr, token)
            watchers = [cb for pat, cb, _ in self._bus.watchers if key_matches(pat, key_expr)]
        for cb in watchers:
            _safe_call(cb, key_expr, True)
        link = self

        class _Token:
            closed = False

            def close(self_inner) -> None:
                if self_inner.closed:
                    return
                self_inner.closed = True
                with link._bus.lock:
                    link._bus.tokens.pop(id(token), None)
                    ws = [cb for pat, cb, _ in link._bus.watchers if key_matches(pat, key_expr)]
                for cb in ws:
                    _safe_call(cb, key_expr, False)

        t = _Token()
        self._mine.append(t)
        return t

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Handle:
        with self._bus.lock:
            existing = [k for k, _ in self._bus.tokens.values() if key_matches(key_expr, k)]
        for k in existing:
            _safe_call(callback, k, True)
        return self._add(self._bus.watchers, (key_expr, callback, self))

    def _add(self, registry: list, entry: tuple) -> Handle:
        with self._bus.lock:
            registry.append(entry)
            self._bus.routes.clear()
        bus = self._bus

        class _H:
            def close(self_inner) -> None:
                with bus.lock:
                    if entry in registry:
                        registry.remove(entry)
                        bus.routes.clear()

        h = _H()
        self._mine.append(h)
        return h

    def close(self) -> None:
        for h in reversed(self._mine):
            h.close()
        self._mine.clear()


def open_link(settings: LinkSettings) -> ZenohLink:
    """Open the product's link (a real Zenoh session) from validated settings."""
    return ZenohLink(settings)


def wait_for(predicate: Callable[[], bool], timeout_s: float, interval_s: float = 0.02) -> bool:
    """Poll ``predicate`` until it is true or ``timeout_s`` passes; returns its last value."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval_s)
