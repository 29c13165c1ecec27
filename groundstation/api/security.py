"""Tokens, roles and rate limits of the ground station.

Two secrets: the operator's token (commands, targets, replay controls, the 3D relay) and an optional
viewer token (read-only). A browser presents one as ``Authorization: Bearer <token>`` or as the
``gs_token`` cookie (set by the login form or by the page's first load ``/?token=...``, which
redirects to a URL without it). ``?token=`` is accepted only there and on the websockets (a browser
cannot set headers on a websocket); the API ignores it, so a token never sits in an API URL, a proxy's
access log or the browser's history. Comparisons use :func:`secrets.compare_digest`.

The token itself never comes from a command line (``ps`` shows every process's arguments): see
:func:`groundstation.settings.read_token_file` and ``SEWERDRONE_OPERATOR_TOKEN``.
"""

from __future__ import annotations

import enum
import hashlib
import secrets
import threading
import time
from typing import Any
from urllib.parse import urlsplit

COOKIE = "gs_token"


class Role(enum.IntEnum):
    NONE = 0
    VIEWER = 1
    OPERATOR = 2


class Tokens:
    """The secrets of one app; :meth:`role` tells what a presented token may do."""

    def __init__(self, operator: str, viewer: str | None = None) -> None:
        if not operator:
            raise ValueError("operator token must be set")
        self.operator = operator
        self.viewer = viewer

    def role(self, presented: str | None) -> Role:
        if not presented or not isinstance(presented, str) or len(presented) > 512:
            return Role.NONE
        p = presented.encode()
        if secrets.compare_digest(p, self.operator.encode()):
            return Role.OPERATOR
        if self.viewer is not None and secrets.compare_digest(p, self.viewer.encode()):
            return Role.VIEWER
        return Role.NONE


def presented_token(headers: Any, cookies: Any, query: Any = None) -> str | None:
    """The token a request carries: bearer header first, then cookie, then ``?token=`` — the last only
    when ``query`` is given (websockets; the API passes none)."""
    auth = headers.get("authorization")
    if auth:
        scheme, _, value = auth.partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip()
    c = cookies.get(COOKIE)
    if c:
        return c
    if query is None:
        return None
    q = query.get("token")
    return q or None


def client_key(token: str | None) -> str:
    """A non-secret key for per-client limits (a hash prefix of the token)."""
    return hashlib.sha256((token or "").encode()).hexdigest()[:16]


def origin_allowed(origin: str | None, host_header: str | None, allowed: tuple[str, ...]) -> bool:
    """A websocket's Origin must be the page's own origin (same host:port) or one of ``allowed``.

    No Origin header (a non-browser client) is allowed: the token still guards it.
    """
    if not origin:
        return True
    if origin in allowed:
        return True
    try:
        netloc = urlsplit(origin).netloc
    except ValueError:
        return False
    return bool(host_header) and netloc.lower() == host_header.lower()


class RateLimiter:
    """Token bucket per client key: ``rate_per_s`` sustained, ``burst`` at once."""

    def __init__(self, rate_per_s: float, burst: int) -> None:
        self.rate = float(rate_per_s)
        self.burst = float(burst)
        self._buckets: dict[str, tuple[float, float]] = {}
        self._lock = threading.Lock()

    def allow(self, key: str) -> tuple[bool, float]:
        """(allowed, seconds until the next request would be allowed)."""
        now = time.monotonic()
        with self._lock:
            level, t = self._buckets.get(key, (self.burst, now))
            level = min(self.burst, level + (now - t) * self.rate)
            if level >= 1.0:
                self._buckets[key] = (level - 1.0, now)
                return True, 0.0
            self._buckets[key] = (level, now)
            return False, (1.0 - level) / self.rate
