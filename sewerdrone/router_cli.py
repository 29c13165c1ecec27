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
    parser.add_argument("--config", default=None, help="a Zenoh JSON5 config file of your own")
    parser.add_argument("--tls-dir", default=None, metavar="DIR",
                        help="mutual TLS + access control with the certificates in DIR (ca.pem, router.pem/.key)")
    parser.add_argument("--make-certs", default=None, metavar="DIR",
                        help="write a private CA and router/groundstation/drone certificates into DIR and exit")
    parser.add_argument("--host", action="append", default=None, help="--make-certs: host names/IPs for the certificates")
    parser.add_argument("--fleet", default=None, metavar="FILE",
                        help="a fleet file (TOML: drones, ground stations and which drones each may command): "
                             "with --make-certs, a certificate per member; with --tls-dir, the fleet's access "
                             "control (each drone publishes only under sewerdrone/<its id>/**)")
    parser.add_argument("--print-acl", action="store_true",
                        help="with --fleet: print the fleet's access_control block (JSON, for a zenohd config of "
                             "your own) and exit")


def run(args: argparse.Namespace) -> int:
    import zenoh

    from sewerdrone.link import run_router

    from sewerdrone.errors import SewerdroneError

    fleet = None
    if args.fleet:
        from sewerdrone.fleet import load_fleet

        if not (args.make_certs or args.tls_dir or args.print_acl):
            log.error("--fleet needs --make-certs DIR (issue the fleet's certificates), --tls-dir DIR (run its router) "
                      "or --print-acl")
            return 2
        try:
            fleet = load_fleet(args.fleet)
        except SewerdroneError as exc:
            log.error("bad fleet file %s: %s", args.fleet, exc)
            return 2
        if args.print_acl:
            import json

            from sewerdrone.fleet import fleet_access_control

            print(json.dumps({"access_control": fleet_access_control(fleet)}, indent=2))
            return 0
    elif getattr(args, "print_acl", False):
        log.error("--print-acl needs --fleet FILE")
        return 2
    if args.make_certs:
        from sewerdrone.secure import ROLES, make_dev_certificates

        hosts = tuple(args.host or ("localhost", "127.0.0.1"))
        names = fleet.names if fleet is not None else ROLES
        out = make_dev_certificates(args.make_certs, names=names, hosts=hosts)
        log.info("wrote a CA and %s certificates for %s into %s", "/".join(names), ", ".join(hosts), out)
        return 0
    listen = args.listen or (["tls/0.0.0.0:7447"] if args.tls_dir else ["tcp/0.0.0.0:7447"])
    if args.tls_dir:
        from sewerdrone.secure import open_secure_router

        acl = None
        if fleet is not None:
            from sewerdrone.fleet import fleet_access_control

            acl = fleet_access_control(fleet)
            for g in fleet.groundstations:
                log.info("ground station %s may command %s and watch %s", g.name, ", ".join(g.command) or "no drone",
                         ", ".join(g.watch) or "no drone")
        try:
            session = open_secure_router(args.tls_dir, listen, acl=acl)
        except SewerdroneError as exc:
            log.error("%s", exc)
            return 2
    elif args.config:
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
