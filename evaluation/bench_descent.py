"""``sewerdrone bench descent``: planner and shaft-fit time per 224×172 frame, and their accuracy.

Frames are ray-cast (``evaluation.raycast``) from randomized shafts (radius 0.3–0.4 m, constant
or varying, ladder or not, 4.5–8 m deep) at randomized positions along a descent (lateral offset up
to 8 cm), with depth noise and dropouts. Timing is per call on one thread (OpenCV limited to one).

Accuracy: the shaft localizer's offset error against the true axis; the planner's accepted centres
against the safe zone's axis (constant-diameter shafts, where that axis is one vertical line) and,
for every shaft, the gap between the drone's side at each accepted centre and the nearest wall or
ladder (``centre_side_clearance_min_m``; negative would be a contact).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time

log = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=200, help="number of ray-cast frames (default 200)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--repeat", type=int, default=3, help="timed calls per frame; the median counts (default 3)")
    parser.add_argument("--no-pin", action="store_true", help="don't pin the process to one core")


def random_frame(rng, info):
    """One randomized (scene, T_map_optical, depth) for benchmarks and Monte Carlo checks."""
    import numpy as np

    from evaluation.raycast import ShaftScene, render_depth
    from sewerdrone.geometry import T_map_base, matrix_to_quat_wxyz, rot_z

    r = float(rng.uniform(0.3, 0.4))
    depth_m = float(rng.uniform(4.5, 8.0))
    if rng.random() < 0.5:
        nodes = ((0.0, r),)
    else:
        neck = float(rng.uniform(0.6, 1.5))
        nodes = ((0.0, r), (-neck, r), (-neck - 0.5, r + float(rng.uniform(0.1, 0.3))), (-depth_m, r + 0.2))
    ladder = float(rng.uniform(-math.pi, math.pi)) if rng.random() < 0.7 else None
    axis = (float(rng.uniform(-3, 3)), float(rng.uniform(-3, 3)))
    scene = ShaftScene(axis_xy_m=axis, radius_nodes=nodes, depth_m=depth_m, ladder_bearing_rad=ladder)
    z = float(rng.uniform(-depth_m + 1.2, 2.0))
    off = rng.uniform(-0.08, 0.08, size=2)
    pos = (axis[0] + off[0], axis[1] + off[1], z)
    yaw = float(rng.uniform(-math.pi, math.pi))
    T = T_map_base(pos, matrix_to_quat_wxyz(rot_z(yaw))) @ info.T_base_optical_matrix()
    depth = render_depth(scene, info, T, noise_m=0.004, noise_per_m=0.003, dropout=0.01, rng=rng)
    return scene, np.asarray(pos), T, depth


def _pct(values, q):
    import numpy as np

    return float(np.percentile(values, q)) if len(values) else float("nan")


def run(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from onboard.descent.planner import DescentParams, plan_descent
    from evaluation.raycast import ladder_safe_zone_center, tof_camera_info, wall_clearance
    from onboard.descent.shaft import estimate_shaft

    if args.frames < 1:
        print("--frames must be at least 1", file=sys.stderr)
        return 2
    cv2.setNumThreads(1)
    pinning = "not pinned"
    if not getattr(args, "no_pin", False):
        try:  # "on one core": the last core this process may use, one OpenCV thread
            core = sorted(os.sched_getaffinity(0))[-1]
            os.sched_setaffinity(0, {core})
            pinning = f"pinned to CPU {core}, 1 OpenCV thread"
        except (AttributeError, OSError) as exc:
            pinning = f"could not pin ({exc})"
    rng = np.random.default_rng(args.seed)
    info = tof_camera_info()
    plan_ms, plan_wall_ms, shaft_ms, off_err, centre_err, clear = [], [], [], [], [], []
    plan_ok = shaft_ok = 0
    for i in range(args.frames):
        scene, pos, T, depth = random_frame(rng, info)
        tp, tw, ts = [], [], []
        for _ in range(max(1, args.repeat)):  # CPU time of this thread: what the planner itself costs
            w0, t0 = time.perf_counter(), time.thread_time()
            plan = plan_descent(depth, info, T)
            w1, t1 = time.perf_counter(), time.thread_time()
            fit = estimate_shaft(depth, info, T)
            t2 = time.thread_time()
            tp.append((t1 - t0) * 1e3)
            tw.append((w1 - w0) * 1e3)
            ts.append((t2 - t1) * 1e3)
        plan_ms.append(float(np.median(tp)))
        plan_wall_ms.append(float(np.median(tw)))
        shaft_ms.append(float(np.median(ts)))
        if plan:
            plan_ok += 1
            constant = len(set(r for _, r in scene.radius_nodes)) == 1
            for iv in plan.accepted:
                z = float(iv.point_m[2])
                if z < 0:
                    clear.append(wall_clearance(scene, iv.point_m[:2], z) - DescentParams().drone_radius_m)
                if constant:  # the safe zone's axis is one vertical line only in a constant shaft
                    goal = ladder_safe_zone_center(scene)
                    centre_err.append(float(np.linalg.norm(np.asarray(iv.point_m[:2]) - goal)))
        if fit:
            shaft_ok += 1
            true_off = np.asarray(scene.axis_xy_m) - pos[:2]
            off_err.append(float(np.linalg.norm(fit.offset_m - true_off)))
        if (i + 1) % 20 == 0 or i + 1 == args.frames:
            print(f"\r{i + 1}/{args.frames} frames", end="", file=sys.stderr, flush=True)
    print("", file=sys.stderr)
    out = {
        "frames": args.frames,
        "plan_ms_median": round(_pct(plan_ms, 50), 3),
        "plan_ms_p95": round(_pct(plan_ms, 95), 3),
        "plan_wall_ms_median": round(_pct(plan_wall_ms, 50), 3),
        "shaft_ms_median": round(_pct(shaft_ms, 50), 3),
        "shaft_ms_p95": round(_pct(shaft_ms, 95), 3),
        "total_ms_median": round(_pct(np.add(plan_ms, shaft_ms), 50), 3),
        "plan_success_rate": round(plan_ok / args.frames, 4),
        "shaft_success_rate": round(shaft_ok / args.frames, 4),
        "shaft_offset_err_median_m": round(_pct(off_err, 50), 4),
        "shaft_offset_err_p95_m": round(_pct(off_err, 95), 4),
        "shaft_offset_err_max_m": round(max(off_err), 4) if off_err else None,
        "centre_err_median_m": round(_pct(centre_err, 50), 4),
        "centre_err_p95_m": round(_pct(centre_err, 95), 4),
        "centre_side_clearance_min_m": round(min(clear), 4) if clear else None,
        "timing": "CPU time (time.thread_time) of one thread",
        "pinning": pinning,
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    if getattr(args, "json", False):
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:28s} {v}")
    return 0
