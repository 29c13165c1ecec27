"""The VIO forwarder: every VisualOdometry on to the bridge, corrections as resets."""

from __future__ import annotations

import pytest

from onboard.vio import VioForwarder
from sewerdrone import messages as m
from sewerdrone.link import InMemoryLink
from sewerdrone.messages import Keys, key


class _Bridge:
    def __init__(self) -> None:
        self.sent: list = []
        self.fail = False

    def send_odometry(self, odom, *, reset_counter=None, offset_map_m=(0.0, 0.0, 0.0)):
        if self.fail:
            raise RuntimeError("the MAVLink link is not open")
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
        b.fail = True  # the bridge not connected yet: counted, not raised into the link
        pub.publish(key("d1", Keys.ODOMETRY), _odom(1.04))
        assert f.errors == 1 and "not open" in f.last_error
        pub.publish(key("d1", Keys.ODOMETRY), m.LogEvent(m.Header(1), m.LogLevel.INFO, "x", "y", "z"))  # wrong type: ignored
        assert f.errors == 1
    finally:
        f.close()
