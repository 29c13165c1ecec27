"""The survey grows live in the 3D view: ToF frames of a descent fused at the drone's pose and the
newest shaft axis, drawn under ``/drones/<id>/survey`` (a real viser server)."""

from __future__ import annotations

import contextlib
import math
from types import SimpleNamespace

import numpy as np

from sewerdrone import messages as m


class _State:
    def __init__(self, info):
        self.d = SimpleNamespace(tof_info=info, vehicle=None)

    @contextlib.contextmanager
    def locked(self):
        yield

    def data(self, _drone_id):
        return self.d


def test_the_survey_cloud_grows_as_the_drone_descends():
    from groundstation.scene3d import Scene3D, SceneParams
    from sewerdrone.geometry import T_map_base
    from sim.cameras import TofRenderer, tof_camera_info
    from sim.world import Ladder, Shaft, World

    info = tof_camera_info()
    shaft = Shaft("s", (2.0, 1.0), 3.0, ((0.0, 0.34),), Ladder(bearing_rad=1.0))
    ren = TofRenderer(World(shafts=(shaft,)), info, seed=1)
    scene = Scene3D(params=SceneParams(survey_period_s=0.0, survey_draw_period_s=0.0, cloud_period_s=1e9))
    state = _State(info)
    try:
        est = m.ShaftEstimate(m.Header(1, "map"), True, "", (2.0, 1.0), (0.0, 0.0), 0.34, 0.9, 1.0)
        scene.update("d1", "shaft", est, state)
        counts = []
        for i, z in enumerate(np.arange(0.5, -1.5, -0.1)):
            q = (1.0, 0.0, 0.0, 0.0)
            state.d.vehicle = m.VehicleState(m.Header(i, "map"), (2.0, 1.0, float(z)), (0, 0, 0), q, True, "OFFBOARD",
                                             False, True, 0.1, 90.0)
            depth = ren.render(T_map_base((2.0, 1.0, float(z)), q) @ info.T_base_optical_matrix())
            scene.update("d1", "tof", (None, depth), state)
            counts.append(scene._d("d1").get("survey_points", 0))
        assert counts[-1] > counts[len(counts) // 2] > counts[2] > 0  # it grows
        cloud = scene._d("d1")["survey"]
        pts, _, vertical = cloud.points()
        r = np.hypot(pts[vertical, 0], pts[vertical, 1])
        assert abs(np.median(r) - 0.34) < 0.02  # the wall, around the axis
        # another shaft 3 m away starts a new survey
        far = m.ShaftEstimate(m.Header(2, "map"), True, "", (5.0, 1.0), (0.0, 0.0), 0.34, 0.9, None)
        scene.update("d1", "shaft", far, state)
        scene.update("d1", "tof", (None, depth), state)
        assert scene._d("d1")["survey"] is not cloud
    finally:
        scene.close()
