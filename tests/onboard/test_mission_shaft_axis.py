"""The mission's view of the shaft's free centre: the axis moved away from a confirmed ladder by half the
inset the ToF measured (the free span runs from the far wall to the ladder's face), else by the setting."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.mission.settings import MissionSettings
from onboard.mission.shaft import ShaftAxis
from sewerdrone import messages


class _Descent:
    def __init__(self):
        self.shaft = None

    def latest_shaft(self):
        return self.shaft


def _fly(inset, frames=80, bearing=math.pi / 2, settings=MissionSettings()):
    axis, d = ShaftAxis(settings), _Descent()
    out = None
    for k in range(frames):
        d.shaft = messages.ShaftEstimate(messages.Header(stamp_ns=1_000 + k), True, "", (1.0, 2.0), (0.0, 0.0), 0.3, 0.9,
                                         ladder_bearing_rad=bearing, ladder_inset_m=inset)
        out = axis.update(d, np.array([1.0, 2.0, -1.0]), 0.1 * k)
    return out


def test_the_free_centre_lies_half_the_measured_inset_away_from_the_ladder():
    # (the filter averages frames: 80 of them settle it) ladder on +y, 0.15 m in from the wall: the free span is [−R, R − 0.15] along y, its centre 7.5 cm towards −y
    np.testing.assert_allclose(_fly(0.15), (1.0, 2.0 - 0.075), atol=1e-7)
    np.testing.assert_allclose(_fly(0.06), (1.0, 2.0 - 0.03), atol=1e-7)


def test_without_a_measured_inset_the_setting_is_the_offset():
    np.testing.assert_allclose(_fly(None), (1.0, 2.0 - MissionSettings().ladder_offset_m), atol=1e-7)
    np.testing.assert_allclose(_fly(None, settings=MissionSettings(ladder_offset_m=0.02)), (1.0, 1.98), atol=1e-7)


def test_an_unconfirmed_ladder_moves_nothing():
    assert _fly(0.15, frames=1) == pytest.approx((1.0, 2.0))
