"""The forward model against closed-form depths, and the benchmark's output."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from evaluation import bench_descent as bench
from evaluation.raycast import ShaftScene, ladder_safe_zone_center, render_depth, safe_zone_radius, wall_clearance


def test_depths_match_closed_form(info, pose):
    K = info.K_matrix()
    r, z_cam_base = 0.3, -1.0
    scene = ShaftScene(radius_nodes=((0.0, r),), depth_m=6.0)
    T = pose((0.0, 0.0, z_cam_base))
    d = render_depth(scene, info, T, clip=False)
    # the wall at lateral distance r: depth = r / |(x'', y'')| for the pixel's normalised ray
    for u, v in ((0, 85), (20, 85), (50, 10), (200, 160)):
        x, y = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
        assert d[v, u] == pytest.approx(r / math.hypot(x, y), rel=1e-5)
    # the centre pixel sees the floor: camera at z_base − 0.05, floor at −6
    cz = z_cam_base + info.T_base_optical_matrix()[2, 3]
    assert d[86, 112] == pytest.approx(cz + 6.0, rel=1e-3)
    # the valid range clips
    dc = render_depth(scene, info, T)
    assert np.nanmin(dc) >= 0.5 and np.nanmax(dc) <= 4.0


def test_ladder_and_clearance_geometry():
    scene = ShaftScene(radius_nodes=((0.0, 0.3),), ladder_bearing_rad=0.0, ladder_protrusion_m=0.1)
    c = ladder_safe_zone_center(scene)
    assert c[0] == pytest.approx(-0.05, abs=0.004) and abs(c[1]) < 0.01
    assert safe_zone_radius(scene) == pytest.approx(0.25, abs=0.004)
    assert wall_clearance(scene, (0.0, 0.0), -1.0) == pytest.approx(0.2)  # to the ladder's face
    assert wall_clearance(scene, (0.0, 0.2), -1.0) == pytest.approx(0.1)  # to the wall
    assert wall_clearance(scene, (0.25, 0.0), -1.0) < 0  # inside the ladder
    assert wall_clearance(scene, (0.0, 0.0), 1.0) == math.inf  # above the street


def test_bench_prints_one_json_object(capsys):
    p = argparse.ArgumentParser()
    bench.configure(p)
    p.add_argument("--json", action="store_true")
    assert bench.run(p.parse_args(["--frames", "4", "--repeat", "1", "--json"])) == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("plan_ms_median", "plan_ms_p95", "shaft_ms_median", "shaft_offset_err_median_m", "plan_success_rate"):
        assert k in out
    assert out["frames"] == 4 and out["shaft_offset_err_median_m"] < 0.02
