"""``sewerdrone router``: a Zenoh router for deployments where drone and ground station are on
different machines (see docs/deployment.md). Heavy imports happen in :func:`run`."""

from __future__ import annotations

import argparse
import logging
import signal
import threading

log = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen", action="append", default=None, metavar="ENDPOINT",
        help="endpoint to listen on (repeatable; default tcp/0.0.0.0:7447)",
    )
    parser.add_argument("--config", default=None, help="a Zenoh JSON5 config file (TLS, access control)")


def run(args: argparse.Namespace) -> int:
    import zenoh

    from sewerdrone.link import run_router

    listen = args.listen or ["tcp/0.0.0.0:7447"]
    if args.config:
        try:
            cfg = zenoh.Config.from_file(args.config)
        except zenoh.ZError as exc:
            log.error("bad Zenoh config %s: %s", args.config, exc)
            return 2
        session = zenoh.open(cfg)
    else:
        session = run_router(listen)
    log.info("Zenoh router %s listening on %s", session.info.zid(), ", ".join(listen))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        stop.wait()
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    return 0
