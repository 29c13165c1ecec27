"""Forward model for the descent tests: the camera that flies (:func:`sewerdrone.cameras.tof_camera_info`,
224×172 pinhole looking down) rendered by the simulator's ToF renderer (:class:`sim.cameras.TofRenderer`)
in a known shaft (the simulator's world: wall of any radius profile, a ladder slab, the water on the
floor, the street with its opening)."""

from __future__ import annotations

import numpy as np
import pytest

from evaluation.scenes import ShaftScene
from sewerdrone.cameras import tof_camera_info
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
    """``render(scene, position_m, yaw_rad=0, seed=0, noise=True)`` → ``(depth_m, T_map_optical)``.

    ``scene`` is a :class:`evaluation.scenes.ShaftScene` (or a ``sim.world.Shaft``); ``noise`` is the
    simulator's ToF noise (σ = 1 cm + 0.5 % of the depth, flying pixels at depth edges, water drops).
    """
    from sim.cameras import TofRenderer
    from sim.world import Shaft, World

    def _render(scene, position_m, *, yaw_rad=0.0, seed=0, noise=True):
        T = pose(position_m, yaw_rad)
        world = World(shafts=(scene,)) if isinstance(scene, Shaft) else scene.world
        depth = TofRenderer(world, info, seed=seed, noise=noise).render(T)
        return depth, T

    return _render


__all__ = ["ShaftScene"]
