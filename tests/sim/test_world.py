"""World geometry: contacts of the drone's body, shaft queries and ray casting."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sewerdrone.errors import SettingsError
from sim.scenario import default_scenario
from sewerdrone.airframe import AIRFRAME
from sim.world import Distractor, Ladder, Shaft, Surface, World

HW, HH = AIRFRAME.half_width_m, AIRFRAME.half_height_m


def _dense_body(position, wxyz=(1.0, 0.0, 0.0, 0.0), levels=41):
    """Brute force: the airframe's body sampled densely (footprint × many heights) in map (M, 3)."""
    return AIRFRAME.body_rings_map(position, wxyz, levels=levels).reshape(-1, 3)


def _wall_touch_offset(radius_m, direction_xy, wxyz=(1.0, 0.0, 0.0, 0.0)):
    """Brute force: the offset along ``direction_xy`` at which the body first reaches a wall of ``radius_m``."""
    d = np.asarray(direction_xy, float) / np.linalg.norm(direction_xy)
    lo, hi = 0.0, radius_m
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        pts = _dense_body((mid * d[0], mid * d[1], -2.0), wxyz)
        if np.max(np.hypot(pts[:, 0], pts[:, 1])) >= radius_m:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


@pytest.fixture(scope="module")
def world() -> World:
    return default_scenario()


@pytest.fixture(scope="module")
def main(world: World) -> Shaft:
    return next(s for s in world.shafts if s.name == "main")


@pytest.fixture(scope="module")
def varying(world: World) -> Shaft:
    return next(s for s in world.shafts if s.name == "varying")


# -- contacts ------------------------------------------------------------------------------------


def test_on_the_axis_inside_the_shaft_is_clear(world, main):
    cx, cy = main.center_xy_m
    for z in (-0.5, -2.0, -5.0):
        assert world.contacts((cx, cy, z)) == ()


def test_near_the_wall_touches_the_wall(world, main):
    cx, cy = main.center_xy_m
    # The ladder is at +y (bearing 90°); move towards +x, away from it. The props' discs reach the
    # wall first (farther than half the width: the footprint is not a disc).
    dx = _wall_touch_offset(0.30, (1.0, 0.0))
    assert 0.30 - AIRFRAME.radius_m < dx < 0.30 - HW
    assert world.contacts((cx + dx + 0.002, cy, -2.0)) == ("wall:main",)
    assert world.contacts((cx + dx - 0.002, cy, -2.0)) == ()
    dy = _wall_touch_offset(0.30, (0.0, -1.0))
    assert world.contacts((cx, cy - dy - 0.002, -3.0)) == ("wall:main",)
    assert world.contacts((cx, cy - dy + 0.002, -3.0)) == ()


def test_towards_the_ladder_touches_the_ladder(world, main):
    cx, cy = main.center_xy_m
    # Ladder inner face at 0.30 - 0.10 = 0.20 m from the axis along +y, 0.14 m wide: the body reaches
    # it with the part of its footprint within |x| ≤ 0.07 (brute force over the polygon's edges).
    fp = AIRFRAME.footprint_xy_m
    q = np.roll(fp, -1, axis=0)
    t = np.linspace(0.0, 1.0, 200)[:, None, None]
    pts = (fp[None] + t * (q - fp)[None]).reshape(-1, 2)
    reach = float(pts[np.abs(pts[:, 0]) <= 0.07, 1].max())
    assert reach < HW
    assert world.contacts((cx, cy + 0.20 - reach + 0.002, -2.0)) == ("ladder:main",)
    assert world.contacts((cx, cy + 0.20 - reach - 0.002, -2.0)) == ()
    # Turned by 45°, a propeller points at the ladder: the same clear offset touches it.
    yaw45 = (math.cos(math.pi / 8), 0.0, 0.0, math.sin(math.pi / 8))
    assert "ladder:main" in world.contacts((cx, cy + 0.20 - reach - 0.002, -2.0), yaw45)


