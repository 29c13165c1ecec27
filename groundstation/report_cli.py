"""``sewerdrone report FILE [-o OUT.html]``: the HTML report of a mission log (plots and numbers)."""

from __future__ import annotations

import argparse
import logging
import math
import sys

log = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="the MCAP mission log")
    parser.add_argument("-o", "--output", default=None, help="the HTML file (default: <stem>.html beside the log)")


def run(args: argparse.Namespace) -> int:
    from groundstation.logs.index import LogFormatError
    from groundstation.logs.report import build_report

    try:
        res = build_report(args.file, args.output)
    except (LogFormatError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not res:
        print(f"error: {res.reason}", file=sys.stderr)
        return 1
    n = res.numbers
    dev = "–" if not math.isfinite(n.max_lateral_deviation_m) else f"{n.max_lateral_deviation_m * 1000:.0f} mm"
    print(f"wrote {res.output}: {n.duration_s:.0f} s, max lateral deviation {dev}, {n.collisions} collisions, "
          f"{len(res.plots)} plots")
    return 0
