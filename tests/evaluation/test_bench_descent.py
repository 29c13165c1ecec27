"""The descent's forward model (the ToF camera that flies, through the simulator's renderer) against
closed-form depths, and the benchmark's output."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from evaluation import bench_descent as bench
from evaluation.scenes import ShaftScene
from sewerdrone.cameras import TOF_FOCAL_PX, tof_camera_info
from sewerdrone.geometry import T_map_base


def test_the_camera_that_flies_sees_closed_form_depths():
    from sim.cameras import TofRenderer, tof_camera_info as sim_tof_camera_info

    info = tof_camera_info()
    assert info == sim_tof_camera_info()  # one description: the simulator publishes the core's
    K = info.K_matrix()
    assert K[0, 0] == TOF_FOCAL_PX
    r, z_base = 0.3, -1.0
    scene = ShaftScene(radius_nodes=((0.0, r),), depth_m=6.0)
    T = T_map_base((0.0, 0.0, z_base), (1.0, 0.0, 0.0, 0.0)) @ info.T_base_optical_matrix()
    d = TofRenderer(scene.world, info, noise=False).render(T)
    # the wall at lateral distance r: depth = r / |(x'', y'')| for the pixel's normalised ray
    checked = 0
    for u, v in ((152, 86), (112, 116), (80, 60), (124, 91), (0, 85)):
        x, y = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
        want = r / math.hypot(x, y)
        if 0.5 <= want <= 4.0:
            assert d[v, u] == pytest.approx(want, rel=1e-4)
            checked += 1
    assert checked >= 3
    # the centre pixel sees the water on the floor: camera at z_base − 0.06, water 0.05 above −6
    cz = z_base + info.T_base_optical_matrix()[2, 3]
    assert math.isnan(d[86, 112]) or d[86, 112] == pytest.approx(cz + 6.0 - scene.water_depth_m, rel=1e-3)
    assert np.nanmin(d) >= 0.5 and np.nanmax(d) <= 4.0


def test_bench_prints_one_json_object(capsys):
    p = argparse.ArgumentParser()
    bench.configure(p)
    p.add_argument("--json", action="store_true")
    assert bench.run(p.parse_args(["--frames", "4", "--repeat", "1", "--json", "--no-pin"])) == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("frame_ms_median", "frame_ms_p95", "plan_ms_median", "plan_ms_p95", "shaft_ms_median",
              "shaft_offset_err_median_m", "plan_success_rate", "split_plan_share"):
        assert k in out
    assert out["frames"] == 4 and "f=110" in out["camera"]
    from onboard.descent.shaft import uses_native

    assert out["shaft_native"] is uses_native()  # says which shaft fit it timed
    # the whole per-frame work is at least each of its parts
    assert out["frame_ms_median"] >= out["plan_ms_median"] * 0.9
    assert out["shaft_offset_err_median_m"] is None or math.isnan(out["shaft_offset_err_median_m"]) or out["shaft_offset_err_median_m"] < 0.02
