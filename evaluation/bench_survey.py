"""``sewerdrone bench survey``: accuracy of the shaft survey against the simulator's truth.

Per shaft (random, seeded): a 600–800 mm opening, constant or varying diameter (a neck, then a cone to a
wider section), 3–7 m deep, a ladder 0.10–0.20 m wide standing 0.05–0.15 m out of the wall (the world
keeps 0.2 m to the axis) at a random bearing. The simulator's quadrotor (:class:`sim.vehicle.Quadrotor`:
PX4-like cascade with the gains the onboard bridge sets, gusts in the shaft, visual-odometry drift of
position and heading) takes off over the opening with a phase-1 goal error, descends at 0.35 m/s
holding the axis the shaft localizer (:func:`onboard.descent.shaft.estimate_shaft`) fits, hovers
above the floor (stopped by the ToF's own floor distance), and climbs out. The ToF frames (15 Hz, 2 %
dropped; by default every 3rd is surveyed, ``--frame-step``) are rendered by the simulator (:class:`sim.cameras.TofRenderer`: depth noise σ = 1 cm +
0.5 %, flying pixels at depth edges, a wet floor) at the *true* pose and quantised to millimetres as
the 16UC1 wire format; the onboard side places them with the *autopilot's* (drifting) pose and a camera
model with calibration errors drawn per shaft: focal lengths ±2 %, principal point ±3 px, mount angles
±1°, ToF extrinsics ±5 mm (uniform). Not modelled: multipath near the walls.

Figures: the fitted diameter of every 5 cm bin against the true one (``diameter_rms_mm`` pooled over
all bins of all shafts, per-shaft RMS), the ladder's position around the wall (bearing error × the
wall's radius, ``ladder_position_error_mm``: RMS over shafts, and the max), its width, inset and extent.
The ladder's bearing is compared in the simulator's frame: the autopilot's heading drift is an error
of the survey too.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

TOF_RATE_HZ = 15.0
DESCENT_M_S = 0.35
CLIMB_M_S = 0.5
STOP_ABOVE_FLOOR_M = 0.9


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shafts", type=int, default=50, help="random shafts to survey (default 50)")
    parser.add_argument("--seed", type=int, default=0, help="first seed (shaft i uses seed + i)")
    parser.add_argument("--calibration", choices=("field", "exact"), default="field",
                        help="field: the onboard camera model differs from the rendering one (default); exact: same")
    parser.add_argument("--plots", default="bench-survey", metavar="DIR", help="where to write the plots (default ./bench-survey)")
    parser.add_argument("--no-plots", action="store_true", help="do not write plots")
    parser.add_argument("--frame-step", type=int, default=3,
                        help="survey every k-th ToF frame (default 3: 5 Hz of the 15 Hz stream; 1 = every frame)")
    parser.add_argument("--jobs", type=int, default=1, help="shafts surveyed in parallel processes (default 1)")


@dataclass(frozen=True)
class ShaftOutcome:
    """One shaft's survey against its truth (metres, radians)."""

    seed: int
    depth_m: float
    varying: bool
    opening_diameter_m: float
    bins: int
    bins_fitted: int
    diameter_errors_m: np.ndarray = field(repr=False)
    bin_depths_m: np.ndarray = field(repr=False)
    diameter_rms_m: float = math.nan
    ladder_found: bool = False
    ladder_position_error_m: float = math.nan
    ladder_bearing_error_rad: float = math.nan
    ladder_width_error_m: float = math.nan
    ladder_inset_error_m: float = math.nan
    ladder_top_error_m: float = math.nan
    ladder_bottom_error_m: float = math.nan
    frames: int = 0
    voxels: int = 0
    survey_ms_per_frame: float = 0.0
    wall_time_s: float = 0.0
    focal_error: tuple[float, float] = (0.0, 0.0)
    profile: object = field(default=None, repr=False)
    shaft: object = field(default=None, repr=False)


