"""Forward model for the descent tests: a downward pinhole ToF camera (224×172) ray-cast into a known
shaft (vertical cylinder or cone sections, a ladder slab, a floor, the street with its opening)."""

from __future__ import annotations

import numpy as np
import pytest

from evaluation.raycast import render_depth, tof_camera_info
from sewerdrone.geometry import T_map_base, matrix_to_quat_wxyz, rot_z


@pytest.fixture(scope="session")
def info():
    return tof_camera_info()


@pytest.fixture(scope="session")
def pose(info):
    """``pose(position_m, yaw_rad=0)`` → ``T_map_optical`` of the ToF camera on a level drone."""

    def _pose(position_m, yaw_rad: float = 0.0) -> np.ndarray:
        return T_map_base(position_m, matrix_to_quat_wxyz(rot_z(yaw_rad))) @ info.T_base_optical_matrix()

    return _pose


@pytest.fixture(scope="session")
def render(info, pose):
    """``render(scene, position_m, yaw_rad=0, seed=0, noise=True)`` → ``(depth_m, T_map_optical)``."""

    def _render(scene, position_m, *, yaw_rad=0.0, seed=0, noise=True):
        T = pose(position_m, yaw_rad)
        rng = np.random.default_rng(seed)
        depth = render_depth(
            scene, info, T, noise_m=0.004 if noise else 0.0, noise_per_m=0.003 if noise else 0.0, rng=rng
        )
        return depth, T

    return _render
