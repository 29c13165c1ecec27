"""Prop wash in a confined shaft: the disturbance a hovering quadrotor makes for itself in a manhole.

The model and where each number comes from are in ``docs/disturbances.md``; in short:

* **Mass conservation.** A hovering rotor pushes air down through its discs at the induced velocity of
  momentum theory, ``v_h = sqrt(T / (2 ρ A))`` with ``T = m g`` and ``A`` the total disc area. The shaft's
  floor is closed (water), so the same mass flow must come back up through the annulus between the
  body and the wall: ``u_up = A v_h / A_annulus``.
* **Wall suction (negative stiffness).** When the body sits off the axis, the gap on the near side is
  narrower and the returning flow there faster (``u ∝ 1 / gap``, the flow splits between the two
  sides by their area); by Bernoulli the pressure on the near side is lower, so the body is pulled
  towards the near wall: ``F = ½ ρ A_side (u_near² − u_far²)``.
* **Recirculation turbulence.** The returning flow is turbulent; its pressure fluctuations on the body's
  side, ``ρ u_up u'`` with a turbulence intensity ``u' / u_up`` of a recirculating confined jet, give a
  random lateral force, modelled as an Ornstein–Uhlenbeck process whose correlation time is the time
  the flow takes to pass the body.

Everything acts only while the body is inside a shaft (its bottom below the street); the acceleration
is what :class:`sim.vehicle.Quadrotor` adds to its dynamics (``WindField``: position, time → m/s²).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sewerdrone.airframe import AIRFRAME

__all__ = ["PropWashParams", "PropWash"]

GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class PropWashParams:
    """The vehicle and air numbers of the model (SI units; sources in ``docs/disturbances.md``).

    ``mass_kg``: take-off mass (the thesis gives none: ~1 kg for a 4S 5000 mAh pack, two cameras, a
    companion computer on a 258 mm frame); ``rotor_diameter_m`` × ``rotors``: the discs; ``body_width_m`` ×
    ``body_height_m``: the body's side (the flow passes it); ``footprint_area_m2``: what the body blocks
    of the shaft's cross-section; ``air_density_kg_m3``: air at 15 °C;
    ``turbulence_intensity``: u'/u of the returning flow; ``max_accel_m_s2``: a cap of the wall suction
    (the model's 1/gap diverges at the wall; contact is the simulator's business there).
    """

    mass_kg: float = 1.0
    rotor_diameter_m: float = AIRFRAME.prop_diameter_m  # 4-inch propellers (sewerdrone.airframe)
    rotors: int = 4
    body_width_m: float = AIRFRAME.width_m
    body_height_m: float = AIRFRAME.height_m
    footprint_area_m2: float = 0.0  # 0: the airframe's footprint polygon
    air_density_kg_m3: float = 1.225
    turbulence_intensity: float = 0.15
    max_accel_m_s2: float = 3.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.footprint_area_m2) and self.footprint_area_m2 >= 0):
            raise ValueError(f"footprint_area_m2 must be ≥ 0, got {self.footprint_area_m2!r}")
        for name in ("mass_kg", "rotor_diameter_m", "body_width_m", "body_height_m", "air_density_kg_m3", "max_accel_m_s2"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
        if isinstance(self.rotors, bool) or not isinstance(self.rotors, int) or not 1 <= self.rotors <= 12:
            raise ValueError(f"rotors must be an integer within [1, 12], got {self.rotors!r}")
        if not 0.0 <= self.turbulence_intensity <= 1.0:
            raise ValueError(f"turbulence_intensity must be within [0, 1], got {self.turbulence_intensity!r}")

    @property
    def disc_area_m2(self) -> float:
        return self.rotors * math.pi * (self.rotor_diameter_m / 2) ** 2

    @property
    def induced_velocity_m_s(self) -> float:
        """Hover induced velocity of momentum theory, v_h = sqrt(m g / (2 ρ A))."""
        return math.sqrt(self.mass_kg * GRAVITY_M_S2 / (2.0 * self.air_density_kg_m3 * self.disc_area_m2))


class PropWash:
    """The prop-wash acceleration field of one vehicle in ``world`` (a :class:`sim.world.World`).

    Call it as a ``WindField``: ``wash(position_m, time_s) -> (3,) m/s²`` (ENU). Its turbulence is
    an OU process driven by its own generator (``seed``), advanced by the calls' time steps, so the
    same seed and the same trajectory give the same disturbance.
    """

    def __init__(self, world: object, params: PropWashParams = PropWashParams(), *, seed: int = 0) -> None:
        if not isinstance(params, PropWashParams):
            raise ValueError(f"params must be PropWashParams, got {type(params).__name__}")
        self.world = world
        self.params = params
        self._rng = np.random.default_rng(seed)
        self._t: float | None = None
        self._turb = (0.0, 0.0)  # the OU turbulence (m/s², x and y)
        self.last: dict[str, float] = {}
        if params.footprint_area_m2 > 0:
            self.footprint_area_m2 = float(params.footprint_area_m2)
        else:
            xy = np.asarray(AIRFRAME.footprint_xy_m, dtype=float)
            x, y = xy[:, 0], xy[:, 1]
            self.footprint_area_m2 = float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2)

    def flow(self, radius_m: float, offset_m: float) -> tuple[float, float, float]:
        """``(u_up, a_suction, sigma_turb)`` for a shaft of wall radius ``radius_m`` with the body
        ``offset_m`` off its axis: the mean returning flow (m/s), the suction towards the near wall
        (m/s², ≥ 0) and the σ of the turbulent lateral acceleration (m/s²)."""
        P = self.params
        half = P.body_width_m / 2
        shaft_area = math.pi * radius_m * radius_m
        annulus = max(shaft_area - self.footprint_area_m2, 1e-3)
        u_up = P.disc_area_m2 * P.induced_velocity_m_s / annulus
        gap0 = max(radius_m - half, 1e-3)
        e = min(abs(offset_m), gap0 - 1e-3)
        # the flow splits between the near and far halves of the annulus; by continuity each half's
        # speed is inversely proportional to its gap
        g_near, g_far = gap0 - e, gap0 + e
        u_near = u_up * gap0 / g_near
        u_far = u_up * gap0 / g_far
        side = P.body_width_m * P.body_height_m
        f = 0.5 * P.air_density_kg_m3 * side * (u_near * u_near - u_far * u_far)
        a_suction = min(f / P.mass_kg, P.max_accel_m_s2)
        # two sides of the body, fluctuating independently: sqrt(2) ρ u u' A_side
        sigma = math.sqrt(2.0) * P.air_density_kg_m3 * u_up * (P.turbulence_intensity * u_up) * side / P.mass_kg
        return u_up, a_suction, sigma

    def __call__(self, position_m: np.ndarray, time_s: float) -> np.ndarray:
        x, y, z = np.asarray(position_m, dtype=float).reshape(3).tolist()
        return np.array(self.accel(x, y, z, time_s))

    def accel(self, x: float, y: float, z: float, time_s: float) -> tuple[float, float, float]:
        """:meth:`__call__` of the position ``(x, y, z)`` (map, m) on plain floats: the same operations
        in the same order (the physics step calls it every sub-step)."""
        dt = 0.0 if self._t is None else max(0.0, float(time_s) - self._t)
        self._t = float(time_s)
        bottom = z - self.params.body_height_m / 2
        shaft = self.world.shaft_at(x, y) if bottom < 0.0 else None
        if shaft is None:
            self._turb = (0.0, 0.0)
            self.last = {}
            return (0.0, 0.0, 0.0)
        cx, cy = shaft.center_xy_m
        dx, dy = x - cx, y - cy
        e = float(np.hypot(dx, dy))  # libm's hypot, as for arrays (math.hypot rounds differently)
        depth = max(0.0, -float(z))
        radius = float(shaft.radius_at(min(depth, shaft.depth_m)))
        u_up, a_s, sigma = self.flow(radius, e)
        ox = oy = 0.0
        if e > 1e-6:
            ox, oy = 0.0 + a_s * dx / e, 0.0 + a_s * dy / e
        # OU turbulence, correlation time = the time the returning flow takes to pass the body
        tau = max(self.params.body_height_m / max(u_up, 1e-3), 0.02)
        tx, ty = self._turb
        if dt > 0:
            alpha = math.exp(-dt / tau)
            k = sigma * math.sqrt(1 - alpha * alpha)
            nx, ny = self._rng.standard_normal(2).tolist()
            tx, ty = alpha * tx + k * nx, alpha * ty + k * ny
            self._turb = (tx, ty)
        self.last = {"u_up_m_s": u_up, "suction_m_s2": a_s, "turbulence_sigma_m_s2": sigma, "tau_s": tau}
        return (ox + tx, oy + ty, 0.0)
