"""Contacts of the simulator's true body with the world, counted as collisions.

:class:`ContactMonitor` checks the airframe's footprint (:meth:`sim.world.World.contacts`) after
every physics step and records each contact episode once, with its surface; resting on the street
or a shaft's floor is not a collision (a touch-down faster than ``hard_landing_m_s`` is). Walls and
ladders are solid: the simulator's own body is put back to its last free spot (an inelastic bump).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

_GROUND_SURFACES = ("ground", "floor")


@dataclass(frozen=True)
class Collision:
    """One contact episode of the true body with a surface of the world."""

    time_s: float
    surface: str
    position_m: tuple[float, float, float]
    speed_m_s: float


class ContactMonitor:
    """The collisions of one body with ``world``.

    Parameters
    ----------
    world : sim.world.World
    vehicle : sim.vehicle.Quadrotor or None
        The simulator's own body (bumped back from walls and ladders), None for an external
        autopilot's (its contacts only start once it has been above the virtual street).
    half_height_m : float
        Half the airframe's height, m.
    hard_landing_m_s : float
        A touch-down faster than this is a collision, m/s.
    start_xy_m : (2,) float
        The body's first free spot, map m.
    gap_s : float
        Seconds clear of a surface before touching it again counts as a new collision.
    """

    def __init__(self, world: Any, vehicle: Any, *, half_height_m: float, hard_landing_m_s: float,
                 start_xy_m: tuple[float, float], gap_s: float) -> None:
        self.world, self.vehicle = world, vehicle
        self._half_h = half_height_m
        self._hard_landing_m_s = hard_landing_m_s
        self._gap_s = gap_s
        self.collisions: list[Collision] = []
        self._contact_seen: dict[str, float] = {}
        self._been_above_street = vehicle is not None
        self._last_free_xy = tuple(start_xy_m)
        self.prev_velocity = np.zeros(3)

    def before_step(self) -> None:
        """Keep the own body's velocity before a physics step (a contact's speed is the one it hit with)."""
        self.prev_velocity = np.array(self.vehicle.true_state.velocity_m_s)

    def check(self, t_s: float, p: np.ndarray, q: np.ndarray, v: np.ndarray) -> None:
        """The body at simulated time ``t_s``: position ``p`` (map m), orientation ``q`` (wxyz), velocity ``v`` (m/s)."""
        if not self._been_above_street:
            # external PX4: its own ground is below the virtual street; contacts count once above it
            if p[2] - self._half_h > 0.0:
                self._been_above_street = True
            return
        try:
            now = set(self.world.contacts(p, q))  # the airframe's footprint with the body's attitude
        except ValueError as exc:
            log.warning("contact check failed: %s", exc)
            return
        solid = [c for c in now if c.startswith(("wall:", "ladder:"))]
        if self.vehicle is not None:
            if solid:
                self.vehicle.collide(self._last_free_xy)  # walls and ladders are solid
            else:
                self._last_free_xy = (float(p[0]), float(p[1]))
        # an episode ends only after the body has been clear of that surface for gap_s (a body
        # pressed against a solid wall alternates touching / put back every step: one episode)
        started = {c for c in now if t_s - self._contact_seen.get(c, -math.inf) > self._gap_s}
        for c in now:
            self._contact_seen[c] = t_s
        for surface in sorted(started):
            speed = float(np.linalg.norm(self.prev_velocity if self.vehicle is not None else v))
            if surface.split(":", 1)[0] in _GROUND_SURFACES:
                resting = self.vehicle.on_ground if self.vehicle is not None else True
                vz_signed = float(self.prev_velocity[2] if self.vehicle is not None else v[2])
                vz = abs(vz_signed)
                # a touch-down: resting, or coming down with the body a few cm above resting height, its
                # tilted footprint's prop tip meeting the surface a moment before its centre rests (not
                # over a shaft's opening, where touching the street from below is a strike on the rim)
                ground_z = self.world.floor_z_at(p[0], p[1], z_m=p[2])
                touching_down = (vz_signed <= 0.0 and p[2] - self._half_h <= ground_z + 0.05
                                 and (surface != "ground" or self.world.shaft_at(p[0], p[1]) is None))
                if (resting or touching_down) and vz <= self._hard_landing_m_s:
                    continue  # a landing, not a collision
            c = Collision(time_s=t_s, surface=surface, position_m=tuple(float(x) for x in p), speed_m_s=speed)
            self.collisions.append(c)
            log.warning("collision with %s at %s (%.2f m/s)", surface, np.round(p, 3).tolist(), speed)
