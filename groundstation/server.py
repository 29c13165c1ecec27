"""Serving the app: :class:`GroundStationServer` (uvicorn in a background thread, for tests and the
demo) and :func:`run_server` (blocking, for ``sewerdrone groundstation``)."""

from __future__ import annotations

import logging
import socket
import threading
import time
from typing import Any

from groundstation.settings import GroundStationSettings

log = logging.getLogger(__name__)


def _bind(host: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


class GroundStationServer:
    """The ground station on a background thread.

    ``with GroundStationServer(settings, link=link) as gs: page = gs.url`` — ``.url`` is the page's
    address with the operator token (``/?token=...``), ``.base_url`` without it, ``.token`` the token.
    Port 0 in the settings picks a free port (bound before the thread starts, so ``.url`` is known).
    """

    def __init__(self, settings: GroundStationSettings, *, link: Any = None, replay: Any = None) -> None:
        self.settings = settings.with_generated_tokens()
        self._link = link
        self._replay = replay
        self._thread: threading.Thread | None = None
        self._server: Any = None
        self._sock: socket.socket | None = None
        self.app: Any = None
        self.port: int = 0

    @property
    def token(self) -> str:
        return str(self.settings.token)

    @property
    def base_url(self) -> str:
        host = self.settings.host
        shown = "127.0.0.1" if host in ("0.0.0.0", "") else (f"[{host}]" if ":" in host else host)
        return f"{self.settings.scheme}://{shown}:{self.port}"

    @property
    def url(self) -> str:
        return f"{self.base_url}/?token={self.token}"

    def start(self) -> "GroundStationServer":
        import uvicorn

        from groundstation.api.app import create_app

        if self._thread is not None:
            return self
        self.app = create_app(self.settings, link=self._link, replay=self._replay)
        self._sock = _bind(self.settings.host, self.settings.port)
        self.port = self._sock.getsockname()[1]
        config = uvicorn.Config(self.app, log_level="warning", ws="websockets-sansio", lifespan="on",
                                ws_max_size=16 * 1024 * 1024, timeout_graceful_shutdown=2, **_tls_kwargs(self.settings))
        self._server = uvicorn.Server(config)
        self._server.install_signal_handlers = lambda: None  # type: ignore[method-assign]
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [self._sock]},
                                        name="groundstation-uvicorn", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + 10.0
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError("the ground station's web server did not start")
            time.sleep(0.01)
        log.info("ground station serving on %s", self.base_url)
        return self

    def stop(self) -> None:
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            if self._thread.is_alive():
                self._server.force_exit = True
                self._thread.join(timeout=2.0)
        if self.app is not None:
            self.app.state.gs.close()  # idempotent; the lifespan normally did it
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
        self._thread = self._server = self._sock = None

    def __enter__(self) -> "GroundStationServer":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def _tls_kwargs(settings: GroundStationSettings) -> dict[str, Any]:
    """uvicorn's HTTPS arguments (none when the settings hold no certificate)."""
    if not settings.tls:
        return {}
    return {"ssl_certfile": str(settings.tls_cert), "ssl_keyfile": str(settings.tls_key)}


def run_server(settings: GroundStationSettings, *, link: Any = None, replay: Any = None,
               announce: Any = None) -> int:
    """Serve until interrupted (Ctrl-C). ``announce(url)`` is called once the page is up (the CLI
    prints it); returns 0."""
    import uvicorn

    from groundstation.api.app import create_app

    settings = settings.with_generated_tokens()
    app = create_app(settings, link=link, replay=replay)
    sock = _bind(settings.host, settings.port)
    port = sock.getsockname()[1]
    host = "127.0.0.1" if settings.host in ("0.0.0.0", "") else settings.host
    url = f"{settings.scheme}://{host}:{port}/?token={settings.token}"
    config = uvicorn.Config(app, log_level="warning", ws="websockets-sansio", lifespan="on", timeout_graceful_shutdown=2,
                            **_tls_kwargs(settings))
    server = uvicorn.Server(config)

    def _announce() -> None:
        while not server.started and not server.should_exit:
            time.sleep(0.02)
        if server.started:
            _freeze_startup_objects()
        if server.started and announce is not None:
            announce(url)

    threading.Thread(target=_announce, daemon=True).start()
    try:
        server.run(sockets=[sock])
    finally:
        app.state.gs.close()
        sock.close()
    return 0


def _freeze_startup_objects() -> None:
    """Everything built at start-up (FastAPI's routes, viser's client and scene, the imported modules) to
    the collector's permanent generation: its full collections then scan only what came later. Without
    it one of them took 55–210 ms in a running ground station, a click's answer held up as long."""
    import gc

    gc.collect()
    gc.freeze()

