"""Flat markings on the street (discs with an optional frame ring, rectangles): their checks, the
scenario file's [[markings]], how the texture paints them and how the tracking camera sees them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sewerdrone.errors import SettingsError
from sim.scenario import parse_scenario
from sim.textures import build_ground_texture
from sim.world import DiscMarking, GroundStyle, RectMarking, Shaft, World

FLAT = GroundStyle(asphalt_gray=160.0, asphalt_contrast=0.0, curbs_y_m=(), lane_lines_y_m=(), grass_patches=0, margin_m=2.0)


def _painted(marking, ground: GroundStyle = FLAT):
    tex = build_ground_texture(World(shafts=(), markings=(marking,), ground=ground))
    return tex, ground.asphalt_gray - tex.gray.astype(float)


@pytest.mark.parametrize("center", [(0.0, 0.0), (0.3137, -0.2271)])
def test_disc_covers_its_exact_area_and_is_centred(center):
    disc = DiscMarking(center, 0.7, 40.0)
    tex, dark = _painted(disc)
    res = tex.resolution_m
    share = dark / (160.0 - 40.0)  # 0 outside, 1 inside, the covered share at the edge
    assert share.sum() * res * res == pytest.approx(math.pi * 0.35**2, rel=2e-3)
    rows, cols = np.indices(share.shape)
    cx = tex.x_min_m + (share * cols).sum() / share.sum() * res
    cy = tex.y_max_m - (share * rows).sum() / share.sum() * res
    assert math.hypot(cx - center[0], cy - center[1]) < 0.05 * res  # sub-millimetre
    assert tex.sample(np.array([center[0]]), np.array([center[1]]))[0] == 40
    # only texels the edge crosses are partial: the ramp is at most one texel wide on each side
    partial = (share > 0.02) & (share < 0.98)
    r = np.hypot(tex.x_min_m + cols * res - center[0], tex.y_max_m - rows * res - center[1])
    assert np.all(np.abs(r[partial] - 0.35) < res)


def test_frame_ring_around_the_disc():
    disc = DiscMarking((0.0, 0.0), 0.6, 50.0, ring_m=0.08, ring_gray=200.0)
    tex, _ = _painted(disc)
    got = tex.sample(np.array([0.0, 0.34, 0.0, 0.5]), np.array([0.0, 0.0, -0.34, 0.0]))
    assert got.tolist() == [50, 200, 200, 160]


def test_rectangle_covers_its_area_along_its_heading():
    rect = RectMarking((0.41, -0.17), (0.5, 0.3), 70.0, yaw_rad=0.6)
    tex, dark = _painted(rect)
    share = dark / (160.0 - 70.0)
    assert share.sum() * tex.resolution_m**2 == pytest.approx(0.15, rel=3e-3)
    along = np.array([math.cos(0.6), math.sin(0.6)])
    x, y = np.array([0.41]) + 0.23 * along[0], np.array([-0.17]) + 0.23 * along[1]
    assert tex.sample(x, y)[0] == 70  # inside along its length ...
    x, y = np.array([0.41]) - 0.17 * along[1], np.array([-0.17]) + 0.17 * along[0]
    assert tex.sample(x, y)[0] == 160  # ... and outside across it


def test_markings_are_checked():
    with pytest.raises(SettingsError, match="gray"):
        DiscMarking((0.0, 0.0), 0.7, 300.0)
    with pytest.raises(SettingsError, match="diameter_m"):
        DiscMarking((0.0, 0.0), 0.0, 60.0)
    with pytest.raises(SettingsError, match="size_m"):
        RectMarking((0.0, 0.0), (0.5,), 60.0)
    with pytest.raises(SettingsError, match="center_xy_m"):
        RectMarking((0.0, 500.0), (0.5, 0.3), 60.0)
    with pytest.raises(SettingsError, match="markings\\[0\\]"):
        World(shafts=(), markings=("disc",))
    shaft = Shaft("a", (2.0, 0.0), 3.0, ((0.0, 0.3),))
    with pytest.raises(SettingsError, match="overlaps the opening of shaft 'a'") as err:
        World(shafts=(shaft,), markings=(DiscMarking((1.4, 0.0), 0.5, 60.0),))
    assert err.value.field == "markings[0].center_xy_m"
    World(shafts=(shaft,), markings=(DiscMarking((1.0, 0.0), 0.5, 60.0),))  # clear of the rim


def test_scenario_markings_and_their_errors():
    world = parse_scenario({"markings": [
        {"shape": "disc", "center_xy_m": [1.0, 2.0], "diameter_m": 0.7, "gray": 60, "ring_m": 0.05},
        {"shape": "rect", "center_xy_m": [2.0, 2.5], "size_m": [0.5, 0.3], "gray": 90, "yaw_deg": 30},
    ]})
    disc, rect = world.markings
    assert disc == DiscMarking((1.0, 2.0), 0.7, 60.0, ring_m=0.05)
    assert rect.yaw_rad == pytest.approx(math.radians(30)) and rect.size_m == (0.5, 0.3)
    for bad, field in (
        ({"shape": "star"}, "markings[0].shape"),
        ({"shape": "disc", "center_xy_m": [1, 2], "gray": 60}, "markings[0].diameter_m"),
        ({"shape": "disc", "center_xy_m": [1, 2], "diameter_m": 0.7, "gray": 60, "size_m": [1, 1]}, "markings[0].size_m"),
        ({"shape": "rect", "center_xy_m": [1, 2], "size_m": [0.5, 0.3], "gray": 60, "yaw_deg": 1, "yaw_rad": 1}, "markings[0].yaw_deg"),
        ({"shape": "rect", "center_xy_m": [1, 2], "size_m": [0.5, 0.3], "gray": -1}, "markings[0].gray"),
    ):
        with pytest.raises(SettingsError) as err:
            parse_scenario({"markings": [bad]}, "street.toml")
        assert err.value.field == field and "street.toml" in str(err.value)


def test_the_tracking_camera_sees_a_disc_where_its_model_projects_it():
    """The rendered disc's dark pixels in the raw fisheye image sit around the projection of its centre,
    and the frame outside it shows the street's grey."""
    from sewerdrone.cameras import tracking_camera_info
    from sewerdrone.geometry import T_map_base, invert_transform, project_points, transform_points
    from sim.cameras import TrackingRenderer

    ci = tracking_camera_info()
    world = World(shafts=(), markings=(DiscMarking((2.5, 0.4), 0.7, 40.0),), ground=FLAT)
    T = T_map_base((0.0, 0.0, 2.0), (1.0, 0.0, 0.0, 0.0)) @ ci.T_base_optical_matrix()
    img = TrackingRenderer(world, ci, noise=False).render(T).astype(float)
    uv, ok = project_points(transform_points(invert_transform(T), np.array([[2.5, 0.4, 0.0]])), ci.K_matrix(), ci.D_array())
    assert ok[0]
    dark = np.clip((160.0 - img) / 120.0, 0.0, 1.0)
    rows, cols = np.indices(img.shape)
    cu, cv = (dark * cols).sum() / dark.sum(), (dark * rows).sum() / dark.sum()
    # the centroid of the imaged disc lies within a pixel or two of the centre's image (perspective
    # moves it towards the near side), and the street around is untouched
    assert math.hypot(cu - uv[0, 0], cv - uv[0, 1]) < 3.0
    assert img[int(round(uv[0, 1])), int(round(uv[0, 0]))] == pytest.approx(40.0, abs=1.0)
    assert img[470, 20] == pytest.approx(160.0, abs=1.0)
