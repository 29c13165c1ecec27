"""``sewerdrone groundstation``: serve the operator's page (it serves even before any drone is on the link).

The operator's token never comes from the command line (``ps`` shows every process's arguments to every
user): it comes from ``--token-file`` (a file readable by its owner only) or the environment variable
``SEWERDRONE_OPERATOR_TOKEN``; without either one is generated and printed. The viewer token likewise
(``--viewer-token-file``, ``SEWERDRONE_VIEWER_TOKEN``). ``--tls-cert``/``--tls-key`` serve the page over
HTTPS (see docs/deployment.md).
"""

from __future__ import annotations

import argparse
import logging
import sys

log = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8080, help="port of the page, API and 3D view (default 8080)")
    add_token_arguments(parser, viewer=True)
    parser.add_argument("--tls-cert", default=None, metavar="PEM",
                        help="serve over HTTPS with this certificate (chain), PEM; needs --tls-key")
    parser.add_argument("--tls-key", default=None, metavar="PEM",
                        help="the certificate's private key, PEM, readable by its owner only (0600)")
    parser.add_argument("--drone-id", action="append", default=[], metavar="ID",
                        help="serve only this drone (repeatable; default: every drone found on the link)")
    parser.add_argument("--fleet", default=None, metavar="FILE",
                        help="the fleet file (docs/deployment.md §8): the page shows the drones this ground station "
                             "($SEWERDRONE_TLS_NAME, its certificate) may not command as watch-only")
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


class _RefuseOnCommandLine(argparse.Action):
    """``--token VALUE`` is refused: a token on the command line is visible to every user in ``ps``."""

    def __call__(self, parser, namespace, values, option_string=None):  # type: ignore[override]
        env = "SEWERDRONE_VIEWER_TOKEN" if "viewer" in (option_string or "") else "SEWERDRONE_OPERATOR_TOKEN"
        file_opt = "--viewer-token-file" if "viewer" in (option_string or "") else "--token-file"
        parser.error(f"{option_string} is not accepted: a token on the command line is visible to every user in `ps`. "
                     f"Put it in a file readable only by you ({file_opt} FILE, chmod 600) or in the environment "
                     f"variable {env}")


def add_token_arguments(parser: argparse.ArgumentParser, *, viewer: bool = False) -> None:
    """``--token-file`` (and ``--viewer-token-file``); ``--token``/``--viewer-token`` exist only to say why not."""
    parser.add_argument("--token-file", default=None, metavar="FILE",
                        help="file holding the operator token (rights 0600; default: $SEWERDRONE_OPERATOR_TOKEN, "
                             "else a generated token is printed)")
    parser.add_argument("--token", action=_RefuseOnCommandLine, help=argparse.SUPPRESS)
    if viewer:
        parser.add_argument("--viewer-token-file", default=None, metavar="FILE",
                            help="file holding an optional read-only token (rights 0600; default: $SEWERDRONE_VIEWER_TOKEN)")
        parser.add_argument("--viewer-token", action=_RefuseOnCommandLine, help=argparse.SUPPRESS)


def tokens_from_args(args: argparse.Namespace) -> tuple[str | None, str | None]:
    """(operator token, viewer token) from the token files or the environment; SettingsError if a file is bad."""
    from groundstation.settings import OPERATOR_TOKEN_ENV, VIEWER_TOKEN_ENV, token_from

    op = token_from(token_file=getattr(args, "token_file", None), env_var=OPERATOR_TOKEN_ENV,
                    field_name="--token-file")
    viewer = token_from(token_file=getattr(args, "viewer_token_file", None), env_var=VIEWER_TOKEN_ENV,
                        field_name="--viewer-token-file")
    return op, viewer


def _fleet_rights(path: str) -> tuple[str, ...]:
    """The drones this ground station may command, by its certificate's name in the fleet file."""
    import os

    from sewerdrone.errors import SettingsError
    from sewerdrone.fleet import load_fleet

    name = os.environ.get("SEWERDRONE_TLS_NAME", "").strip()
    if not name or not os.environ.get("SEWERDRONE_TLS_DIR"):
        raise SettingsError("--fleet", "needs SEWERDRONE_TLS_DIR and SEWERDRONE_TLS_NAME (this ground station's "
                                       "certificate in the fleet)")
    return load_fleet(path).rights(name).command


def run(args: argparse.Namespace) -> int:
    from groundstation.server import run_server
    from groundstation.settings import GroundStationSettings
    from sewerdrone.errors import LinkError, SettingsError
    from sewerdrone.settings import LinkSettings

    try:
        token, viewer_token = tokens_from_args(args)
        command_drones = _fleet_rights(args.fleet) if getattr(args, "fleet", None) else None
        link = LinkSettings.from_env(
            connect=tuple(args.zenoh_connect) or None,
            listen=tuple(args.zenoh_listen) or None,
            mode=args.zenoh_mode,
        )
        settings = GroundStationSettings(
            host=args.host, port=args.port, token=token, viewer_token=viewer_token, link=link,
            log_dir=args.log_dir, drone_ids=tuple(args.drone_id), command_drones=command_drones,
            cors_origins=tuple(args.cors_origin),
            enable_3d=not args.no_3d, record=args.record, tls_cert=args.tls_cert, tls_key=args.tls_key,
        ).with_generated_tokens()
    except SettingsError as exc:
        print(f"sewerdrone groundstation: {exc}", file=sys.stderr)
        return 2

    def announce(url: str) -> None:
        print(f"Ground station: {url}", flush=True)
        if token is None:
            print(f"Operator token (generated): {settings.token}", flush=True)

    try:
        return run_server(settings, announce=announce)
    except LinkError as exc:
        print(f"sewerdrone groundstation: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"sewerdrone groundstation: cannot serve on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 1