def test_attitude_matters(world, main):
    """Yaw turns a propeller towards the wall; roll lifts one side and lowers the other."""
    cx, cy = main.center_xy_m
    yaw45 = (math.cos(math.pi / 8), 0.0, 0.0, math.sin(math.pi / 8))
    d0 = _wall_touch_offset(0.30, (1.0, 0.0))
    d45 = _wall_touch_offset(0.30, (1.0, 0.0), yaw45)
    assert d45 < d0 - 0.01  # at 45° a propeller tip points at the wall: it touches sooner
    between = 0.5 * (d0 + d45)
    assert world.contacts((cx + between, cy, -2.0)) == ()
    assert world.contacts((cx + between, cy, -2.0), yaw45) == ("wall:main",)
    roll = (math.cos(0.15), math.sin(0.15), 0.0, 0.0)  # 17° about x: the body's edges swing in y
    dr = _wall_touch_offset(0.30, (0.0, -1.0), roll)
    dl = _wall_touch_offset(0.30, (0.0, -1.0))
    assert dr < dl - 0.005
    assert world.contacts((cx, cy - 0.5 * (dr + dl), -3.0)) == ()
    assert world.contacts((cx, cy - 0.5 * (dr + dl), -3.0), roll) == ("wall:main",)


def test_contacts_and_clearance_match_brute_force(world):
    """Random poses in a shaft with a ladder: the wall and ladder verdicts and the side clearance
    against a dense sampling of the body (41 heights × the footprint), away from the ±2 mm band."""
    s = Shaft("bf", (0.0, 0.0), 6.0, ((0.0, 0.35), (1.0, 0.35), (1.5, 0.45)), ladder=Ladder(bearing_rad=0.8))
    w = World((s,))
    rng = np.random.default_rng(5)
    u = s.ladder.direction_xy
    checked = 0
    for _ in range(150):
        pos = np.array([*rng.uniform(-0.15, 0.15, 2), rng.uniform(-4.0, -0.4)])
        axis = rng.normal(size=3)
        ang = rng.uniform(0.0, 0.35)
        q = (math.cos(ang / 2), *(np.sin(ang / 2) * axis / np.linalg.norm(axis)))
        pts = _dense_body(pos, q)
        r = np.hypot(pts[:, 0], pts[:, 1])
        R = np.interp(np.clip(-pts[:, 2], 0.0, s.depth_m), s._depths, s._radii)
        gap_wall = float(np.min(R - r))
        rho, tau = pts[:, 0] * u[0] + pts[:, 1] * u[1], -pts[:, 0] * u[1] + pts[:, 1] * u[0]
        d_lo, d_hi = -pts[:, 2].max(), -pts[:, 2].min()
        rho_in = s.min_radius_between(d_lo, d_hi) - s.ladder.depth_m
        in_lad = (rho >= rho_in) & (np.abs(tau) <= s.ladder.width_m / 2)
        gap_lad = -1.0 if in_lad.any() else float(np.min(np.hypot(np.maximum(rho_in - rho, 0), np.maximum(np.abs(tau) - s.ladder.width_m / 2, 0))))
        names = w.contacts(pos, q)
        if abs(gap_wall) > 0.002:
            assert (f"wall:{s.name}" in names) == (gap_wall < 0), (pos, q, gap_wall, names)
        if abs(gap_lad) > 0.002 or in_lad.any():
            assert (f"ladder:{s.name}" in names) == (gap_lad < 0), (pos, q, gap_lad, names)
        clear = w.body_clearance_m(pos, q)
        if gap_wall > 0 and gap_lad > 0:
            assert clear == pytest.approx(min(gap_wall, gap_lad), abs=0.002)
            checked += 1
        else:
            assert clear <= 0.002
    assert checked > 30


def test_safe_zone_of_a_shaft_with_a_ladder():
    s = Shaft("sz", (1.0, 2.0), 6.0, ((0.0, 0.3),), ladder=Ladder(bearing_rad=0.0, depth_m=0.1))
    zone = s.safe_zone()
    assert zone.center_xy_m[0] == pytest.approx(1.0 - 0.05, abs=0.004) and zone.center_xy_m[1] == pytest.approx(2.0, abs=0.01)
    assert zone.radius_m == pytest.approx(0.25, abs=0.004)
    assert Shaft("n", (0.0, 0.0), 6.0, ((0.0, 0.35),)).safe_zone().radius_m == pytest.approx(0.35, abs=0.004)
    with pytest.raises(ValueError, match="depth_m"):
        s.safe_zone(7.0)


def test_floor_contact_at_the_bottom(world, main):
    cx, cy = main.center_xy_m
    assert world.contacts((cx, cy, -main.depth_m + HH - 0.001)) == ("floor:main",)
    assert world.contacts((cx, cy, -main.depth_m + HH + 0.01)) == ()


def test_ground_contact_on_the_street(world):
    assert world.contacts((0.0, 0.0, HH - 0.001)) == ("ground",)
    assert world.contacts((0.0, 0.0, HH + 0.001)) == ()
    assert world.contacts((0.0, 0.0, 2.0)) == ()
    assert world.contacts((1.0, 1.0, -1.0)) == ("ground",)  # buried


