"""``sewerdrone bench survey``: one shaft end to end (the 50-shaft figures are the benchmark's, not a test's)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def test_one_shaft_is_flown_surveyed_and_scored(tmp_path):
    r = subprocess.run([sys.executable, "-m", "sewerdrone.cli", "bench", "survey", "--shafts", "1", "--seed", "3",
                        "--frame-step", "6", "--plots", str(tmp_path), "--json"],
                       capture_output=True, text=True, timeout=600, cwd=str(ROOT))
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    for k in ("diameter_rms_mm", "ladder_position_error_mm", "shafts", "bins", "calibration", "load_average_1min"):
        assert k in out, k
    assert out["shafts"] == 1 and out["calibration"] == "field" and out["bins"] > 20
    # a sanity bound, far above the target: a broken fusion or fit gives errors of centimetres
    assert out["diameter_rms_mm"] < 25 and out["ladder_position_error_mm"] < 40
    assert "survey:" in r.stderr  # progress shown
    assert all(Path(p).stat().st_size > 5000 for p in out["plots"])


def test_calibration_errors_are_drawn_within_their_bounds():
    from evaluation.bench_survey import perturbed_camera_info
    from sim.cameras import tof_camera_info

    info = tof_camera_info()
    rng = np.random.default_rng(0)
    K0, T0 = info.K_matrix(), info.T_base_optical_matrix()
    for _ in range(50):
        p, (ex, ey) = perturbed_camera_info(info, rng)
        K, T = p.K_matrix(), p.T_base_optical_matrix()
        assert abs(K[0, 0] / K0[0, 0] - 1 - ex) < 1e-12 and abs(ex) <= 0.02 and abs(ey) <= 0.02
        assert np.all(np.abs(K[:2, 2] - K0[:2, 2]) <= 3.0)
        assert np.all(np.abs(T[:3, 3] - T0[:3, 3]) <= 0.005)
        angle = math.acos(np.clip((np.trace(T[:3, :3] @ T0[:3, :3].T) - 1) / 2, -1, 1))
        assert angle <= math.radians(1.0) * math.sqrt(3) + 1e-9
