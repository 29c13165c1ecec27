"""The randomized shafts of the evaluation, as parameters; their geometry is the simulator's.

A :class:`ShaftScene` is the record the Monte Carlo draws (:func:`evaluation.descent_montecarlo.random_scene`)
and the mission evaluation places in its street: an axis, a radius profile, a depth and a ladder. It
has no geometry of its own: :meth:`ShaftScene.shaft` is the :class:`sim.world.Shaft` it stands for,
and the rendering, the contacts, the clearance and the safe zone all come from there (one world model).

Frames: ``map`` (ENU, street at z = 0). ``radius_nodes`` are ``(z_m, radius_m)`` with z ≤ 0 (heights,
as the descent code thinks of them); the simulator's profile is in depths below the street.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

__all__ = ["ShaftScene"]


@dataclass(frozen=True)
class ShaftScene:
    """A shaft in ``map``: axis at ``axis_xy_m``, street at z = 0, floor at ``z = -depth_m``.

    Attributes
    ----------
    axis_xy_m : (2,) float
        Axis position in ``map`` (metres).
    radius_nodes : tuple of (z_m, radius_m)
        The wall's radius profile, z from 0 (street) down to ``-depth_m``; linear between nodes.
        One node means a constant radius.
    depth_m : float
        Floor depth below the street (positive).
    ladder_bearing_rad : float or None
        Direction of the ladder from the axis in ``map`` (counter-clockwise from +x); None = no ladder.
    ladder_width_m, ladder_protrusion_m : float
        Tangential width of the ladder slab and how far it reaches in from the wall.
    water_depth_m : float
        Water on the floor (the ToF camera sees its surface).
    """

    axis_xy_m: tuple[float, float] = (0.0, 0.0)
    radius_nodes: tuple[tuple[float, float], ...] = ((0.0, 0.3),)
    depth_m: float = 6.0
    ladder_bearing_rad: float | None = None
    ladder_width_m: float = 0.14
    ladder_protrusion_m: float = 0.1
    water_depth_m: float = 0.05
    _nodes: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        nodes = np.asarray(self.radius_nodes, dtype=float).reshape(-1, 2)
        if len(nodes) == 0 or np.any(nodes[:, 1] <= 0):
            raise ValueError("radius_nodes must hold at least one (z_m, radius_m) with radius_m > 0")
        if self.depth_m <= 0:
            raise ValueError(f"depth_m must be positive, got {self.depth_m}")
        nodes = nodes[np.argsort(-nodes[:, 0])]  # from the street downwards
        if len(nodes) == 1:
            nodes = np.array([[0.0, nodes[0, 1]], [-self.depth_m, nodes[0, 1]]])
        else:
            if nodes[0, 0] < 0.0:
                nodes = np.vstack(([0.0, nodes[0, 1]], nodes))
            if nodes[-1, 0] > -self.depth_m:
                nodes = np.vstack((nodes, [-self.depth_m, nodes[-1, 1]]))
        object.__setattr__(self, "_nodes", nodes)

    def shaft(self, name: str = "target"):
        """The :class:`sim.world.Shaft` this scene stands for (cached)."""
        s = self._shaft
        return s if name == s.name else _rename(s, name)

    @cached_property
    def _shaft(self):
        from sim.world import Ladder, Shaft

        profile: list[tuple[float, float]] = []
        for z, r in self._nodes:
            d = float(-z)
            if d < self.depth_m and (not profile or d > profile[-1][0]):
                profile.append((d, float(r)))
        ladder = None
        if self.ladder_bearing_rad is not None:
            ladder = Ladder(bearing_rad=self.ladder_bearing_rad, width_m=self.ladder_width_m, depth_m=self.ladder_protrusion_m)
        return Shaft(name="target", center_xy_m=tuple(self.axis_xy_m), depth_m=self.depth_m, radius_profile=tuple(profile),
                     ladder=ladder, water_depth_m=self.water_depth_m)

    @cached_property
    def world(self):
        """A :class:`sim.world.World` holding only this shaft (for contacts, clearance, rendering)."""
        from sim.world import World

        return World(shafts=(self._shaft,))

    def radius_at(self, z_m: float | np.ndarray) -> np.ndarray:
        """Wall radius (m) at height ``z_m`` of ``map`` (clamped to the profile's ends)."""
        n = self._nodes
        return np.interp(-np.asarray(z_m, dtype=float), -n[:, 0], n[:, 1])

    @property
    def min_radius_m(self) -> float:
        return float(self._nodes[:, 1].min())

    @property
    def top_radius_m(self) -> float:
        return float(self._nodes[0, 1])


def _rename(s, name: str):
    import dataclasses

    return dataclasses.replace(s, name=name)