def test_over_the_opening_and_straddling_its_edge(world, main):
    cx, cy = main.center_xy_m
    assert world.contacts((cx, cy, 0.05)) == ()  # fits through the 600 mm opening
    assert "ground" in world.contacts((cx + 0.28, cy, 0.05))  # straddles the rim
    # beside the opening, resting on the street
    assert world.contacts((cx + 0.30 + AIRFRAME.radius_m + 0.01, cy, HH - 0.001)) == ("ground",)


def test_varying_shaft_wider_part_is_clear_where_the_neck_is_not(world, varying):
    cx, cy = varying.center_xy_m
    x = cx + 0.30  # beyond the 0.30 m neck, within the 0.50 m body below 1.2 m
    assert world.contacts((x, cy, -2.0)) == ()
    assert world.contacts((x, cy, -0.2)) == ("wall:varying",)


def test_a_repeated_pose_gets_the_answer_a_fresh_world_gives(world, main):
    """The last ring test is remembered: repeating a pose (a resting drone), alternating poses, or asking
    for the clearance after the contacts of the same pose answers as a world that has seen nothing."""
    import copy
    import dataclasses

    cx, cy = main.center_xy_m
    tilt = (math.cos(0.1), math.sin(0.1), 0.0, 0.0)
    poses = [((0.0, 0.0, HH - 0.001), (1.0, 0.0, 0.0, 0.0)), ((cx + 0.2, cy, -1.0), tilt), ((0.0, 0.0, HH - 0.001), tilt)]
    for p, q in poses + poses[::-1] + [poses[0]] * 3:
        fresh = copy.deepcopy(world)
        fresh.__dict__.pop("_rings_memo", None)
        assert world.contacts(p, q) == fresh.contacts(p, q)
        assert world.body_clearance_m(p, q) == fresh.body_clearance_m(p, q)
        assert world.contacts(p, q) == fresh.contacts(p, q)
    # another airframe at the same pose is tested anew
    big = dataclasses.replace(AIRFRAME, width_m=AIRFRAME.width_m * 1.5)
    p = (cx + 0.30 - AIRFRAME.radius_m - 0.02, cy, -1.0)
    assert world.contacts(p) == () and world.contacts(p, airframe=big) == ("wall:main",) and world.contacts(p) == ()
    # the remembered test is no part of the scene: worlds compare by their fields
    assert world == copy.deepcopy(world) and "_rings_memo" not in {f.name for f in dataclasses.fields(world)}


def test_contacts_rejects_bad_position(world):
    with pytest.raises(ValueError, match="position_m"):
        world.contacts((0.0, math.nan, 1.0))
    with pytest.raises(ValueError, match="orientation_wxyz"):
        world.contacts((0.0, 0.0, 1.0), (1.0, 1.0, 0.0, 0.0))


# -- queries -------------------------------------------------------------------------------------


def test_shaft_at_and_floor_z(world, main, varying):
    assert world.shaft_at(*main.center_xy_m) is main
    assert world.shaft_at(main.center_xy_m[0] + 0.31, main.center_xy_m[1]) is None
    assert world.floor_z_at(*main.center_xy_m) == -6.0
    assert world.floor_z_at(0.0, 0.0) == 0.0
    x = varying.center_xy_m[0] + 0.4
    assert world.floor_z_at(x, varying.center_xy_m[1]) == 0.0
    assert world.floor_z_at(x, varying.center_xy_m[1], z_m=-2.0) == -4.5


def test_radius_profile(varying):
    assert varying.radius_at(0.0) == pytest.approx(0.30)
    assert varying.radius_at(0.8) == pytest.approx(0.40)
    assert varying.radius_at(3.0) == pytest.approx(0.50)
    assert varying.radius_at(99.0) == pytest.approx(0.50)
    assert varying.min_radius_between(0.2, 2.0) == pytest.approx(0.30)
    assert varying.min_radius_between(1.0, 2.0) == pytest.approx(0.45)


# -- ray casting ---------------------------------------------------------------------------------


def test_vertical_ray_hits_the_water(world, main):
    cx, cy = main.center_xy_m
    hits = world.cast_rays((cx, cy, 2.0), np.array([[0.0, 0.0, -1.0]]))
    assert hits.surface[0] == Surface.FLOOR
    assert hits.range_m[0] == pytest.approx(2.0 + 6.0 - 0.05, abs=1e-4)
    assert hits.shaft_index[0] == world.shafts.index(main)


