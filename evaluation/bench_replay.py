"""``sewerdrone bench replay``: seek time on a long mission log at full rates.

Synthesises a mission (default 30 minutes: tracking 30 Hz JPEG-sized frames, ToF 15 Hz 224×172,
vehicle state 50 Hz, detections per frame, descent plans and shaft estimates per depth frame, mission
state, health, truth) through the recorder's writer (Foxglove views included), opens it for replay
(index build) and times random seeks, each delivering the state at the new time to a decoding
subscriber as the ground station would. Target: every seek under 1 s.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time

log = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--minutes", type=float, default=30.0, help="length of the synthetic mission (default 30)")
    parser.add_argument("--seeks", type=int, default=50, help="random seeks to time (default 50)")
    parser.add_argument("--jpeg-bytes", type=int, default=25_000, help="size of a tracking frame (default 25000)")
    parser.add_argument("--no-foxglove", action="store_true", help="write only the project's own channels")
    parser.add_argument("--keep", metavar="FILE", help="write the log here and keep it (default: a temporary file)")
    parser.add_argument("--seed", type=int, default=0)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from sewerdrone import messages as m

    from groundstation.logs.replay import Replayer
    from evaluation.synth_logs import SynthParams, synthetic_mission
    from groundstation.logs.writer import LogWriter

    if not args.minutes > 0 or args.seeks < 1 or args.jpeg_bytes < 100:
        print("error: --minutes must be > 0, --seeks ≥ 1, --jpeg-bytes ≥ 100", file=sys.stderr)
        return 2
    tmpdir = None
    if args.keep:
        path = args.keep
    else:
        tmpdir = tempfile.TemporaryDirectory(prefix="sewerdrone-bench-")
        path = os.path.join(tmpdir.name, "bench.mcap")
    params = SynthParams(
        duration_s=args.minutes * 60.0,
        drone_id="bench",
        image_hw=(480, 640),
        depth_hw=(172, 224),
        jpeg_bytes=args.jpeg_bytes,
        hold_at=0.6,
        collision_at=0.8,
        seed=args.seed,
    )
    try:
        t0 = time.perf_counter()
        n = 0
        last_report = t0
        with LogWriter(path, foxglove=not args.no_foxglove) as w:
            for key, msg, t in synthetic_mission(params):
                w.write(key, m.encode(msg), receive_ns=t, msg=msg)
                n += 1
                if n % 5000 == 0 and time.perf_counter() - last_report > 5.0:
                    last_report = time.perf_counter()
                    print(f"writing: {n} messages, {w.stats.bytes / 1e6:.0f} MB, {(t - w.stats.start_ns) / 6e10:.1f} min",
                          file=sys.stderr)
        write_s = time.perf_counter() - t0
        size_mb = os.path.getsize(path) / 1e6
        print(f"wrote {n} messages ({size_mb:.0f} MB) in {write_s:.1f} s", file=sys.stderr)

        t1 = time.perf_counter()
        r = Replayer(path, start_thread=False)
        index_s = time.perf_counter() - t1
        decoded = [0]

        def on_msg(_k, _msg):
            decoded[0] += 1

        r.link.subscribe("sewerdrone/**", on_msg)
        st = r.status()
        rng = np.random.default_rng(args.seed)
        times_ms = []
        for t_seek in rng.integers(st["start_ns"], st["end_ns"], size=args.seeks):
            s0 = time.perf_counter()
            r.seek(int(t_seek))
            times_ms.append((time.perf_counter() - s0) * 1e3)
        s0 = time.perf_counter()
        r.step(1)
        step_ms = (time.perf_counter() - s0) * 1e3
        s0 = time.perf_counter()
        n_events = len(r.events())
        events_s = time.perf_counter() - s0
        r.close()
        out = {
            "minutes": args.minutes,
            "messages": n,
            "indexed_messages": st["messages"],
            "log_mb": round(size_mb, 1),
            "write_s": round(write_s, 2),
            "index_build_s": round(index_s, 3),
            "seeks": len(times_ms),
            "seek_ms_p50": round(float(np.percentile(times_ms, 50)), 2),
            "seek_ms_max": round(float(np.max(times_ms)), 2),
            "step_ms": round(step_ms, 2),
            "events": n_events,
            "events_s": round(events_s, 2),
            "delivered_on_seek": decoded[0],
            "target_seek_ms": 1000.0,
            "ok": bool(np.max(times_ms) < 1000.0),
        }
    finally:
        if tmpdir is not None:
            tmpdir.cleanup()
    if getattr(args, "json", False):
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:>18}: {v}")
    return 0 if out["ok"] else 1
