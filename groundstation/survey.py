"""The shaft survey of a mission log, and its exports: PLY point cloud, CSV profile, JSON summary, plots.

:func:`survey_log` reads a mission log through :class:`groundstation.logs.index.LogIndex` in two passes:
first the small messages (the ToF camera info, the vehicle states, the descent node's shaft estimates),
then every ToF depth frame, placed at the vehicle pose at its capture time and shifted by the shaft
axis fitted in the same frame (:mod:`onboard.descent.survey`). A frame whose shaft estimate is not in
the log (an older log, a bag import) gets one from :func:`onboard.descent.shaft.estimate_shaft`, so any
log with ToF frames and poses can be surveyed.

Exports: :func:`write_ply` (binary PLY via ``plyfile``: x, y, z in the shaft frame, the points per voxel,
wall flag, deviation from the fitted cylinder and a colour for it), :func:`write_profile_csv`,
:func:`write_deformation_csv`, :func:`summary` (JSON-able) and :func:`plot_profile` (PNG).
"""

from __future__ import annotations

import csv
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from sewerdrone import messages as m
from sewerdrone.errors import DecodeError
from sewerdrone.messages import Keys

log = logging.getLogger(__name__)


@dataclass
class LogSurvey:
    """A survey of one drone's ToF frames in a log; falsy with ``reason`` when nothing could be fused."""

    drone_id: str
    cloud: Any
    profile: Any
    frames: int = 0
    used: int = 0
    recomputed_estimates: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    reason: str = ""

    def __bool__(self) -> bool:
        return self.used > 0 and bool(self.profile)


def _suffix(topic: str) -> tuple[str, str] | None:
    parts = topic.split("/", 2)
    if len(parts) < 3 or parts[0] != m.ROOT:
        return None
    return parts[1], parts[2]