def random_shaft(rng: np.random.Generator):
    """A random :class:`sim.world.Shaft` with a ladder (the ranges of the module docstring)."""
    from sim.world import Ladder, Shaft

    r0 = float(rng.uniform(0.30, 0.40))
    depth = float(rng.uniform(3.0, 7.0))
    if rng.random() < 0.5:
        profile: tuple = ((0.0, r0),)
    else:
        neck = float(rng.uniform(0.2, 0.5))
        cone = float(rng.uniform(0.5, 1.0))
        wide = float(rng.uniform(r0 + 0.1, 0.6))
        profile = ((0.0, r0), (neck, r0), (min(neck + cone, depth - 0.5), wide))
    r_min = min(p[1] for p in profile)
    inset = min(float(rng.uniform(0.05, 0.15)), r_min - 0.2)
    ladder = Ladder(bearing_rad=float(rng.uniform(-math.pi, math.pi)), width_m=float(rng.uniform(0.10, 0.20)), depth_m=inset)
    centre = (float(rng.uniform(2.0, 6.0)), float(rng.uniform(-2.0, 2.0)))
    return Shaft("survey", centre, depth, profile, ladder)


def perturbed_camera_info(info, rng: np.random.Generator, *, focal=0.02, principal_px=3.0, angle_rad=math.radians(1.0),
                          offset_m=0.005):
    """The camera model the onboard side believes: ``info`` with calibration errors (uniform within the
    bounds); returns ``(info, (fx error, fy error))``."""
    from dataclasses import replace

    from sewerdrone.geometry import rot_x, rot_y, rot_z

    K = info.K_matrix().copy()
    ex, ey = (float(rng.uniform(-focal, focal)) for _ in range(2))
    K[0, 0] *= 1 + ex
    K[1, 1] *= 1 + ey
    K[0, 2] += float(rng.uniform(-principal_px, principal_px))
    K[1, 2] += float(rng.uniform(-principal_px, principal_px))
    a = rng.uniform(-angle_rad, angle_rad, 3)
    T = info.T_base_optical_matrix().copy()
    dR = rot_z(float(a[2])) @ rot_y(float(a[1])) @ rot_x(float(a[0]))
    T[:3, :3] = dR @ T[:3, :3]
    T[:3, 3] += rng.uniform(-offset_m, offset_m, 3)
    return replace(info, K=tuple(float(v) for v in K.ravel()), T_base_optical=tuple(float(v) for v in T.ravel())), (ex, ey)


