"""The ``sewerdrone`` command line.

Each subcommand lives in its own module, which defines ``configure(parser)`` and ``run(args) -> int``;
this file only lists them. Benchmarks are ``sewerdrone bench <name>``, each a module of the same shape.
A subcommand whose module is not installed is not listed.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import sys

#: subcommand → (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("sewerdrone.demo", "run the whole demo mission on this machine: simulator, onboard, ground station"),
    "sim": ("sim.cli", "run the simulator (world, cameras, MAVLink vehicle)"),
    "onboard": ("onboard.cli", "run the onboard processes (MAVLink bridge, detection, descent, mission)"),
    "groundstation": ("groundstation.cli", "serve the operator's ground station in the browser"),
    "replay": ("groundstation.replay_cli", "replay a mission log in the ground station"),
    "logs": ("groundstation.logs_cli", "mission log tools (recover an unfinished log)"),
    "import-bag": ("groundstation.importbag_cli", "convert a ROS 1 bag into a mission log (MCAP)"),
    "report": ("groundstation.report_cli", "write the HTML report of a mission log"),
    "evaluate": ("evaluation.evaluate", "Monte Carlo evaluation of missions in the simulator"),
    "router": ("sewerdrone.router_cli", "run a Zenoh router for deployments across machines"),
    "survey": ("groundstation.survey_cli", "survey a shaft from a mission log: point cloud (PLY), profile (CSV), plots"),
}

#: benchmark → (module, one-line help)
BENCHES: dict[str, tuple[str, str]] = {
    "sim": ("evaluation.bench_sim", "simulator real-time factor in headless mode"),
    "detection": ("evaluation.bench_detection", "detection speed, memory and accuracy (contour vs AAMED)"),
    "detect": ("evaluation.bench_detection", "alias of detection"),
    "descent": ("evaluation.bench_descent", "per-frame descent work (plan + shaft fit) on the ToF camera that flies"),
    "latency": ("evaluation.bench_latency", "camera→browser and click→reply latency"),
    "replay": ("evaluation.bench_replay", "log replay seek time"),
    "soak": ("evaluation.soak", "full system soak: memory growth and lost commands"),
    "survey": ("evaluation.bench_survey", "shaft survey accuracy (diameter, ladder) against the simulator's truth"),
    "identify": ("evaluation.identify", "an external autopilot's step responses, fitted by our vehicle model"),
}


def _available(table: dict[str, tuple[str, str]]) -> dict[str, tuple[str, str]]:
    out = {}
    for name, (module, help_) in table.items():
        try:
            if importlib.util.find_spec(module) is not None:
                out[name] = (module, help_)
        except ModuleNotFoundError:
            continue
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sewerdrone",
        description="Autonomous sewer-manhole inspection drone: onboard, ground station and simulator.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG level")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_) in _available(COMMANDS).items():
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_module=module)
        _configure(module, p)
    benches = _available(BENCHES)
    if benches:
        bp = sub.add_parser("bench", help="benchmarks (speed, latency, accuracy)", description="benchmarks")
        bsub = bp.add_subparsers(dest="bench", metavar="BENCH")
        for name, (module, help_) in benches.items():
            p = bsub.add_parser(name, help=help_, description=help_)
            p.add_argument("--json", action="store_true", help="print one JSON object with the figures")
            p.set_defaults(_module=module)
            _configure(module, p)
    return parser


def _configure(module: str, parser: argparse.ArgumentParser) -> None:
    mod = importlib.import_module(module)
    configure = getattr(mod, "configure", None)
    if configure is not None:
        configure(parser)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per HTTP request is noise here
    module = getattr(args, "_module", None)
    if module is None:
        parser.print_help()
        return 0 if args.command is None else 2
    from sewerdrone.memory import DEFAULT_MMAP_THRESHOLD_BYTES, pin_mmap_threshold

    mod = importlib.import_module(module)
    # long-running processes churn ~300 kB frames: give freed ones back (see memory.py); a module may
    # ask for another threshold (the simulator: steady fixed-size frames, no backlog)
    pin_mmap_threshold(int(getattr(mod, "MMAP_THRESHOLD_BYTES", DEFAULT_MMAP_THRESHOLD_BYTES)))
    try:
        return int(mod.run(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
