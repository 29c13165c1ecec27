"""The opening's axis from above the street (``estimate_opening``) against ray-cast frames of known
shafts, and where it must refuse."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evaluation.scenes import ShaftScene
from onboard.descent.opening import OpeningParams, estimate_opening
from onboard.descent.shaft import estimate_shaft
from sewerdrone.geometry import T_map_base, matrix_to_quat_wxyz, rot_x

AXIS = np.array([1.5, -0.7])


def _scene(radius=0.3, ladder=0.4):
    return ShaftScene(axis_xy_m=tuple(AXIS), radius_nodes=((0.0, radius),), depth_m=6.0, ladder_bearing_rad=ladder)


@pytest.mark.parametrize("radius", [0.3, 0.4])
@pytest.mark.parametrize("offset", [(0.0, 0.0), (0.12, -0.05), (-0.08, 0.15)])
@pytest.mark.parametrize("height", [0.8, 2.0])
def test_the_axis_comes_back_within_a_centimetre(info, render, radius, offset, height):
    """Where the shaft fit refuses (2 m up it sees a thin ring of wall through the opening), the edge of
    the opening in the street gives the axis, the ladder's rungs and the sensor's noise included."""
    pos = (AXIS[0] + offset[0], AXIS[1] + offset[1], height)
    for seed in (21, 22):
        depth, T = render(_scene(radius), pos, seed=seed)
        fit = estimate_opening(depth, info, T)
        assert fit, fit.reason
        assert fit.reason.startswith("opening:")
        np.testing.assert_allclose(fit.axis_xy_m, AXIS, atol=0.01)
        np.testing.assert_allclose(fit.offset_m, -np.asarray(offset), atol=0.01)
        # the edge is where the wall drops street_tolerance_m below the rim, seen from the height: the
        # radius a little under the shaft's, the more so the lower the camera
        assert radius * (1 - 0.05 / (height - 0.1)) - 0.01 < fit.radius_m < radius + 0.01


def test_where_the_shaft_fit_refuses_from_two_metres_the_opening_does_not(info, render):
    depth, T = render(_scene(0.3), (AXIS[0] + 0.05, AXIS[1], 2.0), seed=23)
    assert not estimate_shaft(depth, info, T)
    assert estimate_opening(depth, info, T)


def test_a_tilted_camera_moves_the_axis_by_the_height_times_the_tilt(info, render):
    """What the mission's parallax fit relies on: a camera whose real attitude is 1° off the one the pose
    says sees the axis moved by about height × tan(1°), growing with the height."""
    scene = _scene(0.35)
    errs = []
    for h in (0.8, 2.0):
        pos = (AXIS[0], AXIS[1], h)
        depth, _ = render(scene, pos, seed=24, noise=False)
        # the frame was taken by the level camera; the pose handed over says it was pitched by 1°
        T_said = T_map_base(pos, matrix_to_quat_wxyz(rot_x(math.radians(1.0)))) @ info.T_base_optical_matrix()
        fit = estimate_opening(depth, info, T_said)
        assert fit, fit.reason
        errs.append(float(np.hypot(*(np.asarray(fit.axis_xy_m) - AXIS))))
    assert errs[0] == pytest.approx(0.8 * math.tan(math.radians(1.0)), abs=0.006)
    assert errs[1] == pytest.approx(2.0 * math.tan(math.radians(1.0)), abs=0.006)


def test_inside_the_shaft_there_is_no_street_to_see(info, render):
    depth, T = render(_scene(0.3), (AXIS[0], AXIS[1], -2.0), seed=25)
    fit = estimate_opening(depth, info, T)
    assert not fit
    assert "street" in fit.reason or "below" in fit.reason


def test_a_street_without_an_opening_is_refused_with_its_reason(info, render):
    """Over the street 1.5 m beside the manhole: no opening near the drone."""
    depth, T = render(_scene(0.3), (AXIS[0] + 1.5, AXIS[1], 1.5), seed=26)
    fit = estimate_opening(depth, info, T)
    assert not fit
    assert "opening" in fit.reason
    assert not np.any(np.isfinite(fit.axis_xy_m))


def test_a_camera_too_near_the_street_is_refused(info, render):
    depth, T = render(_scene(0.3), (AXIS[0], AXIS[1], 0.3), seed=27, noise=False)
    fit = estimate_opening(depth, info, T, params=OpeningParams(min_height_m=0.4))
    assert not fit
    assert fit.reason.startswith("opening:")


def test_bad_input_names_what_is_wrong(info):
    with pytest.raises(ValueError):
        estimate_opening(np.zeros((3, 3)), info, np.eye(4))
    with pytest.raises(ValueError, match="min_street_fraction"):
        OpeningParams(min_street_fraction=1.5)