def survey_log(path: str | os.PathLike, *, drone_id: str | None = None, params: Any = None,
               progress: Callable[[int, int], None] | None = None, frame_step: int = 1) -> LogSurvey:
    """Survey the shaft from a mission log's ToF frames.

    Parameters
    ----------
    path : str or os.PathLike
        The MCAP mission log.
    drone_id : str, optional
        Which drone; default: the one with the most ToF frames.
    params : onboard.descent.survey.SurveyParams, optional
    progress : callable(done, total), optional
        Called after each ToF frame.
    frame_step : int
        Fuse every ``frame_step``-th ToF frame (1: all; the report uses 3 to stay quick).

    Raises
    ------
    groundstation.logs.index.LogFormatError
        When the file is not a readable mission log.
    """
    from groundstation.logs.index import LogIndex
    from onboard.descent.shaft import estimate_shaft
    from onboard.descent.survey import SurveyCloud, SurveyParams, fit_profile
    from onboard.pose_buffer import PoseBuffer

    params = params or SurveyParams()
    infos: dict[str, m.CameraInfo] = {}
    poses: dict[str, PoseBuffer] = {}
    estimates: dict[tuple[str, int], m.ShaftEstimate] = {}
    frames: dict[str, list[int]] = {}
    with LogIndex(path) as idx:
        for i in range(len(idx)):
            ch, _t, data = idx.read(i)
            parsed = _suffix(ch.topic)
            if parsed is None:
                continue
            drone, suffix = parsed
            if suffix == Keys.TOF_DEPTH:
                frames.setdefault(drone, []).append(i)
                continue
            if suffix not in (Keys.TOF_INFO, Keys.VEHICLE_STATE, Keys.SHAFT_ESTIMATE):
                continue
            try:
                msg = m.decode(data)
            except DecodeError:
                continue
            if isinstance(msg, m.CameraInfo) and drone not in infos:
                infos[drone] = msg
            elif isinstance(msg, m.VehicleState):
                poses.setdefault(drone, PoseBuffer(maxlen=10_000_000)).add(msg.header.stamp_ns, msg.position_m, msg.orientation_wxyz)
            elif isinstance(msg, m.ShaftEstimate):
                estimates[(drone, msg.header.stamp_ns)] = msg
        if drone_id is None:
            if not frames:
                return LogSurvey("", SurveyCloud(params), fit_profile(np.zeros((0, 3)), params=params),
                                 reason="the log holds no ToF depth frame")
            drone_id = max(frames, key=lambda d: len(frames[d]))
        cloud = SurveyCloud(params)
        if isinstance(frame_step, bool) or not isinstance(frame_step, int) or frame_step < 1:
            raise ValueError(f"frame_step must be an integer ≥ 1, got {frame_step!r}")
        todo = frames.get(drone_id, [])[::frame_step]
        out = LogSurvey(drone_id, cloud, None, frames=len(todo))
        info = infos.get(drone_id)
        pb = poses.get(drone_id)
        skipped: dict[str, int] = {}

        def skip(why: str) -> None:
            skipped[why] = skipped.get(why, 0) + 1

        for n, i in enumerate(todo):
            if progress is not None:
                progress(n, len(todo))
            if info is None:
                skip("no ToF camera info in the log")
                continue
            if pb is None:
                skip("no vehicle state in the log")
                continue
            _ch, _t, data = idx.read(i)
            try:
                img = m.decode(data, m.Image)
                depth = m.image_to_array(img)
            except DecodeError as exc:
                skip(f"undecodable frame ({str(exc)[:60]})")
                continue
            if depth.dtype != np.float32 or depth.shape != (info.height, info.width):
                skip("not a depth frame of the camera info's size")
                continue
            look = pb.at(img.header.stamp_ns, max_gap_ns=int(0.2e9))
            if not look:
                skip("no vehicle pose within 0.2 s of the frame")
                continue
            T = look.T_map_base @ info.T_base_optical_matrix()
            est = estimates.get((drone_id, img.header.stamp_ns))
            if est is not None and est.ok:
                axis = est.axis_xy_m
            else:
                try:
                    fit = estimate_shaft(depth, info, T)
                except ValueError as exc:
                    skip(f"bad input ({str(exc)[:60]})")
                    continue
                out.recomputed_estimates += 1
                if not fit:
                    skip("no shaft fit in the frame")
                    continue
                axis = fit.axis_xy_m
            if cloud.add_frame(depth, info, T, axis) > 0:
                out.used += 1
            else:
                skip("no point below the street near the axis")
    if progress is not None:
        progress(len(todo), len(todo))
    out.skipped = skipped
    pts, counts, vertical = cloud.points()
    out.profile = fit_profile(pts, counts, vertical, params=params)
    if not out.used:
        out.reason = ("no frame could be placed: " + ", ".join(f"{k} ({v})" for k, v in skipped.items())) if skipped else "no ToF frame"
    elif not out.profile:
        out.reason = out.profile.reason
    return out


# ---------------------------------------------------------------------------------------------
# Exports
# ---------------------------------------------------------------------------------------------


def survey_figure_png(path: str | os.PathLike, *, frame_step: int = 3) -> tuple[bytes, dict[str, Any]] | None:
    """The survey's figure (PNG bytes) and summary for a mission report; None when the log holds no
    surveyable ToF frames."""
    import io

    s = survey_log(path, frame_step=frame_step)
    if not s:
        return None
    buf = io.BytesIO()
    lad = s.profile.ladder
    good = s.profile.fitted_bins()
    d = [b.diameter_m for b in good]
    title = (f"Shaft survey ({s.used} ToF frames): diameter {1e3 * min(d):.0f}–{1e3 * max(d):.0f} mm over "
             f"{good[0].depth_lo_m:.2f}–{good[-1].depth_hi_m:.2f} m"
             + (f"; ladder at {math.degrees(lad.bearing_rad):.0f}°, {1e3 * lad.width_m:.0f} mm wide" if lad else "; no ladder"))
    plot_profile(s.profile, buf, title=title)
    return buf.getvalue(), summary(s)


