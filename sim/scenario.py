"""Scenes for the simulator: scenario files (TOML), a seeded random generator and the demo's scene.

A scenario file::

    seed = 0                       # texture and noise seed

    [ground]                       # optional, see sim.world.GroundStyle
    asphalt_gray = 105
    curbs_y_m = [-4.0, 4.0]

    [[shafts]]
    name = "main"
    center_xy_m = [4.0, 0.0]
    depth_m = 6.0
    diameter_m = 0.6               # a cylinder; or radius_profile = [[0.0, 0.3], [0.4, 0.3], [1.0, 0.5]]
    rim_width_m = 0.08             # optional
    water_depth_m = 0.05           # optional
    [shafts.ladder]                # optional
    bearing_deg = 90               # or bearing_rad
    width_m = 0.14
    depth_m = 0.10

    [[distractors]]
    kind = "closed_cover"          # closed_cover | drain_grate | planter | shadow
    center_xy_m = [2.5, -1.5]
    diameter_m = 0.7

    [[markings]]                   # flat paint on the street, texture only
    shape = "disc"                 # disc: diameter_m, gray, optional ring_m and ring_gray
    center_xy_m = [1.0, 2.0]
    diameter_m = 0.7
    gray = 60
    [[markings]]
    shape = "rect"                 # rect: size_m = [along, across], gray, optional yaw_deg (or yaw_rad)
    center_xy_m = [2.0, 2.5]
    size_m = [0.5, 0.3]
    gray = 90

A wrong value raises :class:`~sewerdrone.errors.SettingsError` whose ``field`` is the dotted path
(``"shafts[1].depth_m"``) and whose text gives the allowed range.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from sewerdrone.errors import SettingsError
from sewerdrone.settings import check_range, load_toml
from sim.world import DISTRACTOR_DIAMETERS_M, DiscMarking, Distractor, GroundStyle, Ladder, RectMarking, Shaft, World

__all__ = ["SCENARIO_DIR", "default_scenario", "load_scenario", "parse_scenario", "random_scenario"]

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"

_TOP_KEYS = {"seed", "ground", "shafts", "distractors", "markings", "description"}
_SHAFT_KEYS = {"name", "center_xy_m", "depth_m", "diameter_m", "radius_profile", "ladder", "rim_width_m", "water_depth_m"}
_LADDER_KEYS = {"bearing_rad", "bearing_deg", "width_m", "depth_m"}
_DISTRACTOR_KEYS = {"kind", "center_xy_m", "diameter_m"}
_MARKING_KEYS = {"disc": {"shape", "center_xy_m", "diameter_m", "gray", "ring_m", "ring_gray"},
                 "rect": {"shape", "center_xy_m", "size_m", "gray", "yaw_deg", "yaw_rad"}}
_GROUND_KEYS = {
    "asphalt_gray",
    "asphalt_contrast",
    "curbs_y_m",
    "sidewalk_width_m",
    "lane_lines_y_m",
    "grass_patches",
    "resolution_m",
    "margin_m",
}


def _prefixed(prefix: str, exc: SettingsError) -> SettingsError:
    text = str(exc)
    head = f"{exc.field}: "
    message = text[len(head):] if text.startswith(head) else text
    return SettingsError(f"{prefix}.{exc.field}" if prefix else exc.field, message)


def _table(value: Any, name: str, allowed: set[str]) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise SettingsError(name, f"must be a table, got {type(value).__name__}")
    unknown = sorted(set(value) - allowed)
    if unknown:
        raise SettingsError(f"{name}.{unknown[0]}" if name else unknown[0], f"unknown key; allowed: {', '.join(sorted(allowed))}")
    return value


def _array_of_tables(value: Any, name: str) -> list[dict[str, Any]]:
    if value is None:
        return []
    if not isinstance(value, list):
        raise SettingsError(name, f"must be an array of tables ([[{name}]]), got {type(value).__name__}")
    return value


def _tuplify(v: Any) -> Any:
    return tuple(_tuplify(x) for x in v) if isinstance(v, list) else v


def _parse_ladder(raw: Any, where: str) -> Ladder | None:
    if raw is None:
        return None
    tab = _table(raw, where, _LADDER_KEYS)
    if "bearing_rad" in tab and "bearing_deg" in tab:
        raise SettingsError(f"{where}.bearing_deg", "give either bearing_rad or bearing_deg, not both")
    if "bearing_deg" in tab:
        bearing = math.radians(check_range(f"{where}.bearing_deg", tab["bearing_deg"], -360.0, 360.0))
    elif "bearing_rad" in tab:
        bearing = tab["bearing_rad"]
    else:
        raise SettingsError(f"{where}.bearing_deg", "missing: the ladder's direction from the axis (bearing_deg or bearing_rad)")
    kwargs = {k: tab[k] for k in ("width_m", "depth_m") if k in tab}
    try:
        return Ladder(bearing_rad=bearing, **kwargs)
    except SettingsError as exc:
        raise _prefixed(where, exc) from None


def _parse_shaft(raw: Any, where: str) -> Shaft:
    tab = _table(raw, where, _SHAFT_KEYS)
    for required in ("name", "center_xy_m", "depth_m"):
        if required not in tab:
            raise SettingsError(f"{where}.{required}", "missing (required)")
    if ("diameter_m" in tab) == ("radius_profile" in tab):
        raise SettingsError(f"{where}.diameter_m", "give exactly one of diameter_m or radius_profile")
    if "diameter_m" in tab:
        diameter = check_range(f"{where}.diameter_m", tab["diameter_m"], 0.60, 4.0)
        profile: Any = ((0.0, diameter / 2),)
    else:
        profile = _tuplify(tab["radius_profile"])
    ladder = _parse_ladder(tab.get("ladder"), f"{where}.ladder")
    kwargs = {k: tab[k] for k in ("rim_width_m", "water_depth_m") if k in tab}
    try:
        return Shaft(
            name=tab["name"],
            center_xy_m=_tuplify(tab["center_xy_m"]),
            depth_m=tab["depth_m"],
            radius_profile=profile,
            ladder=ladder,
            **kwargs,
        )
    except SettingsError as exc:
        raise _prefixed(where, exc) from None


def _parse_distractor(raw: Any, where: str) -> Distractor:
    tab = _table(raw, where, _DISTRACTOR_KEYS)
    for required in ("kind", "center_xy_m", "diameter_m"):
        if required not in tab:
            raise SettingsError(f"{where}.{required}", "missing (required)")
    try:
        return Distractor(kind=tab["kind"], center_xy_m=_tuplify(tab["center_xy_m"]), diameter_m=tab["diameter_m"])
    except SettingsError as exc:
        raise _prefixed(where, exc) from None


def _parse_marking(raw: Any, where: str) -> DiscMarking | RectMarking:
    if not isinstance(raw, dict):
        raise SettingsError(where, f"must be a table, got {type(raw).__name__}")
    shape = raw.get("shape")
    if shape not in _MARKING_KEYS:
        raise SettingsError(f"{where}.shape", f"must be one of {', '.join(_MARKING_KEYS)}, got {shape!r}")
    tab = _table(raw, where, _MARKING_KEYS[shape])
    for required in ("center_xy_m", "diameter_m" if shape == "disc" else "size_m", "gray"):
        if required not in tab:
            raise SettingsError(f"{where}.{required}", "missing (required)")
    kwargs = {k: _tuplify(v) for k, v in tab.items() if k not in ("shape", "yaw_deg")}
    if "yaw_deg" in tab:
        if "yaw_rad" in tab:
            raise SettingsError(f"{where}.yaw_deg", "give either yaw_rad or yaw_deg, not both")
        kwargs["yaw_rad"] = math.radians(check_range(f"{where}.yaw_deg", tab["yaw_deg"], -360.0, 360.0))
    try:
        return DiscMarking(**kwargs) if shape == "disc" else RectMarking(**kwargs)
    except SettingsError as exc:
        raise _prefixed(where, exc) from None


def parse_scenario(mapping: dict, source: str = "<mapping>") -> World:
    """Build a :class:`~sim.world.World` from a scenario mapping (a parsed TOML document).

    Raises
    ------
    SettingsError
        On an unknown key, a missing or wrongly typed value or one out of range; ``field`` is
        the dotted path in the file, the message names ``source`` and the allowed range.
    """
    try:
        top = _table(mapping, "", _TOP_KEYS)
        seed = top.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
            raise SettingsError("seed", f"must be an integer within [0, 2**63), got {seed!r}")
        ground = GroundStyle()
        if "ground" in top:
            g = _table(top["ground"], "ground", _GROUND_KEYS)
            try:
                ground = GroundStyle(**{k: _tuplify(v) for k, v in g.items()})
            except SettingsError as exc:
                raise _prefixed("ground", exc) from None
        shafts = tuple(_parse_shaft(s, f"shafts[{i}]") for i, s in enumerate(_array_of_tables(top.get("shafts"), "shafts")))
        distractors = tuple(
            _parse_distractor(d, f"distractors[{i}]") for i, d in enumerate(_array_of_tables(top.get("distractors"), "distractors"))
        )
        markings = tuple(_parse_marking(m, f"markings[{i}]") for i, m in enumerate(_array_of_tables(top.get("markings"), "markings")))
        return World(shafts=shafts, distractors=distractors, seed=seed, ground=ground, markings=markings)
    except SettingsError as exc:
        text = str(exc)
        head = f"{exc.field}: "
        message = text[len(head):] if text.startswith(head) else text
        raise SettingsError(exc.field, f"{message} (in {source})") from None


def load_scenario(path: str | Path) -> World:
    """Read a scenario TOML file; a bad value raises SettingsError naming the field and its range."""
    return parse_scenario(load_toml(path), source=str(path))


def default_scenario() -> World:
    """The demo's scene (``sim/scenarios/default.toml``): a 600 mm, 6 m deep shaft with a 140 mm
    ladder 4 m ahead of take-off (+x), a varying-diameter shaft 4.5 m deep, and distractors."""
    return load_scenario(SCENARIO_DIR / "default.toml")


def random_scenario(seed: int, *, n_shafts: int = 2, n_distractors: int = 4) -> World:
    """A random scene, the same for the same arguments.

    Shafts (600–800 mm openings, constant or varying diameter, 3–7 m deep, a ladder on most) are
    placed 2.5–9 m ahead of take-off within ±3.5 m sideways; distractors of every kind around
    them, none overlapping a shaft's opening.
    """
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if not 0 <= n_shafts <= 6:
        raise ValueError(f"n_shafts must be within [0, 6], got {n_shafts}")
    if not 0 <= n_distractors <= 20:
        raise ValueError(f"n_distractors must be within [0, 20], got {n_distractors}")
    rng = np.random.default_rng(seed)
    shafts: list[Shaft] = []
    placed: list[tuple[float, float, float]] = []  # (x, y, keep-out radius)

    def free(x: float, y: float, r: float) -> bool:
        if math.hypot(x, y) < r + 0.6:  # keep the take-off spot clear
            return False
        return all(math.hypot(x - px, y - py) >= r + pr + 0.3 for px, py, pr in placed)

    for i in range(n_shafts):
        r0 = float(rng.uniform(0.30, 0.40))
        depth = float(rng.uniform(3.0, 7.0))
        if rng.random() < 0.5:
            profile: tuple[tuple[float, float], ...] = ((0.0, r0),)
        else:
            neck = float(rng.uniform(0.2, 0.5))
            cone = float(rng.uniform(0.5, 1.0))
            wide = float(rng.uniform(r0 + 0.1, 0.6))
            profile = ((0.0, r0), (neck, r0), (min(neck + cone, depth), wide))
        ladder = Ladder(bearing_rad=float(rng.uniform(-math.pi, math.pi))) if rng.random() < 0.8 else None
        r_keep = max(p[1] for p in profile) + 0.1
        for _ in range(200):
            x, y = float(rng.uniform(2.5, 9.0)), float(rng.uniform(-3.5, 3.5))
            if free(x, y, r_keep):
                break
        else:
            raise ValueError(f"cannot place {n_shafts} shafts without overlap")
        placed.append((x, y, r_keep))
        shafts.append(Shaft(f"shaft{i}", (x, y), depth, profile, ladder))
    kinds = ("closed_cover", "drain_grate", "planter", "shadow")
    distractors: list[Distractor] = []
    for i in range(n_distractors):
        kind = kinds[i % len(kinds)] if i < len(kinds) else kinds[int(rng.integers(len(kinds)))]
        lo, hi = DISTRACTOR_DIAMETERS_M[kind]
        typical = {"closed_cover": (0.6, 0.8), "drain_grate": (0.25, 0.35), "planter": (1.2, 1.8), "shadow": (0.5, 1.5)}[kind]
        diameter = float(np.clip(rng.uniform(*typical), lo, hi))
        for _ in range(200):
            x, y = float(rng.uniform(0.5, 10.0)), float(rng.uniform(-4.0, 4.0))
            if free(x, y, diameter / 2 + 0.1):
                break
        else:
            continue  # a crowded scene: leave this one out
        placed.append((x, y, diameter / 2 + 0.1))
        distractors.append(Distractor(kind, (x, y), diameter))
    side = float(rng.uniform(3.8, 5.0))
    ground = GroundStyle(
        asphalt_gray=float(rng.uniform(80, 130)),
        asphalt_contrast=float(rng.uniform(8, 22)),
        curbs_y_m=(-side, side) if rng.random() < 0.7 else (side,),
        lane_lines_y_m=(float(rng.uniform(-2.0, -1.5)),) if rng.random() < 0.6 else (),
        grass_patches=int(rng.integers(0, 4)),
    )
    return World(shafts=tuple(shafts), distractors=tuple(distractors), seed=int(seed), ground=ground)