def survey_one(seed: int, *, calibration: str = "field", frame_step: int = 1) -> ShaftOutcome:
    """Fly one random shaft, survey it, compare with its truth; ``frame_step`` k > 1 renders, localizes and
    fuses every k-th ToF frame only (15/k Hz; the vehicle still steps at 15 Hz)."""
    from dataclasses import replace

    from onboard.descent.shaft import estimate_shaft
    from onboard.descent.survey import SurveyCloud, fit_profile
    from onboard.mavlink_bridge import BridgeSettings
    from sewerdrone.geometry import T_map_base
    from sim.cameras import TofRenderer, tof_camera_info
    from sim.vehicle import Quadrotor, VehicleParams
    from sim.world import World

    t_wall = time.perf_counter()
    rng = np.random.default_rng([int(seed), 17])
    shaft = random_shaft(rng)
    world = World(shafts=(shaft,), seed=int(seed))
    true_info = tof_camera_info(rate_hz=TOF_RATE_HZ)
    if calibration == "field":
        info, focal_err = perturbed_camera_info(true_info, rng)
    else:
        info, focal_err = true_info, (0.0, 0.0)
    renderer = TofRenderer(world, true_info, seed=int(seed), dropout_prob=0.02)
    T_bo_true = true_info.T_base_optical_matrix()
    T_bo = info.T_base_optical_matrix()
    cx, cy = shaft.center_xy_m
    start = (cx + float(rng.normal(0, 0.02)), cy + float(rng.normal(0, 0.02)), 2.0)
    quad = Quadrotor(VehicleParams(), seed=int(seed), position_m=start, yaw_rad=float(rng.uniform(-math.pi, math.pi)))
    g = BridgeSettings().xy_gains()
    quad.set_xy_gains(pos_p=g["MPC_XY_P"], vel_p=g["MPC_XY_VEL_P_ACC"], vel_i=g["MPC_XY_VEL_I_ACC"], vel_d=g["MPC_XY_VEL_D_ACC"])
    quad.set_armed(True)
    quad.set_setpoint(position_m=start)
    cloud = SurveyCloud()
    dt = 1.0 / TOF_RATE_HZ
    phase, hold_until = "hover", 2.0
    sp_xy = np.array(start[:2])
    survey_s = 0.0
    frames = 0
    t = 0.0
    tick = 0
    floor_z = -shaft.depth_m + shaft.water_depth_m
    while t < 120.0:
        quad.step(dt, in_shaft=quad.true_state.position_m[2] < 0, featureless=quad.true_state.position_m[2] < 0.5,
                  ground_z_m=floor_z)
        t += dt
        tick += 1
        ts, rs = quad.true_state, quad.reported_state()
        est_pos = np.asarray(rs.position_m, dtype=float)
        if tick % frame_step:
            continue
        depth = renderer.render(T_map_base(ts.position_m, ts.orientation_wxyz) @ T_bo_true)
        if depth is not None:
            depth = np.round(depth * 1000.0) / 1000.0  # 16UC1 millimetres on the wire
            T_onboard = T_map_base(rs.position_m, rs.orientation_wxyz) @ T_bo
            fit = estimate_shaft(depth, info, T_onboard)
            if fit:
                sp_xy = est_pos[:2] + np.asarray(fit.offset_m)
                t0 = time.perf_counter()
                cloud.add_frame(depth, info, T_onboard, fit.axis_xy_m)
                survey_s += time.perf_counter() - t0
                frames += 1
            centre = depth[depth.shape[0] // 2 - 6: depth.shape[0] // 2 + 6, depth.shape[1] // 2 - 6: depth.shape[1] // 2 + 6]
            floor_dist = float(np.nanmedian(centre)) if np.isfinite(centre).any() else math.inf
        else:
            floor_dist = math.inf
        if phase == "hover" and t >= hold_until:
            phase = "descend"
        elif phase == "descend" and floor_dist < STOP_ABOVE_FLOOR_M:
            phase, hold_until = "bottom", t + 2.0
        elif phase == "bottom" and t >= hold_until:
            phase = "climb"
        elif phase == "climb" and ts.position_m[2] > 1.0:
            break
        vz = {"descend": -DESCENT_M_S, "climb": CLIMB_M_S}.get(phase, 0.0)
        if vz:
            quad.set_setpoint(position_m=(sp_xy[0], sp_xy[1], math.nan), velocity_m_s=(math.nan, math.nan, vz))
        else:
            quad.set_setpoint(position_m=(sp_xy[0], sp_xy[1], est_pos[2]))
    pts, counts, vertical = cloud.points()
    t0 = time.perf_counter()
    prof = fit_profile(pts, counts, vertical)
    survey_s += time.perf_counter() - t0
    errs, depths = [], []
    for b in prof.fitted_bins():
        if b.depth_hi_m > shaft.depth_m - shaft.water_depth_m:
            continue
        ds = np.linspace(b.depth_lo_m, b.depth_hi_m, 11)
        true_d = 2.0 * float(np.mean([shaft.radius_at(d) for d in ds]))
        errs.append(b.diameter_m - true_d)
        depths.append(b.depth_m)
    errs_a, depths_a = np.asarray(errs), np.asarray(depths)
    lad = prof.ladder
    kw: dict = {}
    if lad:
        L = shaft.ladder
        db = math.atan2(math.sin(lad.bearing_rad - L.bearing_rad), math.cos(lad.bearing_rad - L.bearing_rad))
        mid = 0.5 * (lad.top_depth_m + lad.bottom_depth_m)
        kw = dict(ladder_found=True, ladder_bearing_error_rad=db, ladder_position_error_m=abs(db) * shaft.radius_at(mid),
                  ladder_width_error_m=lad.width_m - L.width_m, ladder_inset_error_m=lad.inset_m - L.depth_m,
                  ladder_top_error_m=lad.top_depth_m - 0.0,
                  ladder_bottom_error_m=lad.bottom_depth_m - (shaft.depth_m - shaft.water_depth_m))
    return ShaftOutcome(
        seed=int(seed), depth_m=shaft.depth_m, varying=len(shaft.radius_profile) > 2, opening_diameter_m=2 * shaft.opening_radius_m,
        bins=len(prof.bins), bins_fitted=len(prof.fitted_bins()), diameter_errors_m=errs_a, bin_depths_m=depths_a,
        diameter_rms_m=float(np.sqrt(np.mean(errs_a ** 2))) if len(errs_a) else math.nan,
        frames=frames, voxels=len(cloud), survey_ms_per_frame=1e3 * survey_s / max(frames, 1),
        wall_time_s=time.perf_counter() - t_wall, focal_error=focal_err, profile=prof, shaft=shaft, **kw,
    )


def summarise(outcomes: list[ShaftOutcome]) -> dict:
    """The JSON figures of a list of outcomes (mm where named so)."""
    errs = np.concatenate([o.diameter_errors_m for o in outcomes]) if outcomes else np.zeros(0)
    lad = [o for o in outcomes if o.ladder_found]
    pos = np.array([o.ladder_position_error_m for o in lad])
    per = np.array([o.diameter_rms_m for o in outcomes if np.isfinite(o.diameter_rms_m)])
    depth_cov = [o.bins_fitted * 0.05 / max(o.depth_m, 1e-9) for o in outcomes]

    def mm(x: float) -> float | None:
        return round(1e3 * float(x), 2) if np.isfinite(x) else None

    return {
        "shafts": len(outcomes),
        "bins": int(len(errs)),
        "diameter_rms_mm": mm(np.sqrt(np.mean(errs ** 2))) if len(errs) else None,
        "diameter_bias_mm": mm(np.mean(errs)) if len(errs) else None,
        "diameter_abs_p95_mm": mm(np.percentile(np.abs(errs), 95)) if len(errs) else None,
        "diameter_abs_max_mm": mm(np.max(np.abs(errs))) if len(errs) else None,
        "diameter_rms_per_shaft_median_mm": mm(np.median(per)) if len(per) else None,
        "diameter_rms_per_shaft_max_mm": mm(np.max(per)) if len(per) else None,
        "depth_fitted_fraction_median": round(float(np.median(depth_cov)), 3) if depth_cov else None,
        "ladders_found": len(lad),
        "ladder_position_error_mm": mm(np.sqrt(np.mean(pos ** 2))) if len(pos) else None,
        "ladder_position_error_max_mm": mm(np.max(pos)) if len(pos) else None,
        "ladder_width_error_rms_mm": mm(np.sqrt(np.mean([o.ladder_width_error_m ** 2 for o in lad]))) if lad else None,
        "ladder_inset_error_rms_mm": mm(np.sqrt(np.mean([o.ladder_inset_error_m ** 2 for o in lad]))) if lad else None,
        "ladder_bottom_error_median_mm": mm(np.median([o.ladder_bottom_error_m for o in lad])) if lad else None,
        "frames_per_shaft_median": int(np.median([o.frames for o in outcomes])) if outcomes else 0,
        "survey_ms_per_frame_median": round(float(np.median([o.survey_ms_per_frame for o in outcomes])), 2) if outcomes else None,
        "wall_time_per_shaft_s_median": round(float(np.median([o.wall_time_s for o in outcomes])), 2) if outcomes else None,
    }


def write_plots(outcomes: list[ShaftOutcome], directory: str | Path) -> list[str]:
    """Diameter error against depth, the error distributions, and the worst shaft's profile and map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for o in outcomes:
        ax.plot(1e3 * o.diameter_errors_m, o.bin_depths_m, ".", ms=2, alpha=0.5, color="tab:orange" if o.varying else "tab:blue")
    ax.axvline(-10, color="k", lw=0.8, ls="--")
    ax.axvline(10, color="k", lw=0.8, ls="--")
    ax.invert_yaxis()
    ax.set_xlabel("fitted − true diameter (mm)")
    ax.set_ylabel("depth below the street (m)")
    ax.set_title(f"Survey diameter error per 5 cm bin, {len(outcomes)} shafts (orange: varying diameter)")
    fig.tight_layout()
    files.append(str(out / "survey_diameter_error_vs_depth.png"))
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    fig, axs = plt.subplots(1, 2, figsize=(9, 3.6))
    per = [1e3 * o.diameter_rms_m for o in outcomes if np.isfinite(o.diameter_rms_m)]
    axs[0].hist(per, bins=20, color="tab:blue")
    axs[0].set_xlabel("diameter RMS error per shaft (mm)")
    axs[0].set_ylabel("shafts")
    lad = [1e3 * o.ladder_position_error_m for o in outcomes if o.ladder_found]
    axs[1].hist(lad, bins=20, color="tab:green")
    axs[1].set_xlabel("ladder position error along the wall (mm)")
    fig.tight_layout()
    files.append(str(out / "survey_error_histograms.png"))
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    worst = max((o for o in outcomes if np.isfinite(o.diameter_rms_m)), key=lambda o: o.diameter_rms_m, default=None)
    if worst is not None and worst.profile is not None:
        files.append(str(out / "survey_worst_shaft.png"))
        from groundstation.survey import plot_profile

        plot_profile(worst.profile, files[-1], truth=worst.shaft, title=f"seed {worst.seed}: RMS {1e3 * worst.diameter_rms_m:.1f} mm")
    return files


def run(args: argparse.Namespace) -> int:
    if args.shafts < 1:
        print("error: --shafts must be at least 1", file=sys.stderr)
        return 2
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:
        pass
    from tqdm import tqdm

    if args.frame_step < 1 or args.jobs < 1:
        print("error: --frame-step and --jobs must be at least 1", file=sys.stderr)
        return 2
    import functools

    outcomes: list[ShaftOutcome] = []
    t0 = time.perf_counter()
    one = functools.partial(survey_one, calibration=args.calibration, frame_step=args.frame_step)
    seeds = [args.seed + i for i in range(args.shafts)]
    pool = None
    if args.jobs > 1:
        import multiprocessing

        pool = multiprocessing.get_context("spawn").Pool(args.jobs)
        results = pool.imap(one, seeds)  # in seed order: the same figures on any number of jobs
    else:
        results = map(one, seeds)
    bar = tqdm(results, total=len(seeds), desc="survey", unit="shaft", file=sys.stderr, mininterval=1.0)
    for o in bar:
        outcomes.append(o)
        errs = np.concatenate([x.diameter_errors_m for x in outcomes])
        bar.set_postfix(diam_rms_mm=f"{1e3 * np.sqrt(np.mean(errs ** 2)):.1f}" if len(errs) else "-",
                        ladder=sum(x.ladder_found for x in outcomes))
    if pool is not None:
        pool.close()
        pool.join()
    out = summarise(outcomes)
    out.update({"frame_step": args.frame_step, "calibration": args.calibration, "seed": args.seed, "wall_time_s": round(time.perf_counter() - t0, 1),
                "load_average_1min": round(os.getloadavg()[0], 2)})
    if not args.no_plots:
        out["plots"] = write_plots(outcomes, args.plots)
    if getattr(args, "json", False):
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:36s} {v}")
        print("targets: diameter_rms_mm ≤ 10, ladder_position_error_mm ≤ 20")
    return 0