def cylinder_deviation(xyz_m: np.ndarray, profile: Any) -> np.ndarray:
    """Each point's distance from the fitted axis line minus the cylinder's radius (m); NaN without a fit."""
    xyz = np.asarray(xyz_m, dtype=float)
    if profile is None or not profile or profile.deformation is None or len(xyz) == 0:
        return np.full(len(xyz), np.nan)
    c = profile.axis.at(-xyz[:, 2])
    return np.hypot(xyz[:, 0] - c[:, 0], xyz[:, 1] - c[:, 1]) - profile.deformation.cylinder_radius_m


def _deviation_rgb(dev_m: np.ndarray, span_m: float = 0.03) -> np.ndarray:
    t = np.clip(np.nan_to_num((dev_m / span_m + 1.0) / 2.0, nan=0.5), 0.0, 1.0)[:, None]
    blue, white, red = np.array([40, 80, 230]), np.array([235, 235, 235]), np.array([220, 50, 40])
    rgb = np.where(t < 0.5, blue + (white - blue) * (t / 0.5), white + (red - white) * ((t - 0.5) / 0.5))
    return rgb.astype(np.uint8)


def write_ply(path: str | os.PathLike, xyz_m: np.ndarray, counts: np.ndarray, vertical: np.ndarray,
              profile: Any = None) -> Path:
    """Binary little-endian PLY of the fused cloud (shaft frame, metres) with per-vertex ``count``,
    ``wall``, ``deviation`` (from the fitted cylinder, m; NaN off the wall) and a colour of it."""
    from plyfile import PlyData, PlyElement

    xyz = np.asarray(xyz_m, dtype=float)
    dev = cylinder_deviation(xyz, profile)
    wall = np.asarray(vertical, bool)
    dev = np.where(wall, dev, np.nan)
    rgb = _deviation_rgb(dev)
    v = np.empty(len(xyz), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("count", "u4"), ("wall", "u1"),
                                   ("deviation", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    v["x"], v["y"], v["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    v["count"] = np.asarray(counts, dtype=np.uint32)
    v["wall"] = wall
    v["deviation"] = dev
    v["red"], v["green"], v["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    p = Path(path)
    PlyData([PlyElement.describe(v, "vertex")], text=False, byte_order="<",
            comments=["sewerdrone shaft survey", "frame: shaft (x, y parallel to map, origin on the axis at the street, z up), metres"]
            ).write(str(p))
    return p


PROFILE_COLUMNS = ("depth_lo_m", "depth_hi_m", "depth_m", "diameter_m", "center_x_m", "center_y_m", "n_points",
                   "rms_m", "coverage", "fitted", "reason")


def write_profile_csv(path: str | os.PathLike, profile: Any) -> Path:
    """One row per 5 cm depth bin: its diameter, centre, support and why not when not fitted."""
    p = Path(path)
    with p.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(PROFILE_COLUMNS)
        for b in profile.bins:
            w.writerow([f"{b.depth_lo_m:.3f}", f"{b.depth_hi_m:.3f}", f"{b.depth_m:.3f}", _num(b.diameter_m, 4),
                        _num(b.center_xy_m[0], 4), _num(b.center_xy_m[1], 4), b.n_points, _num(b.rms_m, 4),
                        f"{b.coverage:.2f}", int(b.ok), b.reason])
    return p


def write_deformation_csv(path: str | os.PathLike, profile: Any) -> Path:
    """The deformation map against the cylinder: one row per depth bin, one column per bearing (mm)."""
    p = Path(path)
    dm = profile.deformation
    with p.open("w", newline="") as f:
        w = csv.writer(f)
        centres = 0.5 * (dm.bearing_edges_rad[:-1] + dm.bearing_edges_rad[1:])
        w.writerow(["depth_m"] + [f"bearing_{math.degrees(a):.1f}deg" for a in centres])
        for k in range(dm.from_cylinder_m.shape[0]):
            d = 0.5 * (dm.depth_edges_m[k] + dm.depth_edges_m[k + 1])
            w.writerow([f"{d:.3f}"] + [_num(1e3 * x, 1) for x in dm.from_cylinder_m[k]])
    return p


def _num(x: float, nd: int) -> str:
    return "" if x is None or not math.isfinite(x) else f"{x:.{nd}f}"


def summary(s: LogSurvey) -> dict[str, Any]:
    """The survey's figures as plain JSON values (metres, degrees)."""
    p = s.profile
    good = p.fitted_bins() if p else ()
    lad = p.ladder if p else None
    out: dict[str, Any] = {
        "drone_id": s.drone_id, "ok": bool(s), "reason": s.reason, "frames": s.frames, "frames_used": s.used,
        "shaft_estimates_recomputed": s.recomputed_estimates, "frames_skipped": s.skipped,
        "voxels": len(s.cloud), "bins": len(p.bins) if p else 0, "bins_fitted": len(good),
    }
    if good:
        d = np.array([b.diameter_m for b in good])
        out.update({
            "depth_range_m": [round(good[0].depth_lo_m, 3), round(good[-1].depth_hi_m, 3)],
            "diameter_min_m": round(float(d.min()), 4), "diameter_max_m": round(float(d.max()), 4),
            "diameter_median_m": round(float(np.median(d)), 4),
            "axis_origin_xy_m": [round(v, 4) for v in p.axis.origin_xy_m],
            "axis_tilt_deg": round(math.degrees(p.axis.tilt_rad), 3),
            "cylinder_diameter_m": round(2 * p.deformation.cylinder_radius_m, 4) if p.deformation else None,
            "floor_depth_m": round(p.floor_depth_m, 3) if math.isfinite(p.floor_depth_m) else None,
        })
        if p.deformation is not None:
            dev = p.deformation.from_profile_m
            if np.isfinite(dev).any():
                out["local_deviation_abs_max_mm"] = round(1e3 * float(np.nanmax(np.abs(dev))), 1)
    out["ladder"] = ({"found": True, "bearing_deg": round(math.degrees(lad.bearing_rad), 2), "width_m": round(lad.width_m, 4),
                      "inset_m": round(lad.inset_m, 4), "top_depth_m": round(lad.top_depth_m, 3),
                      "bottom_depth_m": round(lad.bottom_depth_m, 3)} if lad else
                     {"found": False, "reason": lad.reason if lad is not None else "no profile"})
    return out


def plot_profile(profile: Any, path: Any, *, truth: Any = None, title: str = "") -> str:
    """Diameter against depth (and ``truth.radius_at(depth)`` when given) beside the deformation map;
    ``path`` is a file name or a binary file object (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(10, 5), gridspec_kw={"width_ratios": [1, 2]})
    try:
        bins = profile.fitted_bins()
        axs[0].plot([1e3 * b.diameter_m for b in bins], [b.depth_m for b in bins], ".-", ms=3, label="survey")
        if truth is not None:
            ds = np.linspace(0, truth.depth_m, 200)
            axs[0].plot([2e3 * truth.radius_at(d) for d in ds], ds, "k--", lw=0.8, label="truth")
        axs[0].invert_yaxis()
        axs[0].set_xlabel("diameter (mm)")
        axs[0].set_ylabel("depth below the street (m)")
        axs[0].legend()
        dm = profile.deformation
        if dm is not None and dm.from_cylinder_m.size:
            im = axs[1].imshow(1e3 * dm.from_cylinder_m, aspect="auto", cmap="coolwarm", vmin=-30, vmax=30,
                               extent=(-180, 180, dm.depth_edges_m[-1], dm.depth_edges_m[0]))
            fig.colorbar(im, ax=axs[1], label=f"deviation from the {2e3 * dm.cylinder_radius_m:.0f} mm cylinder (mm)")
            axs[1].set_xlabel("bearing around the wall (° from +x of map)")
        if profile.ladder:
            axs[1].axvline(math.degrees(profile.ladder.bearing_rad), color="k", lw=0.8, ls=":")
        fig.suptitle(title or "shaft survey")
        fig.tight_layout()
        fig.savefig(path, dpi=110, format="png")
    finally:
        plt.close(fig)
    return str(path)
