"""``sewerdrone groundstation``: serve the operator's page (it serves even before any drone is on the link)."""

from __future__ import annotations

import argparse
import logging
import sys

log = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8080, help="port of the page, API and 3D view (default 8080)")
    parser.add_argument("--token", default=None, help="operator token (default: generated and printed)")
    parser.add_argument("--viewer-token", default=None, help="optional read-only token")
    parser.add_argument("--drone-id", action="append", default=[], metavar="ID",
                        help="serve only this drone (repeatable; default: every drone found on the link)")
    parser.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to listen on (repeatable)")
    parser.add_argument("--zenoh-mode", choices=("peer", "client"), default=None)
    parser.add_argument("--log-dir", default=None, help="directory of mission logs to list")
    parser.add_argument("--record", action="store_true",
                        help="record this run's mission log (every message, commands and replies) into --log-dir")
    parser.add_argument("--no-3d", action="store_true", help="do not run the 3D view")
    parser.add_argument("--cors-origin", action="append", default=[], metavar="ORIGIN",
                        help="extra origin allowed by CORS (repeatable)")


def run(args: argparse.Namespace) -> int:
    from groundstation.server import run_server
    from groundstation.settings import GroundStationSettings
    from sewerdrone.errors import LinkError, SettingsError
    from sewerdrone.settings import LinkSettings

    try:
        link = LinkSettings.from_env(
            connect=tuple(args.zenoh_connect) or None,
            listen=tuple(args.zenoh_listen) or None,
            mode=args.zenoh_mode,
        )
        settings = GroundStationSettings(
            host=args.host, port=args.port, token=args.token, viewer_token=args.viewer_token, link=link,
            log_dir=args.log_dir, drone_ids=tuple(args.drone_id), cors_origins=tuple(args.cors_origin),
            enable_3d=not args.no_3d, record=args.record,
        ).with_generated_tokens()
    except SettingsError as exc:
        print(f"sewerdrone groundstation: {exc}", file=sys.stderr)
        return 2

    def announce(url: str) -> None:
        print(f"Ground station: {url}", flush=True)
        if args.token is None:
            print(f"Operator token (generated): {settings.token}", flush=True)

    try:
        return run_server(settings, announce=announce)
    except LinkError as exc:
        print(f"sewerdrone groundstation: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"sewerdrone groundstation: cannot serve on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 1
