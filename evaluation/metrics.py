"""One definition of the descent's geometric metrics, shared by the Monte Carlo, evaluate and the benchmarks.

- **Clearance**: the side gap (m) between the airframe's body (:mod:`sewerdrone.airframe`: the footprint
  with the propellers over the full height, with the body's roll, pitch and yaw) and the nearest wall
  or ladder, as the simulator's world computes it (:meth:`sim.world.World.body_clearance_m`); ≤ 0 is a
  contact, ``inf`` above the street.
- **Contact** of the descent: the body touches a wall, a ladder or the street (:meth:`sim.world.World.contacts`;
  from 2 m above the street down a shaft and back, the street is the opening's rim); the floor, where the
  drone hovers at the bottom, is not one.
- **Safe zone**: the largest disc free of wall and ladder at the shaft's narrowest section
  (:meth:`sim.world.Shaft.safe_zone`); its centre is the axis from which the lateral deviation counts.

Each takes a :class:`evaluation.scenes.ShaftScene` or the simulator's ``Shaft`` / ``World``. They need the
simulator's world, hence live here; the mission metrics over the recorded path (lateral deviation, goal
error, their statistics) are :mod:`sewerdrone.metrics`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["body_clearance_m", "descent_contacts", "ladder_safe_zone_center", "safe_zone_radius"]

_LEVEL = (1.0, 0.0, 0.0, 0.0)


def _shaft(scene):
    from sim.world import Shaft

    if isinstance(scene, Shaft):
        return scene
    if hasattr(scene, "shaft"):
        return scene.shaft()
    raise ValueError(f"scene must be a ShaftScene or a sim.world.Shaft, got {type(scene).__name__}")


def _world(scene_or_world):
    from sim.world import Shaft, World

    if isinstance(scene_or_world, World):
        return scene_or_world
    if isinstance(scene_or_world, Shaft):
        return World(shafts=(scene_or_world,))
    if hasattr(scene_or_world, "world"):
        return scene_or_world.world
    raise ValueError(f"scene must be a ShaftScene, a sim.world.Shaft or a World, got {type(scene_or_world).__name__}")


def ladder_safe_zone_center(scene, depth_m: float | None = None) -> np.ndarray:
    """Centre (x, y) in ``map`` (m) of the safe zone at ``depth_m`` below the street (default: the
    narrowest section): the axis the descent should follow. Returns (2,) metres."""
    return np.array(_shaft(scene).safe_zone(depth_m).center_xy_m)


def safe_zone_radius(scene, depth_m: float | None = None) -> float:
    """Radius (m) of the largest disc free of wall and ladder at ``depth_m`` (default: the narrowest)."""
    return float(_shaft(scene).safe_zone(depth_m).radius_m)


def body_clearance_m(scene_or_world, position_m, orientation_wxyz=_LEVEL) -> float:
    """Side clearance (m) of the airframe's body at ``position_m`` (``map``) with ``orientation_wxyz``
    to the nearest wall or ladder; ≤ 0 is a contact, ``inf`` when the body is above the street."""
    return float(_world(scene_or_world).body_clearance_m(position_m, orientation_wxyz))


def descent_contacts(scene_or_world, position_m, orientation_wxyz=_LEVEL) -> tuple[str, ...]:
    """The surfaces the body touches other than the floor (``"wall:<shaft>"``, ``"ladder:<shaft>"``,
    ``"ground"``); ``()`` when clear."""
    names = _world(scene_or_world).contacts(position_m, orientation_wxyz)
    return tuple(n for n in names if not n.startswith("floor"))
