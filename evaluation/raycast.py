"""Gone: the descent's second world model. Only names remain, for ``evaluation/evaluate.py`` until its
imports move to :mod:`evaluation.metrics` (delete this file then).

Shafts are :class:`evaluation.scenes.ShaftScene` (their geometry the simulator's :class:`sim.world.Shaft`),
depth frames the simulator's :class:`sim.cameras.TofRenderer` with the camera that flies
(:func:`sewerdrone.cameras.tof_camera_info`), the safe zone and the clearance :mod:`evaluation.metrics`.
"""

from __future__ import annotations

from evaluation.metrics import ladder_safe_zone_center, safe_zone_radius
from evaluation.scenes import ShaftScene

__all__ = ["ShaftScene", "ladder_safe_zone_center", "safe_zone_radius"]
