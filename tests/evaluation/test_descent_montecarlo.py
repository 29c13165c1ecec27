"""End-to-end descents: the planner, shaft fit and controller fly a drone through the simulator's shafts."""

from __future__ import annotations

import numpy as np
import pytest

from evaluation.descent_montecarlo import run_monte_carlo, run_one
from evaluation.scenes import ShaftScene
from sewerdrone.airframe import AIRFRAME


def test_descends_a_6_m_shaft_with_a_ladder_in_the_simulator_without_contact():
    scene = ShaftScene(axis_xy_m=(3.0, 1.0), radius_nodes=((0.0, 0.3),), depth_m=6.0, ladder_bearing_rad=0.6)
    r = run_one(7, scene=scene, renderer="sim", vehicle="sim")
    assert r.renderer == "sim/sim"
    assert r.success, r.reason
    assert r.contacts == 0 and r.reached_bottom and r.climbed_out
    # within the safe zone: a 0.25 m free disc minus the footprint's reach along a body axis
    assert r.lateral_max_m < 0.25 - AIRFRAME.half_width_m and r.lateral_rms_m < 0.05
    assert r.min_clearance_m > 0.0
    # it went down to the floor's hover height
    assert r.trajectory[:, 3].min() < -6.0 + 1.2


def test_drift_is_corrected_by_the_shaft_fit():
    scene = ShaftScene(axis_xy_m=(2.0, -1.0), radius_nodes=((0.0, 0.35),), depth_m=3.5, ladder_bearing_rad=-1.0)
    r = run_one(3, scene=scene, renderer="sim", vehicle="kinematic", drift=True, rate_hz=10.0)
    assert r.success, r.reason
    tr = r.trajectory
    assert np.max(np.linalg.norm(tr[:, 4:6] - tr[:, 1:3], axis=1)) > 0.05  # the autopilot did drift
    assert r.lateral_max_m < 0.1 and r.contacts == 0


def test_report_and_figures(tmp_path):
    rep = run_monte_carlo(1, 5, renderer="sim", vehicle="kinematic", out_dir=tmp_path, plot_runs=1, rate_hz=10.0,
                          scene=ShaftScene(depth_m=2.5, ladder_bearing_rad=2.0))
    s = rep.summary()
    assert s["missions"] == 1 and 0.0 <= s["success_rate"] <= 1.0
    for k in ("collisions", "lateral_rms_m", "lateral_max_m", "min_clearance_m"):
        assert k in s
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["depth_intervals.png", "descent_path_0.png", "lateral_summary.png"]
    assert all((tmp_path / n).stat().st_size > 10_000 for n in names)
    with pytest.raises(ValueError, match="n must"):
        run_monte_carlo(0)
