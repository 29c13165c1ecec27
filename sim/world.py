"""The simulated world: a street (the plane z = 0 of ``map``) with open shafts, distractors and
flat markings painted on it (discs with or without a frame ring, rectangles: texture only).

Geometry only; the cameras (:mod:`sim.cameras`) render it and the vehicle asks it for contacts.

Frames and units: everything is in ``map`` (ENU, z up, origin at take-off, street at z = 0),
metres and radians. A shaft is a vertical solid of revolution about the axis through
``center_xy_m``: at a depth ``d`` below the street (z = −d) its wall has radius
``radius_at(d)``, piecewise linear between the points of ``radius_profile`` (a cylinder or
cone segments), down to the floor at z = −``depth_m`` (covered by ``water_depth_m`` of water).
A ladder is a slab along the wall, on the wall's side at ``bearing_rad`` (counter-clockwise
from +x of ``map``), ``width_m`` wide and reaching ``depth_m`` inwards from the wall.

Validation: the dataclasses check their values in ``__post_init__`` and raise
:class:`~sewerdrone.errors.SettingsError` naming the field and the allowed range
(:mod:`sim.scenario` prefixes the field with its place in the scenario file).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from sewerdrone.airframe import AIRFRAME, Airframe, strip_gap_m
from sewerdrone.errors import SettingsError
from sewerdrone.settings import check_name, check_range

__all__ = [
    "DISTRACTOR_KINDS",
    "DiscMarking",
    "Distractor",
    "GroundStyle",
    "Ladder",
    "MIN_RADIUS_M",
    "RayHits",
    "RectMarking",
    "SafeZone",
    "Shaft",
    "Surface",
    "World",
]

#: Narrowest shaft radius the world accepts (a 600 mm opening, thesis §4.3).
MIN_RADIUS_M = 0.30
MAX_RADIUS_M = 2.0
MAX_DEPTH_M = 30.0
MAX_COORD_M = 100.0
DISTRACTOR_KINDS = ("closed_cover", "drain_grate", "planter", "shadow")
#: allowed diameter range (m) per distractor kind
DISTRACTOR_DIAMETERS_M = {
    "closed_cover": (0.4, 1.2),
    "drain_grate": (0.15, 0.6),
    "planter": (0.8, 3.0),
    "shadow": (0.2, 3.0),
}


class Surface:
    """Codes of the surfaces a ray can hit (``RayHits.surface``)."""

    NONE = 0  # sky: no hit
    GROUND = 1
    WALL = 2
    LADDER = 3
    FLOOR = 4  # the water surface on the floor

    NAMES = {0: "none", 1: "ground", 2: "wall", 3: "ladder", 4: "floor"}


def _check_xy(name: str, value) -> tuple[float, float]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise SettingsError(name, f"must be a pair [x, y] of numbers, got {value!r}")
    x = check_range(name, value[0], -MAX_COORD_M, MAX_COORD_M)
    y = check_range(name, value[1], -MAX_COORD_M, MAX_COORD_M)
    return (x, y)


@dataclass(frozen=True)
class GroundStyle:
    """How the street looks (the tracking camera's texture); it has no geometry.

    The road runs along +x between the kerbs at ``curbs_y_m``; beyond each kerb lies a pavement
    of tiles ``sidewalk_width_m`` wide, then grass. ``lane_lines_y_m`` are dashed road markings
    along x. ``resolution_m`` is the texture's pixel size, ``margin_m`` how far the texture reaches
    beyond the scene's features (farther ground fades to the asphalt's mean grey).
    """

    asphalt_gray: float = 105.0
    asphalt_contrast: float = 14.0
    curbs_y_m: tuple[float, ...] = (-4.0, 4.0)
    sidewalk_width_m: float = 2.0
    lane_lines_y_m: tuple[float, ...] = (-1.75,)
    grass_patches: int = 2
    resolution_m: float = 0.01
    margin_m: float = 8.0

    def __post_init__(self) -> None:
        check_range("asphalt_gray", self.asphalt_gray, 30.0, 220.0)
        check_range("asphalt_contrast", self.asphalt_contrast, 0.0, 60.0)
        check_range("sidewalk_width_m", self.sidewalk_width_m, 0.0, 10.0)
        check_range("resolution_m", self.resolution_m, 0.005, 0.05)
        check_range("margin_m", self.margin_m, 1.0, 30.0)
        if isinstance(self.grass_patches, bool) or not isinstance(self.grass_patches, int):
            raise SettingsError("grass_patches", f"must be an integer within [0, 20], got {self.grass_patches!r}")
        check_range("grass_patches", self.grass_patches, 0, 20)
        for name in ("curbs_y_m", "lane_lines_y_m"):
            values = getattr(self, name)
            if isinstance(values, (str, bytes)) or not isinstance(values, (tuple, list)):
                raise SettingsError(name, f"must be a list of numbers within [-{MAX_COORD_M}, {MAX_COORD_M}]")
            if len(values) > 8:
                raise SettingsError(name, f"must have at most 8 entries, got {len(values)}")
            for v in values:
                check_range(name, v, -MAX_COORD_M, MAX_COORD_M)
            object.__setattr__(self, name, tuple(float(v) for v in values))


@dataclass(frozen=True)
class Ladder:
    """A ladder slab inside a shaft's wall, on the side at ``bearing_rad`` from the axis.

    Attributes
    ----------
    bearing_rad : float
        Direction from the shaft axis to the ladder, counter-clockwise from +x of ``map``.
    width_m : float
        Width along the wall (tangential), 0.14 m in the thesis' test shafts.
    depth_m : float
        How far the slab reaches inwards from the wall (radially).
    """

    bearing_rad: float
    width_m: float = 0.14
    depth_m: float = 0.10

    def __post_init__(self) -> None:
        check_range("bearing_rad", self.bearing_rad, -2 * math.pi, 2 * math.pi)
        check_range("width_m", self.width_m, 0.02, 0.6)
        check_range("depth_m", self.depth_m, 0.01, 0.25)

    @property
    def direction_xy(self) -> np.ndarray:
        """Unit vector (2,) from the axis towards the ladder, in ``map``."""
        return np.array([math.cos(self.bearing_rad), math.sin(self.bearing_rad)])


@dataclass(frozen=True)
class Shaft:
    """An open shaft (manhole) below the street.

    Attributes
    ----------
    name : str
        Unique name (letters, digits, '_' or '-'); contacts are named ``"wall:<name>"`` etc.
    center_xy_m : (float, float)
        The axis in ``map``.
    depth_m : float
        From the street (z = 0) down to the floor (z = −depth_m).
    radius_profile : tuple of (depth below street m, radius m)
        Piecewise-linear wall radius; depths start at 0 and increase; the last radius holds down
        to the floor. Every radius is at least ``MIN_RADIUS_M`` (0.30 m).
    ladder : Ladder or None
    rim_width_m : float
        Width of the bright frame around the opening on the street (texture only).
    water_depth_m : float
        Water on the floor; the ToF camera sees its surface.
    """

    name: str
    center_xy_m: tuple[float, float]
    depth_m: float
    radius_profile: tuple[tuple[float, float], ...]
    ladder: Ladder | None = None
    rim_width_m: float = 0.08
    water_depth_m: float = 0.05
    _depths: np.ndarray = field(init=False, repr=False, compare=False)
    _radii: np.ndarray = field(init=False, repr=False, compare=False)
    _segs: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        check_name("name", self.name)
        object.__setattr__(self, "center_xy_m", _check_xy("center_xy_m", self.center_xy_m))
        check_range("depth_m", self.depth_m, 0.5, MAX_DEPTH_M)
        prof = self.radius_profile
        if isinstance(prof, (str, bytes)) or not isinstance(prof, (tuple, list)) or not prof:
            raise SettingsError("radius_profile", "must be a non-empty list of [depth_m, radius_m] pairs")
        pairs = []
        for i, p in enumerate(prof):
            if isinstance(p, (str, bytes)) or not isinstance(p, (tuple, list)) or len(p) != 2:
                raise SettingsError(f"radius_profile[{i}]", f"must be a pair [depth_m, radius_m], got {p!r}")
            d = check_range(f"radius_profile[{i}].depth_m", p[0], 0.0, float(self.depth_m))
            r = check_range(f"radius_profile[{i}].radius_m", p[1], MIN_RADIUS_M, MAX_RADIUS_M)
            if i == 0 and d != 0.0:
                raise SettingsError("radius_profile[0].depth_m", f"must be 0 (the profile starts at the street), got {d}")
            if pairs and d <= pairs[-1][0]:
                raise SettingsError(f"radius_profile[{i}].depth_m", f"must be greater than the previous depth {pairs[-1][0]}, got {d}")
            pairs.append((d, r))
        if pairs[-1][0] < self.depth_m:
            pairs.append((float(self.depth_m), pairs[-1][1]))
        object.__setattr__(self, "radius_profile", tuple(pairs))
        if self.ladder is not None and not isinstance(self.ladder, Ladder):
            raise SettingsError("ladder", f"must be a Ladder or None, got {type(self.ladder).__name__}")
        check_range("rim_width_m", self.rim_width_m, 0.0, 0.3)
        check_range("water_depth_m", self.water_depth_m, 0.0, min(1.0, 0.5 * float(self.depth_m)))
        object.__setattr__(self, "_depths", np.array([p[0] for p in pairs]))
        object.__setattr__(self, "_radii", np.array([p[1] for p in pairs]))
        # the opening's and the widest radius, read by the contact checks every physics tick (not fields)
        object.__setattr__(self, "_opening_max_r", (float(self._radii[0]), float(self._radii.max())))
        object.__setattr__(self, "_segs", tuple(tuple(float(v) for v in row) for row in self.segments()))
        # the ladder must leave the airframe a way down: from its face to the opposite wall at least the
        # drone's width + 0.1 m (a 600 mm shaft takes a ladder reaching 0.24 m in; field ladders reach 0.05–0.15 m)
        if self.ladder is not None:
            reach = 2 * self.min_radius_m - AIRFRAME.width_m - 0.1
            if self.ladder.depth_m > reach + 1e-9:
                raise SettingsError("ladder.depth_m", f"must leave the drone's width + 0.1 m to the opposite wall: at most {reach:.2f}, got {self.ladder.depth_m}")

    # -- geometry -------------------------------------------------------------------------------

    def radius_at(self, depth_m: float) -> float:
        """Wall radius (m) at ``depth_m`` below the street (clamped to the profile's ends)."""
        return float(np.interp(depth_m, self._depths, self._radii))

    @property
    def opening_radius_m(self) -> float:
        """Radius of the opening in the street (the wall's radius at depth 0)."""
        return self._opening_max_r[0]

    @property
    def min_radius_m(self) -> float:
        return float(self._radii.min())

    @property
    def max_radius_m(self) -> float:
        return self._opening_max_r[1]

    def min_radius_between(self, depth_a_m: float, depth_b_m: float) -> float:
        """Narrowest wall radius over the depth range [a, b] (m)."""
        lo, hi = sorted((float(depth_a_m), float(depth_b_m)))
        lo, hi = max(lo, 0.0), min(hi, float(self.depth_m))
        if hi < lo:
            return math.inf
        inner = [r for d, r in zip(self._depths, self._radii) if lo < d < hi]
        return min([self.radius_at(lo), self.radius_at(hi), *inner])

    def safe_zone(self, depth_m: float | None = None) -> "SafeZone":
        """The largest disc free of wall and ladder in the cross-section at ``depth_m`` below the
        street (default: the narrowest), the thesis's safe zone: its centre is the axis the descent
        should follow. On a 2 mm grid (cv2 distance transform)."""
        if depth_m is None:
            depth_m = float(self._depths[int(np.argmin(self._radii))])
        d = float(depth_m)
        if not (math.isfinite(d) and 0.0 <= d <= float(self.depth_m)):
            raise ValueError(f"depth_m must be within [0, {self.depth_m}], got {depth_m!r}")
        return _safe_zone(self, round(d, 3))

    def segments(self) -> np.ndarray:
        """Wall segments (S, 4): ``(depth_top, depth_bottom, A, B)`` with radius ``A + B z`` there."""
        d0, d1 = self._depths[:-1], self._depths[1:]
        r0, r1 = self._radii[:-1], self._radii[1:]
        k = (r1 - r0) / (d1 - d0)
        # r(d) = r0 + k (d − d0) and d = −z  →  r(z) = (r0 − k d0) − k z
        return np.column_stack((d0, d1, r0 - k * d0, -k))


@dataclass(frozen=True)
class SafeZone:
    """The largest disc free of wall and ladder in a shaft's cross-section (``map``, metres)."""

    center_xy_m: tuple[float, float]
    radius_m: float
    depth_m: float


@lru_cache(maxsize=512)
def _safe_zone(s: Shaft, depth_m: float) -> SafeZone:
    import cv2

    r = s.radius_at(depth_m)
    step = 0.002
    n = int(math.ceil(2 * (r + 0.01) / step)) + 1
    g = (np.arange(n) - (n - 1) / 2) * step
    X, Y = np.meshgrid(g, g)
    free = np.hypot(X, Y) < r
    if s.ladder is not None:
        u = s.ladder.direction_xy
        rho = X * u[0] + Y * u[1]
        tau = -X * u[1] + Y * u[0]
        free &= ~((rho >= r - s.ladder.depth_m) & (np.abs(tau) <= s.ladder.width_m / 2))
    dt = cv2.distanceTransform(free.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    i = int(np.argmax(dt))
    iy, ix = divmod(i, n)
    cx, cy = s.center_xy_m
    return SafeZone((float(cx + g[ix]), float(cy + g[iy])), float(dt.flat[i] * step), float(depth_m))


@dataclass(frozen=True)
class Distractor:
    """A round thing on the street that is not an open shaft (flush with the street).

    ``kind`` is one of ``DISTRACTOR_KINDS``: "closed_cover", "drain_grate", "planter", "shadow".
    """

    kind: str
    center_xy_m: tuple[float, float]
    diameter_m: float

    def __post_init__(self) -> None:
        if self.kind not in DISTRACTOR_KINDS:
            raise SettingsError("kind", f"must be one of {', '.join(DISTRACTOR_KINDS)}, got {self.kind!r}")
        object.__setattr__(self, "center_xy_m", _check_xy("center_xy_m", self.center_xy_m))
        lo, hi = DISTRACTOR_DIAMETERS_M[self.kind]
        check_range("diameter_m", self.diameter_m, lo, hi)


@dataclass(frozen=True)
class DiscMarking:
    """A flat disc painted on the street in one grey (a lid, a round patch), optionally inside a
    frame ring ``ring_m`` wide of grey ``ring_gray`` (0: none). Texture only: no geometry."""

    center_xy_m: tuple[float, float]
    diameter_m: float
    gray: float
    ring_m: float = 0.0
    ring_gray: float = 120.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_xy_m", _check_xy("center_xy_m", self.center_xy_m))
        for name, lo, hi in (("diameter_m", 0.02, 5.0), ("gray", 0.0, 255.0), ("ring_m", 0.0, 0.5), ("ring_gray", 0.0, 255.0)):
            object.__setattr__(self, name, check_range(name, getattr(self, name), lo, hi))

    @property
    def outer_radius_m(self) -> float:
        """Radius (m) of the disc about the centre that holds the marking (its ring included)."""
        return self.diameter_m / 2 + self.ring_m


@dataclass(frozen=True)
class RectMarking:
    """A flat rectangle painted on the street in one grey (a patch, a grate's outline): ``size_m``
    (along, across) its heading ``yaw_rad`` (counter-clockwise from +x of ``map``). Texture only."""

    center_xy_m: tuple[float, float]
    size_m: tuple[float, float]
    gray: float
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_xy_m", _check_xy("center_xy_m", self.center_xy_m))
        if isinstance(self.size_m, (str, bytes)) or not hasattr(self.size_m, "__len__") or len(self.size_m) != 2:
            raise SettingsError("size_m", f"must be a pair [along, across] of numbers, got {self.size_m!r}")
        object.__setattr__(self, "size_m", tuple(check_range("size_m", v, 0.02, 5.0) for v in self.size_m))
        for name, lo, hi in (("gray", 0.0, 255.0), ("yaw_rad", -2 * math.pi, 2 * math.pi)):
            object.__setattr__(self, name, check_range(name, getattr(self, name), lo, hi))

    @property
    def outer_radius_m(self) -> float:
        """Radius (m) of the disc about the centre that holds the marking (half its diagonal)."""
        return math.hypot(*self.size_m) / 2


@dataclass(frozen=True)
class RayHits:
    """Where rays first meet the world.

    Attributes
    ----------
    range_m : ndarray (N,) float
        Distance along each (unit) ray; ``inf`` when it hits nothing (sky).
    surface : ndarray (N,) int8
        :class:`Surface` code of the surface hit.
    shaft_index : ndarray (N,) int16
        Index into ``World.shafts`` for wall, ladder and floor hits, else −1.
    """

    range_m: np.ndarray
    surface: np.ndarray
    shaft_index: np.ndarray


_EPS = 1e-9


@dataclass(frozen=True)
class _BodyCheck:
    surfaces: tuple[str, ...]
    clearance_m: float


_CLEAR = _BodyCheck((), math.inf)
#: the exact bits of a body's position and unit quaternion (the key of World's last ring test)
_BODY_KEY = struct.Struct("<7d")


def _rings_check(near: "Shaft | None", airframe: Airframe, p: tuple[float, float, float], q: tuple[float, float, float, float],
                 levels: int, need_clearance: bool, reach_xy: float = math.inf) -> _BodyCheck:
    """The body's rings against the street and the shaft ``near`` (None: the street only); every point of
    the body lies within ``reach_xy`` (m) horizontally of its centre ``p``."""
    rings = airframe.body_rings_map(p, q, levels=levels)
    zmin, zmax = float(rings[..., 2].min()), float(rings[..., 2].max())
    if zmin > 0:
        return _CLEAR
    if near is None:
        return _BodyCheck(("ground",), math.inf)
    return _shaft_contacts(near, rings, zmin, zmax, need_clearance, centre_xy=(p[0], p[1]), reach_xy=reach_xy)


def _ring_levels(airframe: Airframe, q: tuple[float, float, float, float]) -> tuple[int, float, float]:
    """Rings of the body to test (at most ~5 mm of horizontal shift between neighbours when tilted),
    and the sine and cosine of the body's tilt."""
    n = math.hypot(*q)
    x, y = q[1] / n, q[2] / n
    cos_tilt = min(1.0, abs(1.0 - 2.0 * (x * x + y * y)))  # |R[2, 2]|
    sin_tilt = math.sqrt(max(0.0, 1.0 - cos_tilt * cos_tilt))
    shift = airframe.height_m * sin_tilt
    return int(min(40, max(5, 2 + math.ceil(shift / 0.005)))), sin_tilt, cos_tilt


def _ladder_gap_bound(s: Shaft, x: float, y: float, rho_in: float) -> float:
    """Distance (m) from the point (x, y) to the ladder's half-strip (no ladder: inf)."""
    if s.ladder is None:
        return math.inf
    u = s.ladder.direction_xy
    dx, dy = x - s.center_xy_m[0], y - s.center_xy_m[1]
    rho, tau = dx * u[0] + dy * u[1], -dx * u[1] + dy * u[0]
    return math.hypot(max(rho_in - rho, 0.0), max(abs(tau) - s.ladder.width_m / 2, 0.0))


def _clear_by_reach(s: Shaft, x: float, y: float, z: float, reach_xy: float, reach_z: float) -> bool:
    """Whether a body within ``reach_xy`` horizontally and ``reach_z`` vertically of its centre is
    clear of every surface of ``s``."""
    dist = math.hypot(x - s.center_xy_m[0], y - s.center_xy_m[1])
    d_lo, d_hi = max(0.0, -(z + reach_z)), min(float(s.depth_m), -(z - reach_z))
    if z - reach_z <= -s.depth_m or d_hi < d_lo:
        return False
    r_min = s.min_radius_between(d_lo, d_hi)
    if dist + reach_xy >= r_min:
        return False
    if s.ladder is not None and _ladder_gap_bound(s, x, y, r_min - s.ladder.depth_m) <= reach_xy:
        return False
    return True


def _shaft_contacts(s: Shaft, rings: np.ndarray, zmin: float, zmax: float, need_clearance: bool, *,
                    centre_xy: tuple[float, float] = (0.0, 0.0), reach_xy: float = math.inf) -> _BodyCheck:
    """Contacts and side clearance of the body (rings (L, N, 3) in ``map``, every point of them within
    ``reach_xy`` horizontally of ``centre_xy``) by shaft ``s``.

    Wall: every vertical edge of the body's prism is tested at its ends and where it crosses a node
    of the radius profile (between nodes the wall is a cone: the gap is convex along a straight edge,
    so these points are where it is least); street: where the edges cross z = 0; ladder: each ring's
    polygon against the slab's cross-section (the narrowest wall over the ring's depths), exactly in
    2D; floor: any point at or below the floor.
    """
    cx, cy = s.center_xy_m
    bottom, top = rings[0], rings[-1]
    pts = [rings.reshape(-1, 3)]
    dzv = top[:, 2] - bottom[:, 2]
    if abs(float(dzv[0])) > 1e-9:
        for d in s._depths:
            t = (-float(d) - bottom[:, 2]) / dzv
            ok = (t > 0.0) & (t < 1.0)
            if ok.any():
                pts.append(bottom[ok] + t[ok, None] * (top[ok] - bottom[ok]))
    P = np.concatenate(pts)
    below = P[:, 2] <= 0.0
    P = P[below]
    rx, ry = P[:, 0] - cx, P[:, 1] - cy
    r = np.hypot(rx, ry)
    depth = np.clip(-P[:, 2], 0.0, float(s.depth_m))
    R_wall = np.interp(depth, s._depths, s._radii)
    at_street = P[:, 2] >= -1e-9
    names: list[str] = []
    straddles = zmax >= 0.0
    if straddles and at_street.any() and bool(np.all(r[at_street] >= s.opening_radius_m)) and bool(np.all(r >= R_wall)):
        return _BodyCheck(("ground",), math.inf)  # beside the opening, on the street
    gap_wall = R_wall - r
    under = ~at_street
    if straddles and bool(np.any(r[at_street] >= s.opening_radius_m)):
        names.append("ground")  # the body straddles the opening's edge at street level
    wall_min = float(gap_wall[under].min()) if under.any() else float(gap_wall.min())
    if under.any() and wall_min <= 0.0:
        names.append(f"wall:{s.name}")
    clearance = wall_min
    if s.ladder is not None:
        # the slab's inner face over the body's depths (the narrowest wall there), every ring at once
        d_lo, d_hi = max(0.0, -zmax), min(float(s.depth_m), -zmin)
        rho_in = s.min_radius_between(d_lo, d_hi) - s.ladder.depth_m
        # the body lies within reach_xy of its centre: it is at least this far from the slab (less a
        # margin far above the coordinates' rounding). When that is clear of the slab and (for the
        # clearance) no nearer than the wall, the slab's exact gap could change neither the names nor
        # the minimum: it is not computed (the same answer).
        lad_lb = _ladder_gap_bound(s, centre_xy[0], centre_xy[1], rho_in) - reach_xy - 1e-9
        if not (lad_lb > 0.0 and (not need_clearance or lad_lb >= clearance)):
            u = s.ladder.direction_xy
            dx, dy = rings[..., 0] - cx, rings[..., 1] - cy
            polys = np.stack((dx * u[0] + dy * u[1], -dx * u[1] + dy * u[0]), axis=-1)
            lad_min = strip_gap_m(polys, rho_in, s.ladder.width_m / 2, distance=need_clearance)
            if lad_min <= 0.0:
                names.append(f"ladder:{s.name}")
            clearance = min(clearance, lad_min)
    if zmin <= -s.depth_m:
        names.append(f"floor:{s.name}")
    return _BodyCheck(tuple(names), float(clearance))


@dataclass(frozen=True)
class World:
    """A scene: shafts, distractors, flat markings and the street's look; immutable and cheap to share.

    ``markings`` (:class:`DiscMarking`, :class:`RectMarking`) are painted into the street's texture
    in their order, after the distractors; they have no geometry.
    """

    shafts: tuple[Shaft, ...]
    distractors: tuple[Distractor, ...] = ()
    seed: int = 0
    ground: GroundStyle = field(default_factory=GroundStyle)
    markings: tuple[DiscMarking | RectMarking, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "shafts", tuple(self.shafts))
        object.__setattr__(self, "distractors", tuple(self.distractors))
        object.__setattr__(self, "markings", tuple(self.markings))
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**63:
            raise SettingsError("seed", f"must be an integer within [0, 2**63), got {self.seed!r}")
        names = [s.name for s in self.shafts]
        for i, s in enumerate(self.shafts):
            if not isinstance(s, Shaft):
                raise SettingsError(f"shafts[{i}]", f"must be a Shaft, got {type(s).__name__}")
            if names.index(s.name) != i:
                raise SettingsError(f"shafts[{i}].name", f"duplicate shaft name {s.name!r}")
            for j in range(i):
                o = self.shafts[j]
                gap = math.dist(s.center_xy_m, o.center_xy_m) - (s.max_radius_m + o.max_radius_m + s.rim_width_m + o.rim_width_m)
                if gap < 0.2:
                    raise SettingsError(
                        f"shafts[{i}].center_xy_m",
                        f"shaft {s.name!r} must keep at least 0.2 m (rim to rim, widest radius) from shaft {o.name!r}",
                    )
        for i, dist in enumerate(self.distractors):
            if not isinstance(dist, Distractor):
                raise SettingsError(f"distractors[{i}]", f"must be a Distractor, got {type(dist).__name__}")
            if dist.kind == "shadow":
                continue  # a shadow may fall anywhere
            for s in self.shafts:
                if math.dist(dist.center_xy_m, s.center_xy_m) < dist.diameter_m / 2 + s.opening_radius_m + s.rim_width_m + 0.05:
                    raise SettingsError(f"distractors[{i}].center_xy_m", f"{dist.kind} overlaps the opening of shaft {s.name!r}")
        if not isinstance(self.ground, GroundStyle):
            raise SettingsError("ground", f"must be a GroundStyle, got {type(self.ground).__name__}")
        for i, mk in enumerate(self.markings):
            if not isinstance(mk, (DiscMarking, RectMarking)):
                raise SettingsError(f"markings[{i}]", f"must be a DiscMarking or a RectMarking, got {type(mk).__name__}")
            for s in self.shafts:
                if math.dist(mk.center_xy_m, s.center_xy_m) < mk.outer_radius_m + s.opening_radius_m + s.rim_width_m:
                    raise SettingsError(f"markings[{i}].center_xy_m", f"the marking overlaps the opening of shaft {s.name!r}")

    # -- queries --------------------------------------------------------------------------------

    def shaft_at(self, x_m: float, y_m: float) -> Shaft | None:
        """The shaft whose opening (in the street) contains ``(x, y)``, else None."""
        for s in self.shafts:
            if math.hypot(x_m - s.center_xy_m[0], y_m - s.center_xy_m[1]) < s.opening_radius_m:
                return s
        return None

    def floor_z_at(self, x_m: float, y_m: float, *, z_m: float | None = None) -> float:
        """Height (m, ``map``) of what is below ``(x, y)``: 0 on the street, −depth in a shaft.

        With ``z_m`` below the street, a point inside a shaft's wider part (under the opening's
        edge) also gets that shaft's floor.
        """
        s = self.shaft_at(x_m, y_m)
        if s is not None:
            return -float(s.depth_m)
        if z_m is not None and z_m < 0:
            for s in self.shafts:
                if math.hypot(x_m - s.center_xy_m[0], y_m - s.center_xy_m[1]) < s.radius_at(-z_m):
                    return -float(s.depth_m)
        return 0.0

    def contacts(self, position_m, orientation_wxyz=(1.0, 0.0, 0.0, 0.0), *, airframe: Airframe = AIRFRAME) -> tuple[str, ...]:
        """Surfaces the drone's body touches at ``position_m`` (``map``, the body's centre).

        The body is the airframe's footprint (:mod:`sewerdrone.airframe`: the outline of body, arms
        and propeller discs) over its full height, turned by ``orientation_wxyz`` (roll, pitch and
        yaw). Names: ``"ground"``, ``"wall:<shaft>"``, ``"ladder:<shaft>"``, ``"floor:<shaft>"``;
        ``()`` when clear. Touching counts (distance ≤ 0).
        """
        return self._body_check(position_m, orientation_wxyz, airframe).surfaces

    def body_clearance_m(self, position_m, orientation_wxyz=(1.0, 0.0, 0.0, 0.0), *, airframe: Airframe = AIRFRAME) -> float:
        """Side clearance (m) of the drone's body to the nearest wall or ladder of the shaft it is in.

        The horizontal gap between the airframe's body (as in :meth:`contacts`) and the wall and
        ladder, over the part of the body below the street; ≤ 0 is a contact; ``inf`` when no part of
        the body is below the street by a shaft.
        """
        return self._body_check(position_m, orientation_wxyz, airframe, need_clearance=True).clearance_m

    def _body_check(self, position_m, orientation_wxyz, airframe: Airframe, *, need_clearance: bool = False) -> "_BodyCheck":
        # plain floats: this runs every physics tick, and most ticks end at the sphere test below
        try:
            x, y, z = (float(v) for v in np.ravel(position_m)) if isinstance(position_m, np.ndarray) else map(float, position_m)
        except (TypeError, ValueError):
            raise ValueError(f"position_m must be 3 finite numbers, got {position_m!r}") from None
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            raise ValueError(f"position_m must be 3 finite numbers, got {position_m!r}")
        try:
            q = tuple(float(v) for v in (np.ravel(orientation_wxyz) if isinstance(orientation_wxyz, np.ndarray) else orientation_wxyz))
        except (TypeError, ValueError):
            q = ()
        # an autopilot's quaternion is unit only to its float precision: normalise what is nearly unit
        if len(q) != 4 or not all(math.isfinite(v) for v in q) or not abs(math.hypot(*q) - 1.0) < 0.1:
            raise ValueError(f"orientation_wxyz must be a unit quaternion (w, x, y, z), got {orientation_wxyz!r}")
        qn = math.hypot(*q)
        q = (q[0] / qn, q[1] / qn, q[2] / qn, q[3] / qn)
        rb = airframe.bounding_radius_m
        if z - rb > 0:
            return _CLEAR
        near = None
        best = math.inf
        for s in self.shafts:
            dist = math.hypot(x - s.center_xy_m[0], y - s.center_xy_m[1])
            if dist < s.max_radius_m + rb and dist < best:
                near, best = s, dist
        levels, sin_tilt, cos_tilt = _ring_levels(airframe, q)
        # how far the body reaches from its centre: the footprint's radius, plus the tilted height
        reach_xy = airframe.radius_m + airframe.half_height_m * sin_tilt
        reach_z = airframe.half_height_m * cos_tilt + airframe.radius_m * sin_tilt
        if z - reach_z > 0:
            return _CLEAR
        if near is not None and not need_clearance and _clear_by_reach(near, x, y, z, reach_xy, reach_z):
            return _CLEAR
        # the ring test of the same body (bit for bit) as the last one gives the same answer: a drone resting
        # on the ground is tested every tick at one pose. Kept as one entry outside the fields (not compared).
        key = _BODY_KEY.pack(x, y, z, *q)
        memo = self.__dict__.get("_rings_memo")
        if memo is not None and memo[0] == key and memo[1] is airframe and memo[2] == need_clearance:
            return memo[3]
        out = _rings_check(near, airframe, (x, y, z), q, levels, need_clearance, reach_xy)
        object.__setattr__(self, "_rings_memo", (key, airframe, need_clearance, out))
        return out

    # -- ray casting ----------------------------------------------------------------------------

    def cast_rays(self, origin_m, dirs_map: np.ndarray, *, max_range_m: float = math.inf) -> RayHits:
        """First hit of rays from ``origin_m`` (3,) along unit directions ``dirs_map`` (N, 3), ``map``.

        Surfaces: the street z = 0 with the openings cut out, each shaft's wall (any radius
        profile, solved exactly per cone segment), its ladder slab and its water surface.
        Shafts farther than ``max_range_m`` from the origin are skipped (their hits would be
        farther too). Computed in float32 (sub-millimetre at these ranges).
        """
        d = np.asarray(dirs_map)
        if d.ndim != 2 or d.shape[1] != 3:
            raise ValueError(f"dirs_map must have shape (N, 3), got {d.shape}")
        dT = np.ascontiguousarray(d.T, dtype=np.float32)
        return self.cast_rays_xyz(origin_m, dT[0], dT[1], dT[2], max_range_m=max_range_m)

    def cast_rays_xyz(self, origin_m, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray, *, max_range_m: float = math.inf) -> RayHits:
        """:meth:`cast_rays` with the directions given as three contiguous float32 arrays (N,)."""
        o = np.asarray(origin_m, dtype=float).reshape(-1)
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise ValueError(f"origin_m must be 3 finite numbers, got {origin_m!r}")
        ox, oy, oz = (float(v) for v in o)
        n = len(dx)
        rng_m = np.full(n, np.inf, dtype=np.float32)
        surf = np.zeros(n, dtype=np.int8)
        sidx = np.full(n, -1, dtype=np.int16)
        near = [
            i
            for i, s in enumerate(self.shafts)
            if math.hypot(ox - s.center_xy_m[0], oy - s.center_xy_m[1]) - s.max_radius_m <= max_range_m
        ]
        if oz > 0:
            down = dz < -_EPS
            with np.errstate(divide="ignore", invalid="ignore"):
                tg = (-oz) / dz
            np.copyto(tg, np.inf, where=~down)
            ground = down.copy()
            tg_fin = np.minimum(tg, 1e6)  # no inf × 0 for rays that never come down
            for i in near:
                s = self.shafts[i]
                r0 = s.opening_radius_m
                cx, cy = s.center_xy_m
                gx = (ox - cx) + tg_fin * dx
                gy = (oy - cy) + tg_fin * dy
                inside = down & (gx * gx + gy * gy < r0 * r0)
                idx = np.flatnonzero(inside)
                if len(idx) == 0:
                    continue
                ground[idx] = False
                t_s, c_s = _cast_shaft_xyz(s, (ox, oy, oz), dx[idx], dy[idx], dz[idx])
                rng_m[idx], surf[idx] = t_s, c_s
                sidx[idx] = np.where(c_s > 0, i, -1)
            np.copyto(rng_m, tg, where=ground)
            surf[ground] = Surface.GROUND
            return RayHits(rng_m, surf, sidx)
        # Below the street: inside a shaft, or buried (everything at range 0).
        for i in near:
            s = self.shafts[i]
            if math.hypot(ox - s.center_xy_m[0], oy - s.center_xy_m[1]) < s.radius_at(-oz) and oz > -s.depth_m:
                t_s, c_s = _cast_shaft_xyz(s, (ox, oy, oz), dx, dy, dz)
                sidx = np.where(c_s > 0, i, -1).astype(np.int16)
                return RayHits(t_s, c_s, sidx)
        return RayHits(np.zeros(n, dtype=np.float32), np.full(n, Surface.GROUND, dtype=np.int8), sidx)


_EPS_T = 1e-6


def _take_nearer(t_best: np.ndarray, code: np.ndarray, t_new: np.ndarray, c: int) -> None:
    """Where ``t_new`` (inf = no hit) is nearer than ``t_best``, take it with surface code ``c``."""
    better = t_new < t_best
    np.copyto(t_best, t_new, where=better)
    code[better] = c


def _segments(s: Shaft) -> tuple[tuple[float, float, float, float], ...]:
    return s._segs


def _solve_wall(s: Shaft, ox: float, oy: float, oz: float, dx, dy, dz, dxy2, odotd) -> np.ndarray:
    """Nearest wall hit t (N,) (inf = none) over the shaft's cone segments.

    Per segment the wall is |p_xy| = A + B z; squaring gives a t² + b t + c = 0 with
    a = |d_xy|² − B² dz², b = 2 (o_xy·d_xy) − 2 B e dz, c = |o_xy|² − e², e = A + B oz.
    """
    n = len(dx)
    t_wall = np.full(n, np.inf, dtype=np.float32)
    oo = ox * ox + oy * oy
    z = np.empty(n, dtype=np.float32)
    for d_top, d_bot, A, B in _segments(s):
        e = A + B * oz
        qc = oo - e * e
        if B == 0.0:
            qa = dxy2
            qb = 2.0 * odotd
        else:
            qa = dxy2 - (B * B) * (dz * dz)
            qb = 2.0 * odotd - (2.0 * B * e) * dz
        disc = qb * qb - (4.0 * qc) * qa
        bad = disc < 0
        np.maximum(disc, 0.0, out=disc)
        sq = np.sqrt(disc, out=disc)
        inv = 0.5 / qa
        # From inside a cylinder (c < 0, a > 0) only the '+' root lies ahead.
        roots = (1.0,) if (B == 0.0 and qc < 0) else (-1.0, 1.0)
        for sign in roots:
            t = (sq - qb) * inv if sign > 0 else (-sq - qb) * inv
            np.multiply(t, dz, out=z)
            z += oz
            ok = (t > _EPS_T) & (z <= -d_top + 1e-6) & (z >= -d_bot - 1e-6) & (t < t_wall)
            ok &= ~bad
            if B != 0.0:
                ok &= A + B * z >= 0
            np.copyto(t_wall, t, where=ok)
    return t_wall


def _wall_radius_at_z(s: Shaft, z: np.ndarray) -> np.ndarray:
    """Wall radius (N,) at heights z (clamped to the profile), without np.interp's overhead."""
    seg = _segments(s)
    d_top, d_bot, A, B = seg[0]
    r = (A + B * np.clip(z, -d_bot, -d_top)) if B != 0.0 else np.full(len(z), A, dtype=np.float32)
    for d_top, d_bot, A, B in seg[1:]:
        below = z < -d_top
        if B == 0.0:
            np.copyto(r, A, where=below)
        else:
            np.copyto(r, A + B * np.clip(z, -d_bot, -d_top), where=below)
    return r


def _cast_shaft_xyz(s: Shaft, o: tuple[float, float, float], dx, dy, dz) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit (t, code) of unit rays from ``o`` (map) with the inside of shaft ``s``.

    ``dx, dy, dz`` are contiguous float32 arrays (N,).
    """
    n = len(dx)
    t_best = np.full(n, np.inf, dtype=np.float32)
    code = np.zeros(n, dtype=np.int8)
    if n == 0:
        return t_best, code
    ox, oy, oz = float(o[0] - s.center_xy_m[0]), float(o[1] - s.center_xy_m[1]), float(o[2])
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        dxy2 = dx * dx + dy * dy
        odotd = ox * dx + oy * dy
        t_wall = _solve_wall(s, ox, oy, oz, dx, dy, dz, dxy2, odotd)
        _take_nearer(t_best, code, t_wall, Surface.WALL)
        # Water surface on the floor.
        zf = -float(s.depth_m) + float(s.water_depth_m)
        tf = (zf - oz) / dz
        fx, fy = ox + tf * dx, oy + tf * dy
        rf = s.radius_at(float(s.depth_m) - float(s.water_depth_m))
        ok = (tf > _EPS_T) & (fx * fx + fy * fy <= rf * rf) & (tf < t_best)
        np.copyto(t_best, tf, where=ok)
        code[ok] = Surface.FLOOR
        if s.ladder is not None:
            _cast_ladder(s, ox, oy, oz, dx, dy, dz, t_best, code)
    return t_best, code


def _cast_ladder(s: Shaft, ox, oy, oz, dx, dy, dz, t_best: np.ndarray, code: np.ndarray) -> None:
    """Update ``t_best``/``code`` with hits on the ladder slab (inner face, sides, top)."""
    L, hw = float(s.ladder.depth_m), float(s.ladder.width_m) / 2
    ux, uy = (float(v) for v in s.ladder.direction_xy)
    o_rho, o_tau = ox * ux + oy * uy, -ox * uy + oy * ux
    # Only rays whose horizontal path (origin → current hit) reaches the slab's region
    # ρ ≥ r_min − L, |τ| ≤ w/2 can hit it (a necessary condition); the others skip the work.
    t_end = np.minimum(t_best, 50.0)
    d_rho_all = dx * ux + dy * uy
    d_tau_all = dy * ux - dx * uy
    rho_end = o_rho + t_end * d_rho_all
    tau_end = o_tau + t_end * d_tau_all
    r_in = s.min_radius_m - L
    if o_rho >= r_in - 1e-6:
        cand = np.ones(len(dx), dtype=bool)
    else:
        cand = rho_end >= r_in - 1e-6
    if o_tau > hw:
        cand &= tau_end <= hw
    elif o_tau < -hw:
        cand &= tau_end >= -hw
    idx = np.flatnonzero(cand)
    if len(idx) == 0:
        return
    d_rho, d_tau, dzc = d_rho_all[idx], d_tau_all[idx], dz[idx]
    t_lad = np.full(len(idx), np.inf, dtype=np.float32)
    for d_top, d_bot, A, B in _segments(s):
        # Inner face ρ = A + B z − L.
        t_in = (A + B * oz - L - o_rho) / (d_rho - B * dzc)
        z = oz + t_in * dzc
        tau = o_tau + t_in * d_tau
        ok = (t_in > _EPS_T) & (z <= -d_top + 1e-6) & (z >= -d_bot - 1e-6) & (np.abs(tau) <= hw) & (t_in < t_lad)
        np.copyto(t_lad, t_in, where=ok)
    for side in (-hw, hw):
        ts = (side - o_tau) / d_tau
        z = oz + ts * dzc
        rho = o_rho + ts * d_rho
        rw = _wall_radius_at_z(s, z)
        ok = (ts > _EPS_T) & (z <= 0) & (z >= -s.depth_m) & (rho >= rw - L) & (rho * rho + side * side <= rw * rw) & (ts < t_lad)
        np.copyto(t_lad, ts, where=ok)
    if oz > 0:
        # Top face at the street, seen from above through the opening.
        tt = -oz / dzc
        rho, tau = o_rho + tt * d_rho, o_tau + tt * d_tau
        ok = (tt > _EPS_T) & (rho >= s.opening_radius_m - L) & (np.abs(tau) <= hw) & (tt < t_lad)
        np.copyto(t_lad, tt, where=ok)
    sub_t = t_best[idx]
    sub_c = code[idx]
    _take_nearer(sub_t, sub_c, t_lad, Surface.LADDER)
    t_best[idx] = sub_t
    code[idx] = sub_c
