"""The planner looking up (plan_ascent) against frames of the top ToF camera rendered by the simulator in
known shafts: it finds the opening's free centre (the ladder's safe zone) above the drone."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evaluation.metrics import ladder_safe_zone_center
from evaluation.scenes import ShaftScene
from onboard.descent import DescentParams, plan_ascent, plan_descent
from sewerdrone.cameras import tof_camera_info, top_tof_camera_info
from sewerdrone.geometry import T_map_base, matrix_to_quat_wxyz, rot_z


@pytest.fixture(scope="module")
def top_info():
    return top_tof_camera_info()


def _render_up(scene, info, position_m, *, yaw_rad=0.0, seed=0):
    from sim.cameras import TofRenderer

    T = T_map_base(position_m, matrix_to_quat_wxyz(rot_z(yaw_rad))) @ info.T_base_optical_matrix()
    return TofRenderer(scene.world, info, seed=seed).render(T), T


def test_top_camera_is_the_bottom_model_pointing_up(top_info):
    bottom = tof_camera_info()
    assert (top_info.width, top_info.height, top_info.K, top_info.depth_min_m, top_info.depth_max_m) == (
        bottom.width, bottom.height, bottom.K, bottom.depth_min_m, bottom.depth_max_m)
    assert top_info.camera == "tof_top" and top_info.header.frame_id == "tof_top_optical"
    T = top_info.T_base_optical_matrix()
    np.testing.assert_allclose(T[:3, 2], (0.0, 0.0, 1.0), atol=1e-12)  # optical z = body up
    assert T[2, 3] > 0  # on top of the body


@pytest.mark.parametrize("bearing", [None, 0.0, 2.3, -math.pi / 2])
@pytest.mark.parametrize("z_m", [-4.5, -2.0])
def test_finds_the_openings_free_centre_above(top_info, bearing, z_m):
    kw = {} if bearing is None else {"ladder_bearing_rad": bearing}
    scene = ShaftScene(axis_xy_m=(0.5, -1.0), depth_m=6.0, **kw)
    goal = ladder_safe_zone_center(scene) if bearing is not None else np.array([0.5, -1.0])
    start = (float(goal[0]) + 0.04, float(goal[1]) - 0.03, z_m)  # 5 cm off the free centre
    depth, T = _render_up(scene, top_info, start, seed=4)
    plan = plan_ascent(depth, top_info, T)
    assert plan, plan.reason
    assert len(plan.accepted) >= 2
    for iv in plan.accepted:
        assert iv.point_m[2] > z_m  # above the drone
        assert float(np.hypot(*(np.asarray(iv.point_m[:2]) - goal))) < 0.03, (iv.point_m, goal)
    w = plan.waypoints_m
    np.testing.assert_allclose(w[0], start, atol=1e-9)
    dz = np.diff(w[:, 2])
    assert np.all(dz > 0) and np.all(dz <= DescentParams().z_step_m + 1e-9)  # the path rises in small steps
    assert float(np.hypot(*(w[-1, :2] - goal))) < float(np.hypot(*(np.asarray(start[:2]) - goal)))


def test_a_blocked_view_is_falsy_with_its_reason(top_info):
    info = top_info
    depth = np.full((info.height, info.width), 0.6, dtype=np.float32)  # a surface right above, everywhere
    T = T_map_base((0.0, 0.0, -3.0), (1.0, 0.0, 0.0, 0.0)) @ info.T_base_optical_matrix()
    plan = plan_ascent(depth, info, T)
    assert not plan and "no free area" in plan.reason
    stale = plan_ascent(depth, info, T, stamp_ns=0, now_ns=int(2e9))
    assert not stale and stale.reason.startswith("stale depth")


def test_the_bottom_camera_is_refused_and_descent_plans_unchanged(top_info):
    bottom = tof_camera_info()
    scene = ShaftScene(depth_m=6.0)
    from sim.cameras import TofRenderer

    T = T_map_base((0.0, 0.0, -2.0), (1.0, 0.0, 0.0, 0.0)) @ bottom.T_base_optical_matrix()
    depth = TofRenderer(scene.world, bottom, seed=1).render(T)
    with pytest.raises(ValueError, match="T_map_optical must look up"):
        plan_ascent(depth, bottom, T)
    down = plan_descent(depth, bottom, T)
    assert down and all(iv.point_m[2] < -2.0 for iv in down.accepted)
