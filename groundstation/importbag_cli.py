"""``sewerdrone import-bag FILE.bag -o OUT.mcap``: a ROS 1 bag (field recording) → a mission log."""

from __future__ import annotations

import argparse
import logging
import sys

log = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="the ROS 1 .bag file")
    parser.add_argument("-o", "--output", required=True, help="the MCAP mission log to write")
    parser.add_argument("--tracking-topic", default="", help="tracking camera images (default: auto-detected by type)")
    parser.add_argument("--tracking-info-topic", default="", help="its CameraInfo (default: beside the images)")
    parser.add_argument("--depth-topic", default="", help="depth images, 16UC1 mm or 32FC1 m (default: auto)")
    parser.add_argument("--depth-info-topic", default="", help="its CameraInfo (default: beside the images)")
    parser.add_argument("--pose-topic", default="", help="nav_msgs/Odometry or geometry_msgs/PoseStamped (default: auto)")
    parser.add_argument("--drone-id", default="bag", help="drone id of the keys written (default: bag)")
    parser.add_argument("--no-foxglove", action="store_true", help="write only the project's own channels")


def run(args: argparse.Namespace) -> int:
    from groundstation.logs.bag_import import BagImportError, TopicChoice, import_bag

    last = [-1]

    def progress(frac: float) -> None:
        pct = int(frac * 100)
        if pct // 5 != last[0] // 5:
            last[0] = pct
            print(f"\rimporting {args.bag}: {pct:3d} %", end="" if pct < 100 else "\n", file=sys.stderr, flush=True)

    overrides = TopicChoice(args.tracking_topic, args.tracking_info_topic, args.depth_topic, args.depth_info_topic, args.pose_topic)
    try:
        res = import_bag(args.bag, args.output, topics=overrides, drone_id=args.drone_id, progress=progress,
                         foxglove=not args.no_foxglove)
    except (BagImportError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not res:
        print(f"error: {res.reason}", file=sys.stderr)
        return 1
    for w in res.warnings:
        print(f"warning: {w}", file=sys.stderr)
    t = res.topics
    print(f"topics: tracking={t.tracking or '-'} ({t.tracking_info or 'no info'}), depth={t.depth or '-'} "
          f"({t.depth_info or 'no info'}), pose={t.pose or '-'}")
    print(f"wrote {sum(res.counts.values())} messages ({', '.join(f'{k}: {v}' for k, v in sorted(res.counts.items()))}), "
          f"{(res.end_ns - res.start_ns) / 1e9:.1f} s, {res.skipped} skipped, to {res.output}")
    return 0