def test_horizontal_rays_hit_wall_and_ladder(world, main):
    cx, cy = main.center_xy_m
    dirs = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    hits = world.cast_rays((cx, cy, -2.0), dirs)
    assert list(hits.surface) == [Surface.WALL, Surface.WALL, Surface.LADDER]
    np.testing.assert_allclose(hits.range_m, [0.30, 0.30, 0.20], atol=1e-5)


def test_ground_and_sky(world):
    hits = world.cast_rays((0.0, 0.0, 2.0), np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]))
    assert list(hits.surface) == [Surface.GROUND, Surface.NONE, Surface.NONE]
    assert hits.range_m[0] == pytest.approx(2.0)
    assert np.isinf(hits.range_m[1:]).all()


@pytest.mark.parametrize("origin_z", [-0.3, -1.0, -3.0, 0.8])
def test_random_rays_land_on_the_varying_wall(world, varying, origin_z):
    """Forward check: every wall hit lies at radius_at(depth) from the axis, every floor hit
    on the water surface within the wall, every ladder hit inside the slab."""
    rng = np.random.default_rng(3)
    d = rng.normal(size=(4000, 3))
    d[:, 2] = -np.abs(d[:, 2])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    cx, cy = varying.center_xy_m
    o = np.array([cx + 0.05, cy - 0.03, origin_z])
    hits = world.cast_rays(o, d)
    p = o + hits.range_m[:, None].astype(float) * d
    r = np.hypot(p[:, 0] - cx, p[:, 1] - cy)
    mine = hits.shaft_index == world.shafts.index(varying)
    wall = (hits.surface == Surface.WALL) & mine
    assert wall.sum() > 100
    expected = np.array([varying.radius_at(-z) for z in p[wall, 2]])
    np.testing.assert_allclose(r[wall], expected, atol=2e-4)
    floor = (hits.surface == Surface.FLOOR) & mine
    assert floor.any()
    np.testing.assert_allclose(p[floor, 2], -varying.depth_m + varying.water_depth_m, atol=1e-4)
    lad = (hits.surface == Surface.LADDER) & mine
    assert lad.any()
    u = varying.ladder.direction_xy
    rho = (p[lad, 0] - cx) * u[0] + (p[lad, 1] - cy) * u[1]
    tau = -(p[lad, 0] - cx) * u[1] + (p[lad, 1] - cy) * u[0]
    assert np.all(np.abs(tau) <= varying.ladder.width_m / 2 + 1e-4)
    r_lad = np.array([varying.radius_at(max(-z, 0.0)) for z in p[lad, 2]])
    assert np.all(rho >= r_lad - varying.ladder.depth_m - 1e-4)
    if origin_z > 0:
        # From above, rays outside the opening stop on the street.
        assert (hits.surface == Surface.GROUND).any()


# -- validation ----------------------------------------------------------------------------------


def test_shaft_validation_names_the_field():
    with pytest.raises(SettingsError) as e:
        Shaft("s", (0.0, 0.0), 3.0, ((0.0, 0.25),))
    assert e.value.field == "radius_profile[0].radius_m"
    with pytest.raises(SettingsError) as e:
        Shaft("s", (0.0, 0.0), -1.0, ((0.0, 0.3),))
    assert e.value.field == "depth_m"
    with pytest.raises(SettingsError) as e:
        Ladder(bearing_rad=0.0, width_m=2.0)
    assert e.value.field == "width_m"
    with pytest.raises(SettingsError) as e:
        Distractor("pothole", (0.0, 0.0), 0.5)
    assert e.value.field == "kind"


def test_world_rejects_overlaps():
    a = Shaft("a", (3.0, 0.0), 3.0, ((0.0, 0.3),))
    b = Shaft("b", (3.5, 0.0), 3.0, ((0.0, 0.3),))
    with pytest.raises(SettingsError, match="0.2 m"):
        World(shafts=(a, b))
    with pytest.raises(SettingsError, match="overlaps"):
        World(shafts=(a,), distractors=(Distractor("closed_cover", (3.2, 0.0), 0.6),))
    # A shadow may fall over a shaft.
    World(shafts=(a,), distractors=(Distractor("shadow", (3.2, 0.0), 1.0),))
    with pytest.raises(SettingsError, match="duplicate"):
        World(shafts=(a, Shaft("a", (8.0, 0.0), 3.0, ((0.0, 0.3),))))
