"""The VIO forwarder: every VisualOdometry on to the bridge, corrections as resets."""

from __future__ import annotations

import pytest

from onboard.vio import VioForwarder
from sewerdrone import messages as m
from sewerdrone.errors import LinkNotOpen
from sewerdrone.link import InMemoryLink
from sewerdrone.messages import Keys, key


class _Bridge:
    def __init__(self) -> None:
        self.sent: list = []
        self.fail = False

    def send_odometry(self, odom, *, reset_counter=None, offset_map_m=(0.0, 0.0, 0.0)):
        if self.fail == "closed":
            raise LinkNotOpen("the MAVLink link is not open (call connect())")
        if self.fail:
            raise RuntimeError("the socket broke")
        self.sent.append((odom, reset_counter, tuple(float(c) for c in offset_map_m)))


def _odom(t: float, reset: int = 0) -> m.VisualOdometry:
    return m.VisualOdometry(m.Header(int(t * 1e9), "odom"), (1.0, 2.0, 0.5), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                            (0.0, 0.0, 0.0), (4e-4,) * 3, (2.5e-3,) * 3, 1e-4, reset, 100)


def test_every_odometry_is_forwarded_and_a_correction_is_a_reset():
    link = InMemoryLink()
    pub = link.peer()
    clock = [0.0]
    b = _Bridge()
    f = VioForwarder(link, "d1", b, clock=lambda: clock[0])
    f.start()
    try:
        for i in range(40):
            clock[0] = i * 0.02
            pub.publish(key("d1", Keys.ODOMETRY), _odom(clock[0]))
        assert len(b.sent) == 40 and all(rc == 0 and off == (0.0, 0.0, 0.0) for _, rc, off in b.sent)
        assert f.rate_hz() == pytest.approx(50.0, rel=0.01) and f.max_gap_s == pytest.approx(0.02)
        f.correct((0.05, -0.02), "test: the axis 54 mm from the goal")
        pub.publish(key("d1", Keys.ODOMETRY), _odom(1.0))
        assert b.sent[-1][1:] == (1, (0.05, -0.02, 0.0))
        f.correct((0.01, 0.0), "again")
        pub.publish(key("d1", Keys.ODOMETRY), _odom(1.02, reset=3))  # the VIO reset itself too: both count
        assert b.sent[-1][1] == 5 and b.sent[-1][2] == pytest.approx((0.06, -0.02, 0.0))
        assert f.reset_counter == 2 and len(f.corrections) == 2 and f.corrections[0][2].startswith("test:")
        with pytest.raises(ValueError, match="delta_xy_m"):
            f.correct((float("nan"), 0.0), "bad")
        b.fail = "closed"  # the autopilot's link not open yet (the VIO starts first): waits, not an error
        pub.publish(key("d1", Keys.ODOMETRY), _odom(1.04))
        assert f.errors == 0 and f.before_link == 1
        b.fail = True  # a real failure: counted, not raised into the link
        pub.publish(key("d1", Keys.ODOMETRY), _odom(1.06))
        assert f.errors == 1 and "broke" in f.last_error
        pub.publish(key("d1", Keys.ODOMETRY), m.LogEvent(m.Header(1), m.LogLevel.INFO, "x", "y", "z"))  # wrong type: ignored
        assert f.errors == 1
    finally:
        f.close()


def test_the_vio_is_corrected_only_where_the_autopilot_fuses_it():
    # A correction that the autopilot's estimate does not follow would move the mission's route and
    # held points, and so the drone, by it (field seed 1021 landed 0.51 m from home that way): with
    # EKF2_EV_CTRL off the mission corrects the way home by the drift the shaft shows instead.
    import math
    from types import SimpleNamespace

    import numpy as np

    from onboard.mission import flight
    from onboard.mission.settings import MissionSettings
    from sewerdrone.messages import MissionStateName as S

    corrected = []

    def mission(fuses):
        return SimpleNamespace(
            settings=MissionSettings(), vio=SimpleNamespace(correct=lambda d, why: corrected.append(d)), state=S.AT_BOTTOM,
            _goal=np.array([1.0, 0.0, 0.0]), _last_vio_correction_s=-math.inf, _bottom_point=None, _log=lambda *a: None,
            shaft=SimpleNamespace(fresh=lambda now: True, filtered=np.array([1.2, 0.0]), history=[]),
            fly=SimpleNamespace(path=[], path_axis=[], route=[], hold_point=None, climb_xy=None),
            bridge=SimpleNamespace(fuses_vision_xy=fuses))

    m = mission(False)
    flight.correct_vio(m, 10.0)
    assert corrected == [] and not flight.vio_corrects(m)
    m = mission(True)
    flight.correct_vio(m, 10.0)
    assert flight.vio_corrects(m) and corrected == [pytest.approx((-0.1, 0.0))]  # goal − axis, at most 0.1 m a step
    assert m.shaft.filtered == pytest.approx([1.1, 0.0])  # the mission's map moved with the estimate
    # the real bridge says False until it has read EKF2_EV_CTRL with bit 0 set
    from onboard.mavlink_bridge import MavlinkBridge

    assert MavlinkBridge("udpin:127.0.0.1:0").fuses_vision_xy is False
