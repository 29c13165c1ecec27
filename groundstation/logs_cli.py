"""``sewerdrone logs``: mission log tools — ``recover`` an unfinished log, ``info`` on a log."""

from __future__ import annotations

import argparse
import json
import logging
import sys

log = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="logs_command", metavar="ACTION")
    rec = sub.add_parser("recover", help="turn an unfinished log (recorder killed) into a complete one")
    rec.add_argument("file", help="the unfinished MCAP log")
    rec.add_argument("-o", "--output", help="where to write (default: <stem>.recovered.mcap)")
    info = sub.add_parser("info", help="channels, message counts and duration of a log")
    info.add_argument("file", help="the MCAP log")
    info.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    cmd = getattr(args, "logs_command", None)
    if cmd == "recover":
        from groundstation.logs.recover import recover

        try:
            res = recover(args.file, args.output)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        if not res:
            print(f"error: {res.reason}", file=sys.stderr)
            return 1
        state = "was already complete" if res.was_complete else f"was cut ({res.cut_reason})"
        print(f"{args.file} {state}: wrote {res.messages} messages on {res.channels} channels, "
              f"{(res.end_ns - res.start_ns) / 1e9:.1f} s, to {res.output}")
        return 0
    if cmd == "info":
        return _info(args)
    print("usage: sewerdrone logs {recover,info} FILE", file=sys.stderr)
    return 2


def _info(args: argparse.Namespace) -> int:
    import os

    from groundstation.logs.index import LogFormatError, LogIndex

    try:
        idx = LogIndex(args.file, accept=lambda ch: False)  # counts only
    except LogFormatError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    with idx:
        chans = []
        for cid, ch in sorted(idx.channels.items()):
            n = idx.counts.get(cid, 0)
            span = (idx.last_ns.get(cid, 0) - idx.first_ns.get(cid, 0)) / 1e9 if n else 0.0
            chans.append({"topic": ch.topic, "encoding": ch.message_encoding, "schema": ch.schema_name,
                          "messages": n, "rate_hz": round((n - 1) / span, 2) if n > 1 and span > 0 else 0.0})
        out = {
            "file": args.file,
            "size_bytes": os.path.getsize(args.file),
            "complete": idx.finished,
            "log_format": idx.log_format,
            "messages": sum(idx.counts.values()),
            "start_ns": min(idx.first_ns.values(), default=0),
            "end_ns": max(idx.last_ns.values(), default=0),
            "channels": chans,
        }
        out["duration_s"] = (out["end_ns"] - out["start_ns"]) / 1e9
    if args.json:
        print(json.dumps(out))
        return 0
    per_min = out["size_bytes"] / 1e6 / (out["duration_s"] / 60.0) if out["duration_s"] > 0 else 0.0
    print(f"{out['file']}: {out['size_bytes'] / 1e6:.1f} MB ({per_min:.1f} MB/min), {out['messages']} messages, "
          f"{out['duration_s']:.1f} s, log format {out['log_format']}, "
          f"{'complete' if out['complete'] else 'UNFINISHED (sewerdrone logs recover)'}")
    width = max((len(c["topic"]) for c in chans), default=10)
    for c in chans:
        print(f"  {c['topic']:<{width}}  {c['messages']:>8}  {c['rate_hz']:>7.2f} Hz  {c['schema'] or '-'} ({c['encoding']})")
    return 0
