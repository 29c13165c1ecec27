"""``sewerdrone bench replay``: log size per minute, recorder drops, and seek time on a long log.

Two parts:

1. **Recorder at the demo's rates, in real time** (``--record-s``, default 30 s): the simulator's own
   renderers draw a pool of tracking (640×480 mono8, noisy) and ToF (224×172 mm) frames along a
   demo-like flight; they go out at 30 Hz and 15 Hz over an in-memory link, with the rest of a
   scripted mission (vehicle state 50 Hz, detections per frame, plans, shaft estimates, health,
   truth), into :class:`~groundstation.logs.recorder.MissionRecorder` with the ground station's
   JPEG quality. Printed: MB per minute of the log, messages dropped by the recorder (target 0),
   its largest backlog, and the 15-minute extrapolation (target ≤ 600 MB).
2. **Seek on a long log** (``--minutes``, default 30): a synthetic mission (real JPEG frames of
   ``--jpeg-bytes``) written through the recorder's writer, opened for replay (index build), random
   seeks each delivering the state at the new time to a decoding subscriber. Target: every seek
   under 1 s.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import tempfile
import time

log = logging.getLogger(__name__)

#: The demo mission the size target is stated for (issue 12): 15 minutes, at most 600 MB.
TARGET_MINUTES = 15.0
TARGET_MB = 600.0


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--minutes", type=float, default=30.0, help="length of the synthetic mission for seeks (default 30)")
    parser.add_argument("--seeks", type=int, default=50, help="random seeks to time (default 50)")
    parser.add_argument("--jpeg-bytes", type=int, default=25_000, help="size of a synthetic tracking frame (default 25000)")
    parser.add_argument("--record-s", type=float, default=30.0,
                        help="seconds of real-time recording at the demo's rates (default 30; 0 = skip)")
    parser.add_argument("--no-foxglove", action="store_true", help="write no Foxglove JSON views")
    parser.add_argument("--keep", metavar="FILE", help="write the long log here and keep it (default: a temporary file)")
    parser.add_argument("--seed", type=int, default=0)


def _frame_pools(n_tracking: int = 48, n_tof: int = 24):
    """Frames drawn by the simulator's renderers along a demo-like flight (street at 2 m, over the
    shaft, down it): (tracking uint8 arrays, ToF float metres arrays, tracking info, ToF info)."""
    import numpy as np

    from sewerdrone.geometry import T_map_base
    from sim.cameras import TofRenderer, TrackingRenderer, tof_camera_info, tracking_camera_info
    from sim.scenario import default_scenario

    world = default_scenario()
    s = world.shafts[0]
    cx, cy = s.center_xy_m
    tr_info, tof_info = tracking_camera_info(), tof_camera_info()
    tracking, tof = TrackingRenderer(world, tr_info, seed=1), TofRenderer(world, tof_info, seed=1)

    def pose(f: float):
        if f < 0.4:
            p = (f / 0.4 * cx, f / 0.4 * cy, 2.0)
        elif f < 0.6:
            p = (cx, cy, 2.0 - 2.0 * (f - 0.4) / 0.2)
        else:
            p = (cx, cy, -(f - 0.6) / 0.4 * (s.depth_m - 1.0))
        yaw = 0.05 * math.sin(7 * f)
        return T_map_base(p, (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)))

    tr = [tracking.render(pose(i / n_tracking) @ tr_info.T_base_optical_matrix()) for i in range(n_tracking)]
    depth = []
    for i in range(n_tof):
        d = tof.render(pose(i / n_tof) @ tof_info.T_base_optical_matrix())
        if d is not None:
            depth.append(np.asarray(d, dtype=np.float32))
    return tr, depth, tr_info, tof_info


def record_at_demo_rates(seconds: float, *, foxglove: bool = True, seed: int = 0, path: str | None = None) -> dict:
    """Stream a scripted mission with simulator-rendered frames at the demo's rates, in real time,
    through an in-memory link into a :class:`MissionRecorder`; its size per minute and drops."""
    from sewerdrone import messages as m
    from sewerdrone.link import InMemoryLink

    from evaluation.synth_logs import SynthParams, synthetic_mission
    from groundstation.logs.recorder import RECORD_JPEG_QUALITY, MissionRecorder

    tr_pool, tof_pool, _ti, _fi = _frame_pools()
    tmp = None
    if path is None:
        tmp = tempfile.TemporaryDirectory(prefix="sewerdrone-bench-rec-")
        path = os.path.join(tmp.name, "recorded.mcap")
    try:
        link = InMemoryLink()
        drone = link.peer()
        rec = MissionRecorder(path, jpeg_quality=RECORD_JPEG_QUALITY, foxglove=foxglove, chunk_size=1024 * 1024)
        rec.attach(link)
        params = SynthParams(duration_s=seconds, drone_id="bench", image_hw=(480, 640), depth_hw=(172, 224),
                             hold_at=0.6, collision_at=0.8, seed=seed,
                             start_ns=(time.time_ns() // 1_000_000_000) * 1_000_000_000)
        wall0 = time.monotonic()
        t0 = params.start_ns
        sent = 0
        lag_max = 0.0
        n_tr = n_tof = 0
        for key, msg, t in synthetic_mission(params):
            if isinstance(msg, m.Image):
                h = msg.header
                if msg.camera == "tracking":
                    msg = m.image_from_array(tr_pool[n_tr % len(tr_pool)], stamp_ns=h.stamp_ns, camera="tracking",
                                             frame_id=h.frame_id, seq=h.seq)
                    n_tr += 1
                else:
                    msg = m.image_from_array(tof_pool[n_tof % len(tof_pool)], stamp_ns=h.stamp_ns, camera="tof",
                                             frame_id=h.frame_id, seq=h.seq)
                    n_tof += 1
            due = wall0 + (t - t0) / 1e9
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
            else:
                lag_max = max(lag_max, now - due)
            drone.publish_raw(key, m.encode(msg))
            sent += 1
        wall = time.monotonic() - wall0
        rec.close()
        size = os.path.getsize(path)
        mb_min = size / 1e6 / (seconds / 60.0)
        return {
            "record_s": round(seconds, 1),
            "record_wall_s": round(wall, 1),
            "record_sender_lag_max_s": round(lag_max, 3),
            "record_messages_sent": sent,
            "record_messages_written": rec.stats.messages,
            "record_tracking_frames": n_tr,
            "record_tof_frames": n_tof,
            "record_jpeg_quality": RECORD_JPEG_QUALITY,
            "record_mb": round(size / 1e6, 2),
            "record_mb_per_min": round(mb_min, 1),
            "record_dropped": rec.dropped,
            "record_write_errors": rec.write_errors,
            "record_max_backlog_mb": round(rec.max_backlog_bytes / 1e6, 2),
            "record_15min_mb": round(mb_min * TARGET_MINUTES, 0),
            "record_ok": bool(rec.dropped == 0 and mb_min * TARGET_MINUTES <= TARGET_MB),
        }
    finally:
        if tmp is not None:
            tmp.cleanup()


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from sewerdrone import messages as m

    from evaluation.synth_logs import SynthParams, synthetic_mission
    from groundstation.logs.replay import Replayer
    from groundstation.logs.writer import LogWriter

    if not args.minutes > 0 or args.seeks < 1 or args.jpeg_bytes < 100 or args.record_s < 0:
        print("error: --minutes must be > 0, --seeks ≥ 1, --jpeg-bytes ≥ 100, --record-s ≥ 0", file=sys.stderr)
        return 2
    out: dict = {}
    print(f"load average: {' '.join(f'{x:.2f}' for x in os.getloadavg())}", file=sys.stderr)
    if args.record_s > 0:
        print(f"recording {args.record_s:.0f} s at the demo's rates (real time)...", file=sys.stderr)
        out.update(record_at_demo_rates(args.record_s, foxglove=not args.no_foxglove, seed=args.seed))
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
                    print(f"writing: {n} messages, {w.stats.stored_bytes / 1e6:.0f} MB stored (before chunk compression), {(t - w.stats.start_ns) / 6e10:.1f} min",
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
        out.update({
            "minutes": args.minutes,
            "messages": n,
            "indexed_messages": st["messages"],
            "log_mb": round(size_mb, 1),
            "log_mb_per_min": round(size_mb / args.minutes, 1),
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
        })
        out["ok"] = bool(np.max(times_ms) < 1000.0) and out.get("record_ok", True)
        out["load_average"] = round(os.getloadavg()[0], 2)
    finally:
        if tmpdir is not None:
            tmpdir.cleanup()
    if getattr(args, "json", False):
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:>24}: {v}")
    return 0 if out["ok"] else 1
