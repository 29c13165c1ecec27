"""The shaft survey against forward models: synthesized clouds of known shafts (diameter, axis, ladder,
a dent), and frames rendered by the simulator's ToF camera in a known shaft."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.descent.survey import SurveyCloud, SurveyParams, fit_profile, frame_points


def shaft_cloud(rng, *, radius=0.35, depth=3.0, axis=(0.0, 0.0), slope=(0.0, 0.0), noise=0.003, ladder=None,
                dent=None, n=120_000, radius_at=None):
    """Points on a wall (radius_at(depth) or constant), a ladder slab ``(bearing, width, inset)`` and a
    dent ``(bearing, depth, size_m, amount_m)``, in the shaft frame; returns (xyz, vertical)."""
    d = rng.uniform(0.05, depth, n)
    th = rng.uniform(-math.pi, math.pi, n)
    r = np.full(n, radius) if radius_at is None else radius_at(d)
    if dent is not None:
        b, dd, size, amount = dent
        near = (np.abs(np.angle(np.exp(1j * (th - b)))) * radius < size) & (np.abs(d - dd) < size)
        r = r - amount * near
    keep = np.ones(n, bool)
    if ladder is not None:
        b, w, inset = ladder
        behind = np.abs(np.angle(np.exp(1j * (th - b)))) * radius < w / 2
        keep &= ~behind  # the wall behind the ladder is hidden
    r = r + rng.normal(0, noise, n)
    cx = axis[0] + slope[0] * d
    cy = axis[1] + slope[1] * d
    pts = np.column_stack((cx + r * np.cos(th), cy + r * np.sin(th), -d))[keep]
    parts = [pts]
    if ladder is not None:
        b, w, inset = ladder
        m = n // 10
        dl = rng.uniform(0.05, depth, m)
        tau = rng.uniform(-w / 2, w / 2, m)
        rad = np.full(m, radius - inset) + rng.normal(0, noise, m)
        u = np.array([math.cos(b), math.sin(b)])
        t = np.array([-u[1], u[0]])
        xy = rad[:, None] * u + tau[:, None] * t
        parts.append(np.column_stack((xy[:, 0] + axis[0] + slope[0] * dl, xy[:, 1] + axis[1] + slope[1] * dl, -dl)))
    xyz = np.concatenate(parts)
    return xyz, np.ones(len(xyz), bool)


@pytest.mark.parametrize("radius", [0.30, 0.35, 0.40, 0.55])
def test_diameter_of_a_cylinder_comes_back(radius):
    rng = np.random.default_rng(1)
    xyz, vert = shaft_cloud(rng, radius=radius)
    cloud = SurveyCloud()
    cloud.add(xyz, vert)
    prof = fit_profile(*cloud.points())
    assert prof, prof.reason
    good = prof.fitted_bins()
    assert len(good) >= 0.95 * len(prof.bins)
    d = np.array([b.diameter_m for b in good])
    assert np.all(np.abs(d - 2 * radius) < 0.003), (d.min(), d.max())
    assert abs(prof.deformation.cylinder_radius_m - radius) < 0.002
    assert not prof.ladder and "inside the wall" in prof.ladder.reason


def test_a_varying_diameter_follows_depth():
    rng = np.random.default_rng(2)

    def r_at(d):
        return np.interp(d, [0.0, 0.4, 1.2, 3.0], [0.32, 0.32, 0.50, 0.50])

    xyz, vert = shaft_cloud(rng, radius_at=r_at)
    prof = fit_profile(xyz, None, vert)
    for b in prof.fitted_bins():
        assert abs(b.diameter_m - 2 * float(np.mean(r_at(np.linspace(b.depth_lo_m, b.depth_hi_m, 11))))) < 0.004, b


def test_a_tilted_axis_is_measured():
    rng = np.random.default_rng(3)
    xyz, vert = shaft_cloud(rng, axis=(0.02, -0.01), slope=(0.01, 0.005))
    prof = fit_profile(xyz, None, vert)
    assert np.allclose(prof.axis.origin_xy_m, (0.02, -0.01), atol=0.002)
    assert np.allclose(prof.axis.slope_xy, (0.01, 0.005), atol=0.001)
    assert abs(prof.axis.tilt_rad - math.atan(math.hypot(0.01, 0.005))) < 0.001


@pytest.mark.parametrize("bearing", [-2.5, -0.3, 0.0, 1.2, 3.0])
@pytest.mark.parametrize("width, inset", [(0.10, 0.05), (0.14, 0.10), (0.20, 0.15)])
def test_the_ladder_bearing_width_inset_and_extent(bearing, width, inset):
    rng = np.random.default_rng(4)
    xyz, vert = shaft_cloud(rng, ladder=(bearing, width, inset), depth=2.5)
    prof = fit_profile(xyz, None, vert)
    lad = prof.ladder
    assert lad, lad.reason
    assert abs(math.remainder(lad.bearing_rad - bearing, 2 * math.pi)) * 0.35 < 0.005  # ≤ 5 mm along the wall
    assert abs(lad.width_m - width) < 0.015
    assert abs(lad.inset_m - inset) < 0.01
    assert lad.top_depth_m <= 0.1 and lad.bottom_depth_m >= 2.4
    # the ladder does not bend the diameter
    assert all(abs(b.diameter_m - 0.70) < 0.004 for b in prof.fitted_bins())


def test_a_dent_shows_in_the_deformation_maps():
    rng = np.random.default_rng(5)
    xyz, vert = shaft_cloud(rng, dent=(1.0, 1.5, 0.1, 0.02), n=200_000)
    prof = fit_profile(xyz, None, vert)
    dm = prof.deformation
    k = int(np.searchsorted(dm.depth_edges_m, 1.5)) - 1
    j = int(np.searchsorted(dm.bearing_edges_rad, 1.0)) - 1
    assert dm.from_cylinder_m[k, j] < -0.012 and dm.from_profile_m[k, j] < -0.012
    far = dm.from_cylinder_m[int(np.searchsorted(dm.depth_edges_m, 0.5)) - 1]
    assert np.nanmax(np.abs(far)) < 0.006


def test_degenerate_clouds_give_falsy_results_with_reasons():
    p = fit_profile(np.zeros((0, 3)))
    assert not p and "empty" in p.reason
    p = fit_profile(np.random.default_rng(0).normal(size=(10, 3)))
    assert not p and "wall points" in p.reason
    flat = np.column_stack((np.random.default_rng(0).uniform(-0.3, 0.3, (5000, 2)), np.full(5000, -2.0)))
    p = fit_profile(flat, None, np.zeros(5000, bool))
    assert not p and abs(p.floor_depth_m - 2.0) < 1e-6


def test_contract_breaks_name_the_argument():
    with pytest.raises(ValueError, match="xyz_m"):
        fit_profile(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="counts"):
        fit_profile(np.zeros((5, 3)), np.ones(4))
    with pytest.raises(ValueError, match="voxel_m"):
        SurveyParams(voxel_m=0)
    with pytest.raises(ValueError, match="bin_m"):
        SurveyParams(bin_m=0.001)
    with pytest.raises(ValueError, match="xyz_m"):
        SurveyCloud().add(np.zeros((3, 4)))


def test_the_voxel_grid_keeps_means_and_counts():
    c = SurveyCloud(SurveyParams(voxel_m=0.1, bin_m=0.1), merge_every=3)
    c.add(np.array([[0.01, 0.01, -0.01], [0.03, 0.05, -0.05]]))
    c.add(np.array([[0.05, 0.05, -0.05], [0.51, 0.0, -0.01], [np.nan, 0, 0]]))
    pts, counts, vert = c.points()
    assert len(c) == 2 and sorted(counts.tolist()) == [1, 3] and vert.all()
    i = int(np.argmax(counts))
    assert np.allclose(pts[i], [0.03, 0.11 / 3, -0.11 / 3])


def _render_pass(shaft, info, zs, *, seed=0):
    from sewerdrone.geometry import T_map_base, matrix_to_quat_wxyz, rot_z
    from sim.cameras import TofRenderer
    from sim.world import World

    ren = TofRenderer(World(shafts=(shaft,)), info, seed=seed)
    for z in zs:
        T = T_map_base((shaft.center_xy_m[0] + 0.02, shaft.center_xy_m[1] - 0.01, z), matrix_to_quat_wxyz(rot_z(0.3))) \
            @ info.T_base_optical_matrix()
        yield ren.render(T), T


def test_rendered_frames_fuse_into_the_true_shaft():
    """ToF frames rendered by the simulator down a known shaft, placed with the true poses and the true
    axis: the fused profile gives the diameter within 2 mm and the ladder within 5 mm."""
    from sim.cameras import tof_camera_info
    from sim.world import Ladder, Shaft

    info = tof_camera_info()
    shaft = Shaft("s", (1.0, 2.0), 3.0, ((0.0, 0.34),), Ladder(bearing_rad=0.8, width_m=0.14, depth_m=0.1))
    cloud = SurveyCloud()
    for depth, T in _render_pass(shaft, info, np.arange(1.0, -1.9, -0.05)):
        fp = frame_points(depth, info, T, shaft.center_xy_m)
        assert fp and fp.xyz_m[:, 2].max() <= -0.10
        cloud.add_frame(depth, info, T, shaft.center_xy_m)
    prof = fit_profile(*cloud.points())
    good = [b for b in prof.fitted_bins() if b.depth_hi_m < 2.8]
    assert len(good) > 40
    assert max(abs(b.diameter_m - 0.68) for b in good) < 0.004
    assert np.sqrt(np.mean([(b.diameter_m - 0.68) ** 2 for b in good])) < 0.002
    assert prof.ladder and abs(math.remainder(prof.ladder.bearing_rad - 0.8, 2 * math.pi)) * 0.34 < 0.005
    assert 2.6 < prof.floor_depth_m < 3.0


def test_frame_points_rejects_bad_input():
    from sim.cameras import tof_camera_info

    info = tof_camera_info()
    with pytest.raises(ValueError, match="axis_xy_m"):
        frame_points(np.full((info.height, info.width), 1.0, np.float32), info, np.eye(4), (np.nan, 0))
    with pytest.raises(ValueError, match="depth_m"):
        frame_points(np.full((10, 10), 1.0, np.float32), info, np.eye(4), (0, 0))
    empty = frame_points(np.full((info.height, info.width), np.nan, np.float32), info, np.eye(4), (0, 0))
    assert not empty and empty.reason
