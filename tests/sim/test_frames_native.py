"""The ToF frame's wire encoding through the C kernel (sim.frames.depth_mm_into) is the NumPy one's."""

from __future__ import annotations

import numpy as np
import pytest

from sim import frames

pytestmark = pytest.mark.skipif(frames._depth_mm_kernel() is None, reason="sim._render_c is not built (C kernels)")


def test_depth_mm_kernel_is_the_numpy_encoding(monkeypatch):
    rs = np.random.default_rng(0)
    pool = frames.PayloadPool()
    for i in range(30):
        d = rs.uniform(-1.0, 70.0, (17, 23)).astype(np.float32)
        d[rs.random(d.shape) < 0.2] = np.nan
        d[0, :8] = [np.inf, -np.inf, 65.5355, 65.5345, 65.535, 0.0005, 0.0015, -0.0004]  # bounds and half-way ties
        got = np.empty(d.shape, "<u2")
        frames.depth_mm_into(d, got, pool)
        with monkeypatch.context() as m:
            m.setattr(frames, "_depth_mm_kernel", lambda: None)
            ref = np.empty(d.shape, "<u2")
            frames.depth_mm_into(d, ref, pool)
        assert got.tobytes() == ref.tobytes(), i
