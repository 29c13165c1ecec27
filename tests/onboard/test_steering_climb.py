"""The climb inside the shaft steers laterally on the bottom camera's descent target when there is one,
with the top camera's centre (when guided by it) pulling it at most climb_top_max_correction_m."""

from __future__ import annotations

import numpy as np

from onboard.mission.settings import MissionSettings
from onboard.mission.steering import Steering


class _Bridge:
    def __init__(self):
        self.sent = []

    def set_position_target(self, p, yaw):
        self.sent.append(np.asarray(p, dtype=float))


class _Up:
    def __init__(self, xy):
        self.xy = None if xy is None else np.asarray(xy, dtype=float)

    def target(self, pos, now, street_z, below):
        return self.xy


def _steer(lateral, shaft=(0.3, 0.3), up=None, settings=MissionSettings(shaft_lead_gain=0.0)):
    b = _Bridge()
    st = Steering(b, settings, lambda p, t: np.asarray(shaft, dtype=float), lambda p, t: None if lateral is None else np.asarray(lateral, dtype=float))
    st.new_flight(0.0, 0.0)
    st.in_shaft = True
    st.route = [np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 2.0])]
    if up is not None:
        st.ascent = _Up(up)
    st.climb_step(np.array([0.0, 0.0, -2.0]), 1.0)
    return b.sent[-1]


def test_the_climb_flies_on_the_descent_target_else_the_shaft_centre():
    np.testing.assert_allclose(_steer((0.02, -0.01))[:2], (0.02, -0.01))
    np.testing.assert_allclose(_steer(None)[:2], (0.3, 0.3))


def test_the_top_camera_pulls_the_target_by_half_at_most_five_centimetres():
    np.testing.assert_allclose(_steer((0.0, 0.0), up=(0.04, 0.0))[:2], (0.02, 0.0))
    np.testing.assert_allclose(_steer((0.0, 0.0), up=(0.3, 0.0))[:2], (0.05, 0.0))


def test_a_hover_in_the_shaft_holds_the_descent_target_clear_of_the_ladder():
    # At the bottom (and in a hold) the drone hovers where the descent steered: the descent's own
    # lateral target (the free centre, away from a ladder), not the shaft's centre, which the
    # ladder's side is nearer to (seed 1000 of the field profile: 0.105 → 0.064 m off the safe centre).
    def hover(lateral, shaft):
        b = _Bridge()
        st = Steering(b, MissionSettings(shaft_lead_gain=0.0), lambda p, t: None if shaft is None else np.asarray(shaft, dtype=float),
                      lambda p, t: None if lateral is None else np.asarray(lateral, dtype=float))
        st.new_flight(0.0, 0.0)
        st.in_shaft = True
        st.hold_in_shaft(np.array([0.5, 0.5, -5.0]), np.array([0.0, 0.0, -5.0]), 1.0)
        return b.sent[-1]

    assert np.allclose(hover((0.07, 0.0), (0.0, 0.0)), (0.07, 0.0, -5.0))  # the descent's target
    assert np.allclose(hover(None, (0.02, 0.01)), (0.02, 0.01, -5.0))  # none: the shaft's centre
    assert np.allclose(hover(None, None), (0.5, 0.5, -5.0))  # neither: the held point
