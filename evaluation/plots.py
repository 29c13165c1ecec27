"""Figures of the descent evaluation, like the thesis's figures 5.6 and 5.14–5.18 (matplotlib, Agg).

* ``descent_path_<k>.png``: the flown path in 3D with the shaft and the safe zone, and x, y against
  depth with the safe zone's bounds (thesis fig. 5.6 / 5.18).
* ``depth_intervals.png``: one ToF frame's depth histogram with the equal-count interval edges
  (fig. 5.14), the frame coloured by interval (fig. 5.15), the accumulated dilated masks with their
  free-area centres and the true safe-zone centre (figs. 5.16–5.17).
* ``lateral_summary.png``: per-run maximum and RMS lateral deviation, and minimum side clearance.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_figures(runs, out_dir: Path, *, plot_runs: int = 3) -> list[str]:
    """Write the figures for ``runs`` (``RunResult``) into ``out_dir``; returns their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, r in enumerate(runs[:plot_runs]):
        paths.append(str(path_figure(r, out_dir / f"descent_path_{k}.png")))
    if runs:
        paths.append(str(intervals_figure(runs[0].scene, out_dir / "depth_intervals.png")))
        paths.append(str(summary_figure(runs, out_dir / "lateral_summary.png")))
    return paths


def path_figure(run, path: Path) -> Path:
    from evaluation.metrics import ladder_safe_zone_center, safe_zone_radius
    from sewerdrone.airframe import AIRFRAME

    plt = _plt()
    scene, tr = run.scene, run.trajectory
    safe = ladder_safe_zone_center(scene)
    safe_r = max(safe_zone_radius(scene) - AIRFRAME.radius_m, 0.0)  # the body's centre, any yaw
    a = np.asarray(scene.axis_xy_m)
    fig = plt.figure(figsize=(12, 6))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    th = np.linspace(0, 2 * np.pi, 48)
    zs = np.linspace(-scene.depth_m, 0.0, 12)
    for z in zs:
        r = float(scene.radius_at(z))
        ax.plot(a[0] + r * np.cos(th), a[1] + r * np.sin(th), np.full_like(th, z), color="tab:red", lw=0.5, alpha=0.5)
        ax.plot(safe[0] + safe_r * np.cos(th), safe[1] + safe_r * np.sin(th), np.full_like(th, z), color="tab:green",
                lw=0.6, alpha=0.6)
    if scene.ladder_bearing_rad is not None:
        b = scene.ladder_bearing_rad
        rr = scene.min_radius_m - scene.ladder_protrusion_m
        ax.plot([a[0] + rr * math.cos(b)] * 2, [a[1] + rr * math.sin(b)] * 2, [-scene.depth_m, 0], color="k", lw=3,
                label="ladder (inner face)")
    if tr is not None and len(tr):
        ax.plot(tr[:, 1], tr[:, 2], tr[:, 3], color="tab:blue", lw=1.2, label="flown (true)")
        if run.drift:
            ax.plot(tr[:, 4], tr[:, 5], tr[:, 6], color="tab:orange", lw=0.8, label="autopilot estimate")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title("path, shaft (red) and safe zone (green)")
    ax.legend(loc="upper left", fontsize=8)
    for j, (name, col) in enumerate((("x", 1), ("y", 2))):
        axj = fig.add_subplot(2, 2, 2 + 2 * j)
        if tr is not None and len(tr):
            axj.plot(tr[:, 3], tr[:, col] - safe[j], color="tab:blue", lw=1.0, label="flown − safe axis")
        axj.axhline(safe_r, color="tab:green", ls="--", lw=1, label="safe zone")
        axj.axhline(-safe_r, color="tab:green", ls="--", lw=1)
        axj.axvline(0.0, color="gray", lw=0.5)
        axj.set_xlabel("z [m] (street at 0)")
        axj.set_ylabel(f"{name} − safe axis [m]")
        axj.invert_xaxis()
        axj.legend(fontsize=8)
    fig.suptitle(f"run {run.seed}: {run.reason}; lateral max {run.lateral_max_m * 1000:.0f} mm, "
                 f"RMS {run.lateral_rms_m * 1000:.0f} mm, min clearance {run.min_clearance_m * 1000:.0f} mm")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def intervals_figure(scene, path: Path, *, z_m: float | None = None) -> Path:
    from onboard.descent.planner import plan_descent
    from evaluation.metrics import ladder_safe_zone_center
    from sewerdrone.cameras import tof_camera_info
    from sewerdrone.geometry import T_map_base
    from sim.cameras import TofRenderer

    plt = _plt()
    info = tof_camera_info()
    z = -1.2 if z_m is None else z_m
    a = np.asarray(scene.axis_xy_m)
    pos = (a[0] + 0.03, a[1] - 0.02, z)
    T = T_map_base(pos, (1.0, 0.0, 0.0, 0.0)) @ info.T_base_optical_matrix()
    depth = TofRenderer(scene.world, info, seed=0).render(T)
    plan = plan_descent(depth, info, T)
    edges = plan.edges_m
    n = len(plan.intervals)
    fig, axes = plt.subplots(2, max(3, n), figsize=(3.2 * max(3, n), 6.5))
    axes = np.atleast_2d(axes)
    for axx in axes.ravel():
        axx.axis("off")
    ax = axes[0, 0]
    ax.axis("on")
    d = depth[np.isfinite(depth)]
    ax.hist(d, bins=60, color="gray")
    for e in edges:
        ax.axvline(e, color="tab:red", lw=0.8)
    ax.set_title("depth histogram, equal-count edges")
    ax.set_xlabel("depth [m]")
    ax = axes[0, 1]
    lab = np.full(depth.shape, np.nan)
    if len(edges):
        lab[np.isfinite(depth)] = np.clip(np.searchsorted(edges, depth[np.isfinite(depth)]) - 1, 0, n - 1)
    ax.imshow(lab, cmap="tab10", interpolation="nearest")
    ax.set_title("frame by interval")
    ax = axes[0, 2]
    ax.imshow(depth, cmap="viridis")
    ax.set_title("depth [m]")
    safe = ladder_safe_zone_center(scene)
    if plan.free_masks is not None:
        for i, iv in enumerate(plan.intervals):
            ax = axes[1, i]
            ax.imshow(~plan.free_masks[i], cmap="gray", interpolation="nearest",
                      extent=(-0.5, depth.shape[1] - 0.5, depth.shape[0] - 0.5, -0.5))
            if np.all(np.isfinite(iv.center_px)):
                ax.plot(*iv.center_px, "o", color="tab:red" if iv.accepted else "tab:orange", ms=6)
            # the true safe-zone centre at this interval's plane, projected into the image
            Z = T[2, 3] - iv.depth_mid_m
            p_opt = np.linalg.inv(T) @ np.array([safe[0], safe[1], Z, 1.0])
            K = info.K_matrix()
            ax.plot(K[0, 0] * p_opt[0] / p_opt[2] + K[0, 2], K[1, 1] * p_opt[1] / p_opt[2] + K[1, 2], "o",
                    color="tab:green", ms=5)
            ax.set_title(f"mask {i + 1}: {iv.depth_lo_m:.2f}–{iv.depth_hi_m:.2f} m" + ("" if iv.accepted else " ✗"),
                         fontsize=9)
    fig.suptitle("descent planner on one frame (red: centre, green: true safe-zone centre)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def summary_figure(runs, path: Path) -> Path:
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    lat = [r.lateral_max_m * 1000 for r in runs if np.isfinite(r.lateral_max_m)]
    rms = [r.lateral_rms_m * 1000 for r in runs if np.isfinite(r.lateral_rms_m)]
    clr = [r.min_clearance_m * 1000 for r in runs if np.isfinite(r.min_clearance_m)]
    for ax, vals, title in ((axes[0], lat, "max lateral deviation [mm]"), (axes[1], rms, "RMS lateral deviation [mm]"),
                            (axes[2], clr, "min side clearance [mm]")):
        ax.hist(vals, bins=20, color="tab:blue")
        ax.set_title(title)
    ok = sum(r.success for r in runs)
    fig.suptitle(f"{len(runs)} runs: {ok} successful, {sum(r.contacts for r in runs)} contacts")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


#: outcome class → colour (evaluation.outcomes.Outcome values)
_OUTCOME_COLORS = {
    "success": "#31a354", "aborted safely": "#fdae6b", "operator gave up": "#9e9ac8", "contact": "#de2d26",
    "timeout": "#636363", "error": "#000000",
}


def outcomes_figure(counts: dict, path: Path, *, title: str = "") -> str:
    """A bar per outcome class (missions), the count written on each bar."""
    plt = _plt()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    names = list(counts)
    vals = [int(counts[k]) for k in names]
    fig, ax = plt.subplots(figsize=(7, 3.8))
    bars = ax.bar(names, vals, color=[_OUTCOME_COLORS.get(k, "#3182bd") for k in names])
    for b, v in zip(bars, vals):
        ax.text(b.get_x() + b.get_width() / 2, b.get_height(), str(v), ha="center", va="bottom", fontsize=9)
    ax.set_ylabel("missions")
    ax.set_title(("Outcomes by class — " + title) if title else "Outcomes by class")
    ax.tick_params(axis="x", labelsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def goal_error_figure(click_m, descent_m, path: Path, *, title: str = "") -> str:
    """The goal's error against the true axis over missions, as cumulative distributions: the goal the
    operator's click gave (the tracking camera's back-projection) and the goal the descent started
    from (refined on the approach and by the ToF camera over the opening), their p95 marked."""
    plt = _plt()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 4))
    for vals, name, color in ((click_m, "at the click", "#fd8d3c"), (descent_m, "at the descent's start", "#3182bd")):
        v = np.sort(np.asarray([x for x in vals if x is not None and math.isfinite(float(x))], dtype=float)) * 1000
        if not len(v):
            continue
        p95 = float(np.percentile(v, 95))
        ax.step(v, np.arange(1, len(v) + 1) / len(v), where="post", color=color, label=f"{name}: median {np.median(v):.0f} mm, p95 {p95:.0f} mm")
        ax.axvline(p95, color=color, ls=":", lw=1)
    ax.axhline(0.95, color="0.6", lw=0.6)
    ax.axvline(50, color="0.4", lw=0.8, ls="--")
    ax.text(50, 0.55, " 50 mm", color="0.3", fontsize=8)
    ax.set_xscale("symlog", linthresh=10)
    ax.set_xlim(left=0)
    ax.set_xlabel("goal's horizontal distance from the true axis (mm, the drone's frame)")
    ax.set_ylabel("fraction of missions")
    ax.set_ylim(0, 1.02)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(("Goal error — " + title) if title else "Goal error")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def deviation_vs_depth_figure(samples, path: Path, *, reference: str = "true axis", bin_m: float = 0.25) -> str:
    """Lateral deviation (mm) of the true body against depth below the street (m) in the shaft: every
    mission's samples (light) and, per depth bin, the median and the 99th percentile over missions.
    ``samples``: per mission an (N, 2) array of (depth m, deviation m)."""
    plt = _plt()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 6))
    allv = []
    for s in samples:
        s = np.asarray(s, dtype=float).reshape(-1, 2)
        if len(s):
            ax.plot(s[:, 1] * 1000, s[:, 0], color="#9ecae1", lw=0.5, alpha=0.5)
            allv.append(s)
    if allv:
        a = np.vstack(allv)
        edges = np.arange(0.0, float(a[:, 0].max()) + bin_m, bin_m)
        mids, med, p99 = [], [], []
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = a[(a[:, 0] >= lo) & (a[:, 0] < hi), 1]
            if len(sel) >= 5:
                mids.append((lo + hi) / 2)
                med.append(np.median(sel) * 1000)
                p99.append(np.percentile(sel, 99) * 1000)
        ax.plot(med, mids, color="#08519c", lw=2, label="median")
        ax.plot(p99, mids, color="#de2d26", lw=2, label="99th percentile")
        ax.legend(loc="best", fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel(f"lateral deviation from the {reference} (mm)")
    ax.set_ylabel("depth below the street (m)")
    ax.set_title(f"Lateral deviation against depth ({len(allv)} missions)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)
