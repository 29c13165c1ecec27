"""``sewerdrone onboard``: the onboard processes (MAVLink bridge, detection, descent, mission).

Against PX4 SITL (its offboard API link sends to UDP 14540 on localhost)::

    sewerdrone onboard --mavlink udpin:0.0.0.0:14540 --tune-ekf2

Against the simulator on a private port, flying to a fixed goal and descending on its own::

    sewerdrone onboard --mavlink udpin:127.0.0.1:14600 --auto --goal 3.0,1.0 --auto-descend
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys

log = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mavlink", default="udpin:0.0.0.0:14540", metavar="URL",
                        help="pymavlink URL of the autopilot (default udpin:0.0.0.0:14540, where PX4 SITL's offboard link sends)")
    parser.add_argument("--drone-id", default=None, help="this drone's id (default $SEWERDRONE_DRONE_ID or drone1)")
    parser.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint to connect to (repeatable)")
    parser.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint to listen on (repeatable)")
    parser.add_argument("--zenoh-mode", choices=("peer", "client"), default=None)
    parser.add_argument("--algorithm", choices=("aamed", "contour"), default="aamed", help="ellipse detector (default aamed)")
    parser.add_argument("--goal", default=None, metavar="X,Y", help="fly to this map goal (m) after take-off, without detection")
    parser.add_argument("--auto", action="store_true", help="take off and search as soon as the autopilot answers")
    parser.add_argument("--auto-descend", action="store_true", help="descend once aligned, without the operator's start_descent")
    parser.add_argument("--no-detection", action="store_true", help="do not run the detection node")
    parser.add_argument("--no-descent", action="store_true", help="no descent node: descend along the target's vertical axis")
    parser.add_argument("--world-offset-z", type=float, default=None, metavar="M",
                        help="an external PX4's ground lies M metres below the simulator's virtual street "
                             "(the simulator's --world-offset-z): map z = PX4's up − M, altitudes from the street")
    parser.add_argument("--tune-ekf2", action="store_true",
                        help="set PX4's EKF2 up for the VIO's ODOMETRY on connect (EKF2_EV_CTRL 15, EKF2_HGT_REF vision, "
                             "GPS/baro/range finder/mag off, noise floors); the values found are logged and restored on exit")
    parser.add_argument("--ekf2-ev-delay-ms", type=float, default=None, metavar="MS",
                        help="EKF2_EV_DELAY to set with --tune-ekf2 (the VIO's mean latency on arrival, default 20)")
    parser.add_argument("--no-vio", action="store_true", help="do not forward the VIO's odometry to the autopilot")
    parser.add_argument("--config", default=None, metavar="TOML", help="settings file with [mission] and [bridge] tables")


def _parse_goal(text: str) -> tuple[float, float]:
    parts = text.replace(" ", "").split(",")
    try:
        x, y = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"--goal must be X,Y in metres (map), got {text!r}") from None
    return (x, y)


def build_settings(args: argparse.Namespace):
    """(LinkSettings, OnboardSettings) from the command line; SettingsError/ValueError name the culprit."""
    import dataclasses

    from onboard.mavlink_bridge import BridgeSettings
    from onboard.mission import MissionSettings
    from onboard.process import OnboardSettings
    from sewerdrone.settings import LinkSettings, from_mapping, load_toml

    link = LinkSettings.from_env(
        drone_id=args.drone_id,
        connect=tuple(args.zenoh_connect) or None,
        listen=tuple(args.zenoh_listen) or None,
        mode=args.zenoh_mode,
    )
    data = load_toml(args.config) if args.config else {}
    unknown = sorted(set(data) - {"mission", "bridge"})
    if unknown:
        from sewerdrone.errors import SettingsError

        raise SettingsError(f"{args.config}:{unknown[0]}", "unknown table; allowed: mission, bridge")
    mission = from_mapping(MissionSettings, data.get("mission", {}), prefix="mission")
    bridge = from_mapping(BridgeSettings, data.get("bridge", {}), prefix="bridge")
    changes = {}
    if args.goal is not None:
        changes["fixed_goal_xy"] = _parse_goal(args.goal)
    if args.auto_descend:
        changes["auto_descend"] = True
    if args.world_offset_z is not None:
        changes["street_z_m"] = 0.0
        bridge = dataclasses.replace(bridge, map_z_offset_m=args.world_offset_z)
    if args.tune_ekf2:
        bridge = dataclasses.replace(bridge, tune_ekf2=True)
    if args.ekf2_ev_delay_ms is not None:
        bridge = dataclasses.replace(bridge, ekf2_ev_delay_ms=args.ekf2_ev_delay_ms)
    if changes:
        mission = dataclasses.replace(mission, **changes)
    onboard = OnboardSettings(
        mavlink_url=args.mavlink,
        algorithm=args.algorithm,
        auto=bool(args.auto),
        detection=not args.no_detection,
        descent=not args.no_descent,
        forward_vio=not args.no_vio,
        mission=mission,
        bridge=bridge,
    )
    return link, onboard


def run(args: argparse.Namespace) -> int:
    from onboard.process import OnboardProcess
    from sewerdrone.errors import LinkError, SewerdroneError

    try:
        link_settings, settings = build_settings(args)
    except (SewerdroneError, ValueError) as exc:
        print(f"sewerdrone onboard: {exc}", file=sys.stderr)
        return 2
    proc = OnboardProcess(link_settings, settings)

    def on_signal(signum, _frame):  # SIGTERM / SIGINT: stop ticking, then shut down cleanly
        log.info("signal %d: shutting down", signum)
        proc.stop_event.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        proc.start()
    except (LinkError, SewerdroneError, ValueError) as exc:
        print(f"sewerdrone onboard: {exc}", file=sys.stderr)
        return 1
    log.info("onboard running for drone %s (MAVLink %s); Ctrl-C to stop", link_settings.drone_id, settings.mavlink_url)
    try:
        proc.run()
    finally:
        proc.close()
    if proc.error:
        print(f"sewerdrone onboard: {proc.error}", file=sys.stderr)
        return 1
    return 0
