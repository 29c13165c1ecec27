"""LadderTrack: a ladder counts once seen repeatedly, then stays through frames that miss it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.ladder import LadderTrack


def test_single_or_rare_sightings_never_confirm():
    t = LadderTrack()
    rng = np.random.default_rng(0)
    for k in range(600):  # 1 % false sightings, scattered
        assert t.update(float(rng.uniform(-3, 3)) if rng.random() < 0.01 else None) is None
    assert not t.confirmed and t.sightings > 0


def test_a_real_ladder_seen_in_most_frames_is_confirmed_quickly_and_kept():
    rng = np.random.default_rng(1)
    t = LadderTrack()
    n_confirm = None
    for k in range(200):
        seen = rng.random() < 0.65  # the simulator's missions see a real ladder in 65–80 % of frames
        b = t.update(2.0 + float(rng.normal(0, 0.03)) if seen else None, 0.1 if seen else None)
        if b is not None and n_confirm is None:
            n_confirm = k + 1
    assert n_confirm is not None and n_confirm <= 12, n_confirm
    assert t.bearing_rad == pytest.approx(2.0, abs=0.05) and t.inset_m == pytest.approx(0.1)
    for _ in range(300):  # a long stretch without it: still there
        assert t.update(None) == pytest.approx(2.0, abs=0.05)
    t.reset()
    assert t.bearing_rad is None and not t.confirmed and t.inset_m is None


def test_bearing_average_is_circular():
    t = LadderTrack()
    for k in range(20):
        t.update(math.pi - 0.01 if k % 2 else -math.pi + 0.01)
    b = t.bearing_rad
    assert b is not None and abs(math.atan2(math.sin(b), math.cos(b))) > math.pi - 0.05


@pytest.mark.parametrize("kw", [dict(alpha=0.0), dict(confirm=1.5), dict(bearing_gain=float("nan"))])
def test_bad_parameters_are_refused(kw):
    with pytest.raises(ValueError, match=next(iter(kw))):
        LadderTrack(**kw)
