"""``sewerdrone bench descent``: the whole per-frame descent work (plan and shaft fit) per 224×172 frame,
with its split, and its accuracy.

Frames come from the camera that flies (:func:`sewerdrone.cameras.tof_camera_info`: 224×172, f = 110 px,
0.5–4 m) rendered by the simulator's ToF renderer (:class:`sim.cameras.TofRenderer`: noise σ = 1 cm +
0.5 %, flying pixels at depth edges, water drops) in randomized shafts (radius 0.3–0.4 m, constant or
varying, ladder or not, 4.5–8 m deep) at randomized positions along a descent (lateral offset up to
8 cm, any yaw). Per frame the descent node's work is timed as one piece (``plan_descent`` then
``estimate_shaft`` on the same frame, CPU time of one thread, OpenCV limited to one thread), and each
part on its own; the median of ``--repeat`` calls counts.

Accuracy: the shaft localizer's offset error against the true axis; the planner's accepted centres
against the safe zone's axis (constant-diameter shafts, where that axis is one vertical line) and,
for every shaft, the gap between the airframe's body (:mod:`sewerdrone.airframe`, level, at the frame's
yaw) at each accepted centre and the nearest wall or ladder (``centre_side_clearance_min_m``,
:func:`evaluation.metrics.body_clearance_m`; negative would be a contact).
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
    parser.add_argument("--frames", type=int, default=200, help="number of rendered frames (default 200)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--repeat", type=int, default=3, help="timed calls per frame; the median counts (default 3)")
    parser.add_argument("--no-pin", action="store_true", help="don't pin the process to one core")


def random_frame(rng, info):
    """One randomized ``(scene, position_m, yaw_rad, T_map_optical, depth)`` seen by the ToF camera
    ``info`` through the simulator's renderer, for benchmarks and Monte Carlo checks."""
    import numpy as np

    from evaluation.scenes import ShaftScene
    from sewerdrone.geometry import T_map_base, matrix_to_quat_wxyz, rot_z
    from sim.cameras import TofRenderer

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
    depth = TofRenderer(scene.world, info, seed=int(rng.integers(1 << 31))).render(T)
    return scene, np.asarray(pos), yaw, T, depth


def _pct(values, q):
    import numpy as np

    return float(np.percentile(values, q)) if len(values) else float("nan")


def run(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from evaluation.metrics import body_clearance_m, ladder_safe_zone_center
    from onboard.descent.planner import plan_descent
    from onboard.descent.shaft import estimate_shaft
    from onboard.descent.shaft import uses_native as shaft_uses_native
    from sewerdrone.cameras import tof_camera_info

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
    plan_ms, plan_wall_ms, shaft_ms, frame_ms, frame_wall_ms = [], [], [], [], []
    off_err, centre_err, clear = [], [], []
    plan_ok = shaft_ok = 0
    for i in range(args.frames):
        scene, pos, yaw, T, depth = random_frame(rng, info)
        tp, tw, ts, tf, tfw = [], [], [], [], []
        for _ in range(max(1, args.repeat)):  # CPU time of this thread: what the descent work itself costs
            w0, t0 = time.perf_counter(), time.thread_time()
            plan = plan_descent(depth, info, T)
            w1, t1 = time.perf_counter(), time.thread_time()
            fit = estimate_shaft(depth, info, T)
            w2, t2 = time.perf_counter(), time.thread_time()
            tp.append((t1 - t0) * 1e3)
            tw.append((w1 - w0) * 1e3)
            ts.append((t2 - t1) * 1e3)
            tf.append((t2 - t0) * 1e3)
            tfw.append((w2 - w0) * 1e3)
        plan_ms.append(float(np.median(tp)))
        plan_wall_ms.append(float(np.median(tw)))
        shaft_ms.append(float(np.median(ts)))
        frame_ms.append(float(np.median(tf)))
        frame_wall_ms.append(float(np.median(tfw)))
        if plan:
            plan_ok += 1
            constant = len(set(r for _, r in scene.radius_nodes)) == 1
            for iv in plan.accepted:
                z = float(iv.point_m[2])
                if z < 0:
                    q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
                    clear.append(body_clearance_m(scene, iv.point_m, q))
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
        "camera": f"{info.width}x{info.height} f={info.K[0]:.0f} px (sewerdrone.cameras.tof_camera_info), simulator's TofRenderer",
        "frame_ms_median": round(_pct(frame_ms, 50), 3),
        "frame_ms_p95": round(_pct(frame_ms, 95), 3),
        "frame_wall_ms_median": round(_pct(frame_wall_ms, 50), 3),
        "plan_ms_median": round(_pct(plan_ms, 50), 3),
        "plan_ms_p95": round(_pct(plan_ms, 95), 3),
        "plan_wall_ms_median": round(_pct(plan_wall_ms, 50), 3),
        "shaft_ms_median": round(_pct(shaft_ms, 50), 3),
        "shaft_ms_p95": round(_pct(shaft_ms, 95), 3),
        "split_plan_share": round(float(np.sum(plan_ms) / max(np.sum(plan_ms) + np.sum(shaft_ms), 1e-12)), 3),
        "plan_success_rate": round(plan_ok / args.frames, 4),
        "shaft_success_rate": round(shaft_ok / args.frames, 4),
        "shaft_offset_err_median_m": round(_pct(off_err, 50), 4),
        "shaft_offset_err_p95_m": round(_pct(off_err, 95), 4),
        "shaft_offset_err_max_m": round(max(off_err), 4) if off_err else None,
        "centre_err_median_m": round(_pct(centre_err, 50), 4),
        "centre_err_p95_m": round(_pct(centre_err, 95), 4),
        "centre_side_clearance_min_m": round(min(clear), 4) if clear else None,
        "timing": "CPU time (time.thread_time) of one thread",
        "shaft_native": bool(shaft_uses_native()),  # the shaft fit's C kernel (else its NumPy path)
        "pinning": pinning,
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    if getattr(args, "json", False):
        print(json.dumps(out))
    else:
        print(f"per frame (plan + shaft fit): median {out['frame_ms_median']} ms CPU, p95 {out['frame_ms_p95']} ms; "
              f"split: plan {out['plan_ms_median']} ms, shaft fit {out['shaft_ms_median']} ms (medians)")
        for k, v in out.items():
            print(f"{k:28s} {v}")
    return 0
