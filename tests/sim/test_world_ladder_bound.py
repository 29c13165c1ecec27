"""The body test's shortcut past the ladder (a body whose reach keeps it clear of the slab and no nearer
to it than to the wall skips the slab's exact gap) gives the names and clearances of the full test."""

from __future__ import annotations

import math

import numpy as np

from sewerdrone.airframe import AIRFRAME
from sim import world as W
from sim.world import Ladder, Shaft


def test_shortcut_gives_the_full_answer():
    s = Shaft("s", (1.0, -0.5), 5.0, ((0.0, 0.40), (0.5, 0.36), (5.0, 0.45)), ladder=Ladder(bearing_rad=1.0, width_m=0.16, depth_m=0.12))
    u = s.ladder.direction_xy
    rs = np.random.default_rng(7)
    skipped = ladders = 0
    for i in range(1500):
        r = rs.uniform(0.0, 0.3)
        ang = math.atan2(u[1], u[0]) + rs.normal(0.0, 0.5 if i % 2 else 2.0)
        p = (1.0 + r * math.cos(ang), -0.5 + r * math.sin(ang), rs.uniform(-5.1, 0.3))
        a = rs.normal(0.0, 0.05 if i % 3 else 0.3, 3)
        q = np.array([1.0, a[0] / 2, a[1] / 2, a[2] / 2])
        q = tuple((q / np.linalg.norm(q)).tolist())
        levels, sin_tilt, _ = W._ring_levels(AIRFRAME, q)
        reach = AIRFRAME.radius_m + AIRFRAME.half_height_m * sin_tilt
        for need in (True, False):
            full = W._rings_check(s, AIRFRAME, p, q, levels, need)  # no reach given: the slab always tested
            short = W._rings_check(s, AIRFRAME, p, q, levels, need, reach)
            assert short.surfaces == full.surfaces
            assert math.copysign(1.0, short.clearance_m) == math.copysign(1.0, full.clearance_m)
            assert short.clearance_m == full.clearance_m or (math.isinf(short.clearance_m) and math.isinf(full.clearance_m))
        ladders += any(n.startswith("ladder") for n in full.surfaces)
        lb = W._ladder_gap_bound(s, p[0], p[1], s.min_radius_m - s.ladder.depth_m) - reach
        skipped += lb > 0
    assert ladders > 50 and skipped > 200  # both sides of the shortcut were exercised
