"""``sewerdrone sim``: run the simulator (world, cameras, PX4-like MAVLink vehicle) on Zenoh.

Examples::

    sewerdrone sim                                  # default scene, MAVLink to udpout:127.0.0.1:14540
    sewerdrone sim --seed 7 --fast --duration 120   # a random scene, headless, as fast as it goes
    sewerdrone sim --external-autopilot udpin:0.0.0.0:14550 --world-offset-z 8   # cameras for a PX4 SITL
    sewerdrone sim --autopilot-only                 # a stand-in for PX4 SITL with SIH (tests, no PX4 at hand)

``--autopilot-only`` runs only the sim vehicle and its PX4-like autopilot, in real time, over PX4 SITL's
two UDP links: the offboard API link to ``--mavlink`` (udpout:127.0.0.1:14540) and the GCS link to
``--gcs-mavlink`` (udpout:127.0.0.1:14550), with HIL_STATE_QUATERNION of the true state on both (what
``sewerdrone evaluate --autopilot`` and ``sewerdrone sim --external-autopilot`` read). Its world is flat
ground (as PX4's SIH); no cameras, no Zenoh. The physics and the autopilot are the simulator's own
(:class:`sim.vehicle.Quadrotor`, :class:`sim.autopilot.SimAutopilot`), so it behaves like the vehicle
of ``sewerdrone sim``, not like a real PX4 in every detail (see README, "Flying against PX4").
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from typing import Any

log = logging.getLogger(__name__)

from sewerdrone.memory import STEADY_FRAMES_MMAP_THRESHOLD_BYTES as MMAP_THRESHOLD_BYTES  # noqa: E402  (see memory.py)


def configure(parser: argparse.ArgumentParser) -> None:
    scene = parser.add_mutually_exclusive_group()
    scene.add_argument("--scenario", metavar="FILE", help="scenario TOML file (default: the demo scene)")
    scene.add_argument("--seed", type=int, metavar="N", help="a random scene from this seed")
    parser.add_argument("--mavlink", default="udpout:127.0.0.1:14540", metavar="URL",
                        help="where the sim vehicle sends MAVLink, as PX4 SITL (default: %(default)s)")
    parser.add_argument("--drone-id", default=None, help="drone id on the link (default: $SEWERDRONE_DRONE_ID or drone1)")
    parser.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT", help="Zenoh endpoint to connect to (repeatable)")
    parser.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT", help="Zenoh endpoint to listen on (repeatable)")
    parser.add_argument("--zenoh-mode", choices=("peer", "client"), default=None, help="Zenoh mode (default: peer)")
    parser.add_argument("--fast", action="store_true", help="headless fast mode: no wall-clock pacing, simulated clock")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S simulated seconds")
    parser.add_argument("--tof-rate", type=float, default=15.0, metavar="HZ", help="ToF frame rate, ≤ 45 (default: %(default)s)")
    parser.add_argument("--standby-rate", type=float, default=2.0, metavar="HZ",
                        help="a camera's rate while the mission holds its standby token (default: %(default)s)")
    parser.add_argument("--start", type=float, nargs=2, metavar=("X", "Y"), default=(0.0, 0.0), help="take-off spot in map (m)")
    parser.add_argument("--px4-param", action="append", default=[], metavar="NAME=VALUE",
                        help="PX4 parameter of the sim vehicle, e.g. COM_OBL_RC_ACT=5 (repeatable)")
    parser.add_argument("--external-autopilot", metavar="URL",
                        help="render the world at the pose of an external PX4 (pymavlink URL); no own vehicle")
    parser.add_argument("--world-offset-z", type=float, default=0.0, metavar="M",
                        help="with --external-autopilot: height of the virtual street above PX4's ground (m)")
    parser.add_argument("--autopilot-only", action="store_true",
                        help="only the sim vehicle and autopilot on flat ground, real time, no cameras or Zenoh: "
                             "a stand-in for PX4 SITL with SIH")
    parser.add_argument("--gcs-mavlink", default=None, metavar="URL",
                        help="a second MAVLink link of the sim vehicle, as PX4 SITL's GCS link "
                             "(udpout:HOST:PORT; default with --autopilot-only: udpout:127.0.0.1:14550)")
    parser.add_argument("--no-hil-state", action="store_true",
                        help="with --autopilot-only: do not send HIL_STATE_QUATERNION (as a PX4 without SIH's truth)")


def _px4_params(items: list[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ValueError(f"--px4-param must be NAME=VALUE, got {item!r}")
        try:
            out[name.strip()] = float(value) if "." in value else int(value)
        except ValueError as exc:
            raise ValueError(f"--px4-param {name}: {value!r} is not a number") from exc
    return out


def build_world(args: Any) -> Any:
    """The scene the arguments ask for (SettingsError naming the field for a bad scenario file)."""
    from sim import scenario

    if getattr(args, "scenario", None):
        return scenario.load_scenario(args.scenario)
    if getattr(args, "seed", None) is not None:
        return scenario.random_scenario(int(args.seed))
    return scenario.default_scenario()


def run_autopilot_only(args: argparse.Namespace) -> int:
    """``--autopilot-only``: the sim vehicle and autopilot on flat ground, in real time, until a signal
    or ``--duration``."""
    from sewerdrone.errors import SewerdroneError
    from sewerdrone.link import InMemoryLink
    from sim.runner import SimRunner, SimSettings
    from sim.world import World

    if args.external_autopilot or args.fast or args.scenario:
        print("sewerdrone sim: --autopilot-only runs in real time on flat ground; it takes neither "
              "--external-autopilot, --fast nor --scenario", file=sys.stderr)
        return 2
    try:
        settings = SimSettings(
            mavlink_url=args.mavlink,
            gcs_mavlink_url=args.gcs_mavlink if args.gcs_mavlink is not None else "udpout:127.0.0.1:14550",
            send_hil_state=not args.no_hil_state,
            tracking_rate_hz=0.0,
            tof_rate_hz=0.0,
            truth_rate_hz=0.0,
            start_xy_m=(float(args.start[0]), float(args.start[1])),
            px4_params=_px4_params(args.px4_param),
            seed=int(args.seed) if args.seed is not None else 0,
        )
        runner = SimRunner(World(shafts=()), InMemoryLink(), "standin", settings=settings)
    except (SewerdroneError, ValueError) as exc:
        print(f"sewerdrone sim: {exc}", file=sys.stderr)
        return 2

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("signal %d: stopping", signum)
        runner.stop()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        print(f"sewerdrone sim: autopilot only (a stand-in for PX4 SITL with SIH): offboard link to {settings.mavlink_url}, "
              f"GCS link to {settings.gcs_mavlink_url}{', HIL_STATE_QUATERNION on' if settings.send_hil_state else ''}", flush=True)
        stats = runner.run(args.duration, realtime=True)
        log.info("simulated %.1f s", stats.sim_time_s)
        return 0
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        runner.close()


def run(args: argparse.Namespace) -> int:
    from sewerdrone.errors import SewerdroneError

    if getattr(args, "autopilot_only", False):
        return run_autopilot_only(args)
    if getattr(args, "gcs_mavlink", None) and args.external_autopilot:
        print("sewerdrone sim: --gcs-mavlink is a link of the sim vehicle; with --external-autopilot there is none", file=sys.stderr)
        return 2
    from sewerdrone.link import ZenohLink
    from sewerdrone.settings import LinkSettings
    from sim.runner import SimRunner, SimSettings

    try:
        world = build_world(args)
        settings = SimSettings(
            mavlink_url=args.mavlink,
            tof_rate_hz=float(args.tof_rate),
            standby_rate_hz=float(args.standby_rate),
            start_xy_m=(float(args.start[0]), float(args.start[1])),
            px4_params=_px4_params(args.px4_param),
            external_autopilot=args.external_autopilot or "",
            world_offset_z_m=float(args.world_offset_z),
            gcs_mavlink_url=args.gcs_mavlink or "",
            seed=int(args.seed) if args.seed is not None else 0,
        )
        link_settings = LinkSettings.from_env(
            drone_id=args.drone_id,
            mode=args.zenoh_mode,
            connect=tuple(args.zenoh_connect) if args.zenoh_connect else None,
            listen=tuple(args.zenoh_listen) if args.zenoh_listen else None,
        )
    except (SewerdroneError, ValueError) as exc:
        print(f"sewerdrone sim: {exc}", file=sys.stderr)
        return 2
    try:
        link = ZenohLink(link_settings)
    except SewerdroneError as exc:
        print(f"sewerdrone sim: {exc}", file=sys.stderr)
        return 1
    runner = None
    try:
        try:
            runner = SimRunner(world, link, link_settings.drone_id, settings=settings)
        except (SewerdroneError, ValueError) as exc:
            print(f"sewerdrone sim: {exc}", file=sys.stderr)
            return 2

        def on_signal(signum: int, _frame: Any) -> None:
            log.info("signal %d: stopping", signum)
            runner.stop()

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        try:
            if settings.external_autopilot:
                print(f"sewerdrone sim: following the external autopilot at {settings.external_autopilot} "
                      f"(virtual street {settings.world_offset_z_m:.2f} m above its ground)", flush=True)
            else:
                print(f"sewerdrone sim: MAVLink vehicle (as PX4 SITL) sending to {settings.mavlink_url}", flush=True)
            print(f"sewerdrone sim: drone '{link_settings.drone_id}', {len(world.shafts)} shaft(s), "
                  f"{'fast headless' if args.fast else 'real-time'} mode", flush=True)
            stats = runner.run(args.duration, realtime=not args.fast)
        finally:
            for s, h in old.items():
                signal.signal(s, h)
        log.info(
            "simulated %.1f s (real-time factor %.1f), %d tracking and %d ToF frames, %d collision(s)",
            stats.sim_time_s, stats.real_time_factor, stats.tracking_frames, stats.tof_frames, stats.collisions,
        )
        return 0
    finally:
        if runner is not None:
            runner.close()
        link.close()
