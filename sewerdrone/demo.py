"""``sewerdrone demo``: the whole system on this machine.

Starts three processes, exactly as they would run in the field but on one machine: the simulator
(world, cameras, a PX4-like MAVLink vehicle), the onboard processes (MAVLink bridge, detection,
descent, mission) and the ground station (page + 3D view on one port). They meet over Zenoh in peer
mode on loopback and over MAVLink/UDP on a private port. The URL with the operator's token is printed.

With ``--auto`` a scripted operator flies the mission through the ground station's HTTP API (take
off, pick the first confirmed manhole, start the descent, climb out, land) and the demo exits with the
mission's outcome: what a person would do in the browser, done by a script.
"""

from __future__ import annotations

import argparse
import logging
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time

log = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", type=int, default=8080, help="ground station port (default 8080)")
    parser.add_argument("--host", default="127.0.0.1", help="ground station address (default 127.0.0.1)")
    parser.add_argument("--scenario", default=None, help="simulator scenario file (TOML); default: the built-in street")
    parser.add_argument("--seed", type=int, default=None, help="random scenario from this seed instead")
    parser.add_argument("--algorithm", choices=("aamed", "contour"), default="aamed", help="ellipse detector")
    parser.add_argument("--auto", action="store_true", help="fly the mission with a scripted operator and exit")
    parser.add_argument("--timeout", type=float, default=600.0, help="--auto: give up after this many seconds")
    parser.add_argument("--token-file", default=None, metavar="FILE",
                        help="file holding the operator token, rights 0600 (default: $SEWERDRONE_OPERATOR_TOKEN, "
                             "else a generated one, printed in the URL)")
    parser.add_argument("--drone-id", default="drone1")
    parser.add_argument("--log-dir", default="missions",
                        help="where the ground station records the mission log (default ./missions)")
    parser.add_argument("--no-record", action="store_true", help="do not record the mission log")
    parser.add_argument("--no-3d", action="store_true", help="run the ground station without the 3D view")


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pump(proc: subprocess.Popen, name: str) -> None:
    assert proc.stdout is not None
    for line in proc.stdout:
        if "://" in line and ("http" in line or "ws" in line):
            continue  # the page's address is printed once, by the demo (the children announce their own)
        sys.stderr.write(f"[{name}] {line}")


def _peer_certificates() -> str:
    """A private directory (0700) with this run's CA and peer certificates (keys 0600), removed at exit."""
    import atexit
    import shutil
    import tempfile

    from sewerdrone.secure import make_peer_certificates

    d = tempfile.mkdtemp(prefix="sewerdrone-demo-tls-")
    atexit.register(shutil.rmtree, d, ignore_errors=True)
    make_peer_certificates(d)
    return d


def start_processes(args: argparse.Namespace, token: str) -> tuple[list[tuple[str, subprocess.Popen]], str]:
    """Start sim, onboard and ground station; returns the processes and the page URL.

    The three meet as Zenoh peers on loopback with mutual TLS (certificates of a CA made for this run,
    in a private directory): another local process cannot join their session, so it can neither
    command the drone nor feed it forged data (docs/deployment.md)."""
    cert_dir = _peer_certificates()
    zenoh_ep = f"tls/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
    mav_port = _free_port(socket.SOCK_DGRAM)
    exe = [sys.executable, "-m", "sewerdrone.cli"]
    zenoh = ["--drone-id", args.drone_id, "--zenoh-listen", zenoh_ep, "--zenoh-connect", zenoh_ep]
    scenario = ["--scenario", args.scenario] if args.scenario else (["--seed", str(args.seed)] if args.seed is not None else [])
    cmds = [
        ("groundstation", exe + ["groundstation", "--host", args.host, "--port", str(args.port),
                                 "--log-dir", args.log_dir] + ([] if getattr(args, "no_record", False) else ["--record"])
                          + (["--no-3d"] if getattr(args, "no_3d", False) else []) + zenoh),
        ("sim", exe + ["sim", "--mavlink", f"udpout:127.0.0.1:{mav_port}"] + scenario + zenoh),
        ("onboard", exe + ["onboard", "--mavlink", f"udpin:127.0.0.1:{mav_port}", "--algorithm", args.algorithm] + zenoh),
    ]
    procs = []
    env = dict(os.environ, PYTHONUNBUFFERED="1", SEWERDRONE_TLS_DIR=cert_dir)
    env.pop("SEWERDRONE_OPERATOR_TOKEN", None)
    for name, cmd in cmds:
        # the token goes to the ground station in its environment, never on its command line (ps shows those)
        if name == "groundstation":
            penv = dict(env, SEWERDRONE_OPERATOR_TOKEN=token, SEWERDRONE_TLS_NAME="groundstation")
        else:
            penv = dict(env, SEWERDRONE_TLS_NAME="drone")
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=penv)
        threading.Thread(target=_pump, args=(p, name), daemon=True).start()
        procs.append((name, p))
        time.sleep(0.3)
    url = f"http://{args.host}:{args.port}/?token={token}"
    return procs, url


def stop_processes(procs: list[tuple[str, subprocess.Popen]]) -> None:
    for _, p in reversed(procs):
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + 10
    for name, p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop; killing it", name)
            p.kill()


def _token(args: argparse.Namespace) -> str:
    from sewerdrone.secure import OPERATOR_TOKEN_ENV, token_from

    return token_from(token_file=getattr(args, "token_file", None), env_var=OPERATOR_TOKEN_ENV,
                      field_name="--token-file") or secrets.token_urlsafe(24)


def run(args: argparse.Namespace) -> int:
    from sewerdrone.errors import SettingsError

    try:
        token = _token(args)
    except SettingsError as exc:
        print(f"sewerdrone demo: {exc}", file=sys.stderr)
        return 2
    procs, url = start_processes(args, token)
    print(f"sewerdrone demo: open {url}", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    rc = 0
    try:
        if args.auto:
            from sewerdrone.operator_script import fly_mission

            outcome = fly_mission(f"http://{args.host}:{args.port}", token, args.drone_id, timeout_s=args.timeout, stop=stop)
            print(outcome.summary(), flush=True)
            rc = 0 if outcome.ok else 1
        else:
            while not stop.is_set():
                for name, p in procs:
                    if p.poll() is not None:
                        log.error("%s exited with %s; stopping the demo", name, p.returncode)
                        stop.set()
                        rc = 1
                stop.wait(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        stop_processes(procs)
    return rc
