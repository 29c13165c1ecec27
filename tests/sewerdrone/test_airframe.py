"""The airframe: one definition of the drone's size and footprint (thesis: 257.8 mm × 217.8 mm)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sewerdrone.airframe import AIRFRAME, Airframe, strip_gap_m


def _inside_parts(xy: np.ndarray) -> np.ndarray:
    """Brute force: which points lie inside one of the airframe's convex parts."""
    inside = np.zeros(len(xy), dtype=bool)
    for part in AIRFRAME.parts_xy_m:
        q = np.roll(part, -1, axis=0)
        cross = (q[:, 0] - part[:, 0])[None] * (xy[:, 1:2] - part[:, 1][None]) - (q[:, 1] - part[:, 1])[None] * (xy[:, 0:1] - part[:, 0][None])
        inside |= np.all(cross >= 0, axis=1)
    return inside


def test_the_thesis_size():
    fp = AIRFRAME.footprint_xy_m
    assert AIRFRAME.width_m == 0.2578 and AIRFRAME.height_m == 0.2178
    # the propeller discs reach the outer width on both body axes (within the 0.25 mm trace)
    for k in (0, 1):
        assert fp[:, k].max() == pytest.approx(0.1289, abs=4e-4)
        assert fp[:, k].min() == pytest.approx(-0.1289, abs=4e-4)
    # across the diagonal: the tip of a propeller, a·√2 + r
    a = 0.1289 - 0.0508
    assert AIRFRAME.radius_m == pytest.approx(a * math.sqrt(2) + 0.0508, abs=5e-4)
    assert AIRFRAME.half_width_m < AIRFRAME.radius_m < 0.2578 / math.sqrt(2)


def test_the_footprint_is_the_outline_of_its_parts():
    fp = AIRFRAME.footprint_xy_m
    # counter-clockwise, vertices close together
    x, y = fp[:, 0], fp[:, 1]
    assert 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y)) > 0
    assert np.max(np.linalg.norm(np.roll(fp, -1, axis=0) - fp, axis=1)) <= AIRFRAME.outline_step_m + 1e-9
    # 1 mm inside the outline (along its inward normal) is in a part, 1 mm outside is in none
    t = np.roll(fp, -1, axis=0) - np.roll(fp, 1, axis=0)
    inward = np.column_stack((-t[:, 1], t[:, 0])) / np.linalg.norm(t, axis=1, keepdims=True)
    assert _inside_parts(fp + 0.001 * inward).mean() > 0.97
    assert _inside_parts(fp - 0.001 * inward).mean() < 0.03
    # the gaps between the propellers are not part of the footprint
    assert not _inside_parts(np.array([[0.125, 0.0], [0.0, 0.125]])).any()


def test_body_rings_follow_the_attitude():
    rings = AIRFRAME.body_rings_map((1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), levels=3)
    assert rings.shape == (3, len(AIRFRAME.footprint_xy_m), 3)
    np.testing.assert_allclose(rings[:, :, 2].mean(axis=1), [3.0 - 0.1089, 3.0, 3.0 + 0.1089])
    yaw90 = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))
    r = AIRFRAME.body_rings_map((0.0, 0.0, 0.0), yaw90, levels=2)
    np.testing.assert_allclose(r[0, :, 0], -AIRFRAME.footprint_xy_m[:, 1], atol=1e-12)
    with pytest.raises(ValueError, match="levels"):
        AIRFRAME.body_rings_map((0, 0, 0), levels=1)
    with pytest.raises(ValueError, match="position_m"):
        AIRFRAME.body_rings_map((0, math.nan, 0))


def test_mesh_is_closed_and_as_big_as_the_body():
    v, f = AIRFRAME.mesh()
    assert v.dtype == np.float32 and f.dtype == np.int32 and f.max() < len(v)
    np.testing.assert_allclose(v.min(axis=0), (-0.1289, -0.1289, -0.1089), atol=5e-4)
    np.testing.assert_allclose(v.max(axis=0), (0.1289, 0.1289, 0.1089), atol=5e-4)


def test_strip_gap():
    square = np.array([[-0.1, -0.1], [0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]])
    assert strip_gap_m(square, 0.3, 0.05) == pytest.approx(0.2)
    assert strip_gap_m(square, 0.3, 0.05, distance=False) == math.inf
    assert strip_gap_m(square + (0.0, 0.3), 0.05, 0.05) == pytest.approx(0.15)  # above the strip
    assert strip_gap_m(square + (-0.2, 0.3), 0.05, 0.05) == pytest.approx(math.hypot(0.15, 0.15))  # corner to corner
    assert strip_gap_m(square, 0.08, 0.05) == 0.0  # edges cross it, no vertex inside
    diamond = np.array([[0.1, 0.0], [0.0, 0.1], [-0.1, 0.0], [0.0, -0.1]])
    assert strip_gap_m(diamond, 0.08, 0.05) == pytest.approx(-0.02)  # a vertex 2 cm deep
    # a long thin edge crossing the strip with no vertex inside
    bar = np.array([[0.2, -0.5], [0.21, -0.5], [0.21, 0.5], [0.2, 0.5]])
    assert strip_gap_m(bar, 0.1, 0.05) == 0.0
    with pytest.raises(ValueError, match="poly_xy"):
        strip_gap_m(np.zeros((2, 2)), 0.0, 0.1)


def test_bad_airframes_are_refused():
    with pytest.raises(ValueError, match="width_m"):
        Airframe(width_m=-1.0)
    with pytest.raises(ValueError, match="prop_diameter_m"):
        Airframe(prop_diameter_m=0.2)
