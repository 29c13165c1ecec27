"""The prop wash's float entry point (PropWash.accel, what the vehicle's sub-step calls) gives the
array call's accelerations bit for bit, and a vehicle flies the same through either."""

from __future__ import annotations

import numpy as np

from sim.propwash import PropWash
from sim.vehicle import Quadrotor, VehicleParams
from sim.world import Ladder, Shaft, World


def _world() -> World:
    return World(shafts=(Shaft("s", (2.0, 0.5), 6.0, ((0.0, 0.35), (1.0, 0.30), (6.0, 0.40)),
                               ladder=Ladder(bearing_rad=0.5, width_m=0.14, depth_m=0.1)),))


def test_accel_is_the_array_call():
    w = _world()
    a, b = PropWash(w, seed=4), PropWash(w, seed=4)
    rs = np.random.default_rng(0)
    t = 0.0
    for i in range(3000):
        t += 0.0 if i % 9 == 0 else 0.005
        p = np.array([2.0 + rs.normal(0, 0.08), 0.5 + rs.normal(0, 0.08), rs.uniform(-6.0, 0.4)])
        if i % 40 == 0:
            p[:2] = (2.0, 0.5)  # on the axis: no suction direction
        got = np.array(a.accel(*p.tolist(), t))
        assert got.tobytes() == b(p, t).tobytes()
        assert a.last == b.last


def test_vehicle_flies_the_same_through_either_entry_point():
    w = _world()
    wash = PropWash(w, seed=2)
    other = PropWash(w, seed=2)
    fast = Quadrotor(VehicleParams(), position_m=(2.0, 0.5, -1.0), seed=3, wind=wash)
    slow = Quadrotor(VehicleParams(), position_m=(2.0, 0.5, -1.0), seed=3, wind=lambda p, t: other(p, t))
    for q in (fast, slow):
        q.set_armed(True)
        q.set_setpoint(position_m=(2.05, 0.45, -3.0))
    for _ in range(400):
        fast.step(0.01, in_shaft=True)
        slow.step(0.01, in_shaft=True)
    assert fast.true_state == slow.true_state
