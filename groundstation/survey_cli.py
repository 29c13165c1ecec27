"""``sewerdrone survey FILE.mcap -o OUT/``: the shaft survey of a mission log.

Writes into OUT/: ``cloud.ply`` (the fused point cloud in the shaft frame), ``profile.csv`` (diameter
and centre per 5 cm of depth), ``deformation.csv`` (deviation from the fitted cylinder, depth ×
bearing, mm), ``survey.json`` (axis, ladder, figures) and ``survey.png`` (profile and deformation map).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

log = logging.getLogger(__name__)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="the MCAP mission log")
    parser.add_argument("-o", "--output", required=True, metavar="DIR", help="directory for the survey's files")
    parser.add_argument("--drone-id", default=None, help="which drone (default: the one with the most ToF frames)")
    parser.add_argument("--voxel-m", type=float, default=None, help="voxel edge of the fused cloud (default 0.015 m)")
    parser.add_argument("--street-z-m", type=float, default=None,
                        help="height of the street in the log's map frame (default 0: map's origin on the street)")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from groundstation.logs.index import LogFormatError
    from groundstation.survey import plot_profile, summary, survey_log, write_deformation_csv, write_ply, write_profile_csv
    from onboard.descent.survey import SurveyParams

    if not os.path.isfile(args.file):
        print(f"sewerdrone survey: no such log: {args.file}", file=sys.stderr)
        return 2
    params = SurveyParams()
    try:
        if args.voxel_m is not None:
            params = replace(params, voxel_m=args.voxel_m)
        if args.street_z_m is not None:
            params = replace(params, street_z_m=args.street_z_m)
    except ValueError as exc:
        print(f"sewerdrone survey: {exc}", file=sys.stderr)
        return 2
    out = Path(args.output)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"sewerdrone survey: cannot create {out}: {exc}", file=sys.stderr)
        return 2
    from tqdm import tqdm

    bar = tqdm(total=0, desc="ToF frames", unit="frame", file=sys.stderr, mininterval=0.5)

    def progress(done: int, total: int) -> None:
        if bar.total != total:
            bar.total = total
            bar.refresh()
        bar.n = done
        bar.update(0)

    try:
        s = survey_log(args.file, drone_id=args.drone_id, params=params, progress=progress)
    except (LogFormatError, ValueError, OSError) as exc:
        bar.close()
        print(f"sewerdrone survey: {args.file}: {exc}", file=sys.stderr)
        return 2
    finally:
        bar.close()
    result = summary(s)
    files = {}
    if s.used:
        pts, counts, vertical = s.cloud.points()
        files["cloud"] = str(write_ply(out / "cloud.ply", pts, counts, vertical, s.profile))
    if s.profile:
        files["profile"] = str(write_profile_csv(out / "profile.csv", s.profile))
        files["deformation"] = str(write_deformation_csv(out / "deformation.csv", s.profile))
        files["plot"] = plot_profile(s.profile, out / "survey.png", title=f"{Path(args.file).name}: {s.drone_id}")
    result["files"] = files
    (out / "survey.json").write_text(json.dumps(result, indent=2))
    if args.json:
        print(json.dumps(result))
    else:
        if not s:
            print(f"sewerdrone survey: no survey: {s.reason or result.get('reason')}", file=sys.stderr)
        else:
            lad = result["ladder"]
            print(f"{s.drone_id}: {s.used} of {s.frames} ToF frames fused, {len(s.cloud)} voxels; "
                  f"{result['bins_fitted']} bins from {result['depth_range_m'][0]:.2f} to {result['depth_range_m'][1]:.2f} m; "
                  f"diameter {1e3 * result['diameter_min_m']:.0f}–{1e3 * result['diameter_max_m']:.0f} mm; "
                  + (f"ladder at {lad['bearing_deg']:.1f}°, {1e3 * lad['width_m']:.0f} mm wide" if lad["found"] else "no ladder"))
            for name, path in files.items():
                print(f"  {name}: {path}")
    return 0 if s else 1
