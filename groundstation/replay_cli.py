"""``sewerdrone replay FILE``: serve the ground station's page and 3D view from a mission log.

Transport controls (play/pause, speed, seek, step, events) come from
:class:`groundstation.logs.replay.Replayer`; commands and targets are refused while replaying.
``--rerun detection|descent`` runs today's algorithm on the logged frames and shows the new results
as a second drone ``<id>-rerun`` beside the logged one.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

log = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="the MCAP mission log (may still be being written)")
    parser.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8080, help="port of the page (default 8080; 0 = free port)")
    from groundstation.cli import add_token_arguments

    add_token_arguments(parser)  # --token-file or $SEWERDRONE_OPERATOR_TOKEN, never the token itself
    parser.add_argument("--rerun", choices=("detection", "descent"), default=None,
                        help="re-run today's algorithm on the logged frames, shown as <id>-rerun")
    parser.add_argument("--algorithm", default="aamed", choices=("aamed", "contour"), help="detector for --rerun detection")
    parser.add_argument("--speed", type=float, default=1.0, help="initial speed, 0.25–16 (default 1)")
    parser.add_argument("--paused", action="store_true", help="start paused at the beginning")
    parser.add_argument("--no-3d", action="store_true", help="do not run the 3D view")


def run(args: argparse.Namespace) -> int:
    from groundstation.logs.index import LogFormatError
    from groundstation.logs.replay import Replayer

    if not os.path.isfile(args.file):
        print(f"error: no such log: {args.file}", file=sys.stderr)
        return 2
    try:
        replayer = Replayer(args.file)
        replayer.set_speed(args.speed)
    except (LogFormatError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    feeder = None
    try:
        if args.rerun:
            from groundstation.logs.rerun import RerunFeeder

            try:
                feeder = RerunFeeder(replayer.link, args.rerun, algorithm=args.algorithm)
            except ImportError as exc:
                print(f"error: --rerun {args.rerun} needs the onboard algorithms: {exc}", file=sys.stderr)
                return 2
        try:
            from groundstation.server import run_server
            from groundstation.settings import GroundStationSettings
        except ImportError as exc:
            print(f"error: the ground station app is not available: {exc}", file=sys.stderr)
            return 1
        from sewerdrone.errors import SettingsError

        try:
            from groundstation.cli import tokens_from_args

            token, _ = tokens_from_args(args)
            settings = GroundStationSettings(
                host=args.host, port=args.port, token=token,
                log_dir=os.path.dirname(os.path.abspath(args.file)), enable_3d=not args.no_3d,
            ).with_generated_tokens()
        except SettingsError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2

        def announce(url: str) -> None:
            st = replayer.status()
            print(f"Replaying {args.file} ({(st['end_ns'] - st['start_ns']) / 1e9:.0f} s, drones "
                  f"{', '.join(replayer.drone_ids) or '-'}{', re-running ' + args.rerun if args.rerun else ''})", flush=True)
            print(f"Ground station: {url}", flush=True)
            if token is None:
                print(f"Operator token (generated): {settings.token}", flush=True)
            replayer.seek(st["start_ns"])  # the app is subscribed now: show the first state
            if not args.paused:
                replayer.play()

        try:
            return run_server(settings, link=replayer.link, replay=replayer, announce=announce)
        except OSError as exc:
            print(f"error: cannot serve on {args.host}:{args.port}: {exc}", file=sys.stderr)
            return 1
    finally:
        if feeder is not None:
            feeder.close()
        replayer.close()
