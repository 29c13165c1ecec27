"""How the mission steers: routes through the bridge's trajectory, the climb and the hover inside the shaft
on the free centre the ToF camera sees, and the flown path that ABORT and ASCEND retrace.

Inside the shaft the climb (ASCEND, ABORT) steers like the descent: the lateral setpoint (the shaft's free
centre) goes straight to the autopilot with a lead, and the climb slows with the lateral error and stops
beyond ``shaft_lateral_stop_m``. With a top ToF camera (``Steering.ascent``, an
:class:`~onboard.mission.ascent.AscentGuide`) the free centre *above* the drone, re-planned every frame,
leads the climb; the shaft's centre seen below and the flown path are the fallback when it fails.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import numpy as np

from onboard.mission.settings import MissionSettings


def v3(p: Sequence[float]) -> np.ndarray:
    return np.asarray(p, dtype=float).reshape(3)


def vec3(p: Sequence[float]) -> tuple[float, float, float]:
    a = v3(p)
    return (float(a[0]), float(a[1]), float(a[2]))


class Steering:
    """Routes, shaft-relative steering and the flown path of one flight.

    Parameters
    ----------
    bridge : Bridge
        Where setpoints go (``set_position_target``).
    settings : MissionSettings
    shaft_axis : callable
        ``(pos, now_s) -> (x, y) or None``: the shaft's free centre in ``map`` from a fresh estimate.
    climb_lateral : callable, optional
        ``(pos, now_s) -> (x, y) or None``: the climb's lateral target from the bottom ToF camera (the
        descent controller's: the free centre below blended with the shaft's); None: the shaft's centre.
    """

    def __init__(self, bridge: Any, settings: MissionSettings, shaft_axis: Callable[[np.ndarray, float], np.ndarray | None],
                 climb_lateral: Callable[[np.ndarray, float], np.ndarray | None] | None = None) -> None:
        self.bridge = bridge
        self.settings = settings
        self._shaft_axis = shaft_axis
        self.climb_lateral = climb_lateral
        self.street_z = 0.0  # map z of the street: the take-off height unless settings.street_z_m
        self.in_shaft = False  # a descent began and the drone has not come out yet
        self.yaw: float | None = None
        self.route: list[np.ndarray] = []
        self.route_speed = settings.cruise_speed_m_s
        self.climb_xy: np.ndarray | None = None  # the last lateral target of the climb inside the shaft
        self.ascent: Any = None  # an AscentGuide: the climb's target from the top ToF camera (None: none)
        self.hold_point: np.ndarray | None = None
        self.path: list[np.ndarray] = []  # flown path while airborne (for ABORT/ASCEND)
        self.path_axis: list[np.ndarray | None] = []  # the filtered shaft axis when each path point was recorded
        self.descent_start_index = 0

    def new_flight(self, street_z: float, yaw: float | None) -> None:
        self.street_z, self.yaw = float(street_z), yaw
        self.in_shaft = False
        self.path, self.path_axis = [], []
        self.descent_start_index = 0

    # -- routes ---------------------------------------------------------------------------------

    def set_route(self, points: list[np.ndarray], speed_m_s: float) -> None:
        self.route = [np.asarray(p, dtype=float).copy() for p in points]
        self.route_speed = float(speed_m_s)
        self.climb_xy = None
        if self.ascent is not None:
            self.ascent.reset()  # a new route: a new climb for the top ToF's guidance

    def above(self, p: np.ndarray) -> np.ndarray:
        """``p``'s x, y at take-off altitude."""
        return np.array([p[0], p[1], self.street_z + self.settings.takeoff_altitude_m])

    def follow_route(self, pos: np.ndarray) -> bool:
        """Steer along the route (through the bridge's trajectory); True when its last point is reached."""
        tol = self.settings.arrive_tolerance_m
        if self.climb_xy is not None:  # just out of the shaft: no jump back to the drifted path at the rim
            for p in self.route:
                p[:2] = self.climb_xy
            self.climb_xy = None
        while len(self.route) > 1 and float(np.linalg.norm(pos - self.route[0])) <= max(tol, 0.2):
            self.route.pop(0)
        if not self.route:
            self.hold_at(pos if self.hold_point is None else self.hold_point)
            if self.hold_point is None:
                self.hold_point = pos.copy()
            return True
        target = self.route[0].copy()
        speed = self.route_speed
        if self.in_shaft and pos[2] < self.street_z:  # inside the shaft: gusts, walls within a hand's width
            speed = min(speed, self.settings.shaft_speed_m_s)
        self.bridge.set_position_target(vec3(target), self.yaw, max_speed_m_s=speed)
        return len(self.route) == 1 and float(np.linalg.norm(pos - target)) <= tol

    def hold_at(self, p: np.ndarray) -> None:
        self.bridge.set_position_target(vec3(p), self.yaw, max_speed_m_s=self.settings.cruise_speed_m_s)

    def hover_point(self, pos: np.ndarray) -> np.ndarray:
        if self.hold_point is None:
            self.hold_point = pos.copy()
        return self.hold_point

    # -- inside the shaft -------------------------------------------------------------------------

    def inside_shaft(self, pos: np.ndarray) -> bool:
        """In the shaft or still near its rim (the body is clear half a metre above the street)."""
        return bool(self.in_shaft and pos[2] < self.street_z + 0.5)

    def lead_xy(self, target_xy: np.ndarray, pos_xy: np.ndarray) -> np.ndarray:
        """A lateral setpoint leading the target by ``shaft_lead_gain`` × the error (clipped to
        ``shaft_max_lead_m``): the autopilot's position loop is soft against the shaft's gusts, as in the
        descent controller."""
        s = self.settings
        lead = s.shaft_lead_gain * (target_xy - pos_xy)
        n = float(np.hypot(*lead))
        if n > s.shaft_max_lead_m:
            lead *= s.shaft_max_lead_m / n
        return target_xy + lead

    def climb_step(self, pos: np.ndarray, now: float) -> bool:
        """ASCEND / ABORT: True when the route's last point is reached.

        Inside the shaft the route (the flown path reversed, drift-corrected by the shaft's axis when it
        was built) sets the height; laterally the drone flies on the free area's centre the ToF camera sees
        now (no fresh estimate: the drift-corrected flown path); with a top ToF camera, on the free centre it
        sees above, re-planned every frame (when it fails: as without it). The lateral setpoint goes straight to the
        autopilot with a lead, and the climb slows with the lateral error and stops beyond
        ``shaft_lateral_stop_m`` (a shaft may narrow upwards: never rise into a rim off-centre).
        """
        s = self.settings
        if not self.inside_shaft(pos) or not self.route:
            return self.follow_route(pos)
        axis = self._shaft_axis(pos, now)
        if self.climb_lateral is not None:
            below = self.climb_lateral(pos, now)  # the descent's own lateral target (free centre below + shaft)
            if below is not None:
                axis = below
        up = self.ascent.target(pos, now, self.street_z, axis) if self.ascent is not None else None
        while len(self.route) > 1 and abs(float(pos[2] - self.route[0][2])) <= max(s.arrive_tolerance_m, 0.2):
            self.route.pop(0)
        wp = self.route[0]
        if up is not None and axis is not None:
            # the top ToF's free centre above pulls the bottom camera's target (the descent's blend)
            corr = s.climb_top_weight * (up - axis)
            n = float(np.hypot(*corr))
            if n > s.climb_top_max_correction_m:
                corr *= s.climb_top_max_correction_m / n
            axis = axis + corr
        elif up is not None:
            axis = up  # no bottom target: the top ToF's free centre above leads the climb
        lat = axis if axis is not None else wp[:2].copy()
        self.climb_xy = lat.copy()
        err = float(np.hypot(*(lat - pos[:2])))
        v = min(self.route_speed, s.shaft_speed_m_s)
        if axis is None:
            v *= 0.5  # blind: slower
        if err >= s.shaft_lateral_stop_m:
            v = 0.0
        elif err > s.shaft_lateral_tolerance_m:
            v *= (s.shaft_lateral_stop_m - err) / (s.shaft_lateral_stop_m - s.shaft_lateral_tolerance_m)
        z = float(wp[2])
        if z > pos[2]:
            z = min(z, float(pos[2]) + v * s.descent_lead_s)
        else:
            z = max(z, float(pos[2]) - v * s.descent_lead_s)
        sp_xy = self.lead_xy(lat, pos[:2])
        self.bridge.set_position_target((float(sp_xy[0]), float(sp_xy[1]), z), self.yaw)
        return False

    def hold_in_shaft(self, point: np.ndarray, pos: np.ndarray, now: float) -> None:
        """Hover at ``point``'s height inside the shaft, laterally on the descent's own target when the
        bottom ToF camera gives one (``climb_lateral``: the free centre of the newest plan blended with the
        shaft's, clear of the ladder, as the descent and the climb steer), else on the shaft's centre when
        the ToF sees it (the held point is in the drifting estimate), with the lateral lead."""
        below = self.climb_lateral(pos, now) if self.climb_lateral is not None else None
        axis = below if below is not None else self._shaft_axis(pos, now)
        lat = axis if axis is not None else np.asarray(point[:2], dtype=float)
        sp_xy = self.lead_xy(lat, pos[:2])
        self.bridge.set_position_target((float(sp_xy[0]), float(sp_xy[1]), float(point[2])), self.yaw)

    # -- the flown path ---------------------------------------------------------------------------

    def record_path(self, pos: np.ndarray, axis_now: np.ndarray | None) -> None:
        """Add ``pos`` once ``path_spacing_m`` from the last point, with the shaft axis seen then."""
        if not self.path or float(np.linalg.norm(pos - self.path[-1])) >= self.settings.path_spacing_m:
            if len(self.path) < 100_000:
                self.path.append(pos.copy())
                self.path_axis.append(None if axis_now is None else axis_now.copy())

    def retrace_route(self, start_index: int, pos: np.ndarray, axis_now: np.ndarray | None) -> list[np.ndarray]:
        """Back along the flown path until out of the shaft (at take-off altitude over the manhole)."""
        s = self.settings
        alt = self.street_z + s.takeoff_altitude_m
        street = self.street_z
        route: list[np.ndarray] = []
        if pos[2] < alt - s.arrive_tolerance_m and not self.in_shaft:
            route.append(np.array([pos[0], pos[1], alt]))  # not in a shaft: straight up
        elif pos[2] < alt - s.arrive_tolerance_m:
            path = self.path[start_index:]
            if path:  # start from the flown point nearest to where the drone is now
                nearest = int(np.argmin([float(np.linalg.norm(p - pos)) for p in path]))
                path = path[: nearest + 1]
            shift = self.path_drift_shifts(start_index, len(path), axis_now)
            for p, d in zip(reversed(path), reversed(shift)):
                route.append(p + d)
                if p[2] >= street + 0.5 * s.takeoff_altitude_m and p[2] >= pos[2]:
                    break  # out of the shaft: the rest is plain air
            top = route[-1] if route else pos
            route.append(np.array([top[0], top[1], alt]))
        return route

    def path_drift_shifts(self, start: int, n: int, now_axis: np.ndarray | None) -> list[np.ndarray]:
        """For the path points ``start … start+n-1``: how far (x, y) the autopilot's estimate has drifted
        since each was recorded, by the shaft's axis then and ``now_axis`` (the newest the ToF saw). Points
        recorded before the axis was seen take the nearest later one's shift; none at all: no shift."""
        axes = self.path_axis[start : start + n]
        axes = axes + [None] * (n - len(axes))
        out = [np.zeros(3) for _ in range(n)]
        if now_axis is None:
            return out
        nxt: np.ndarray | None = None
        for i in range(n - 1, -1, -1):  # propagate down the list from the deepest known point
            if axes[i] is not None:
                nxt = axes[i]
        last: np.ndarray | None = None
        for i in range(n):
            a = axes[i] if axes[i] is not None else (last if last is not None else nxt)
            if axes[i] is not None:
                last = axes[i]
            if a is not None:
                d = now_axis - a
                n_d = float(np.hypot(*d))
                out[i][:2] = d if n_d <= 0.5 else d * (0.5 / n_d)
        return out
