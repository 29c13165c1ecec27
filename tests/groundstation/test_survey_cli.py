"""``sewerdrone survey FILE.mcap -o OUT/`` on a mission log of ToF frames rendered down a known shaft."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sewerdrone import messages as m
from sewerdrone.messages import Keys

ROOT = Path(__file__).resolve().parents[2]
SHAFT_CENTRE = (3.0, -1.0)
DIAMETER = 0.68
LADDER_BEARING = -2.0


def _write_log(path: Path, *, with_estimates: bool, with_frames: bool = True) -> None:
    from groundstation.logs.writer import LogWriter
    from onboard.descent.shaft import estimate_shaft
    from sewerdrone.geometry import T_map_base, matrix_to_quat_wxyz, rot_z
    from sim.cameras import TofRenderer, tof_camera_info
    from sim.world import Ladder, Shaft, World

    info = tof_camera_info()
    shaft = Shaft("s", SHAFT_CENTRE, 3.0, ((0.0, DIAMETER / 2),), Ladder(bearing_rad=LADDER_BEARING, width_m=0.14, depth_m=0.1))
    ren = TofRenderer(World(shafts=(shaft,)), info, seed=3)
    w = LogWriter(path)
    t0 = 1_700_000_000_000_000_000
    d = "drone1"
    w.write_message(m.key(d, Keys.TOF_INFO), info)
    q = tuple(float(c) for c in matrix_to_quat_wxyz(rot_z(0.4)))
    for i, z in enumerate(np.arange(1.0, -1.9, -0.05)):
        stamp = t0 + i * 66_666_667
        pos = (SHAFT_CENTRE[0] + 0.01 * math.sin(i / 5), SHAFT_CENTRE[1] + 0.01 * math.cos(i / 7), float(z))
        w.write_message(m.key(d, Keys.VEHICLE_STATE), m.VehicleState(m.Header(stamp, "map"), pos, (0.0, 0.0, -0.3), q,
                                                                     True, "OFFBOARD", False, True, 0.1, 90.0))
        if not with_frames:
            continue
        T = T_map_base(pos, q) @ info.T_base_optical_matrix()
        depth = ren.render(T)
        img = m.image_from_array(depth, stamp_ns=stamp, camera="tof", frame_id="tof_optical")
        w.write_message(m.key(d, Keys.TOF_DEPTH), img)
        if with_estimates and i % 2 == 0:
            fit = estimate_shaft(m.image_to_array(img), info, T, stamp_ns=stamp)
            w.write_message(m.key(d, Keys.SHAFT_ESTIMATE), fit.to_message(m.Header(stamp, "map")))
    w.close()


def _survey(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sewerdrone.cli", "survey", *args], capture_output=True, text=True,
                          timeout=300, cwd=str(ROOT))


@pytest.mark.parametrize("with_estimates", [True, False])
def test_survey_of_a_log_gives_the_shaft(tmp_path, with_estimates):
    log = tmp_path / "mission.mcap"
    _write_log(log, with_estimates=with_estimates)
    out = tmp_path / "out"
    r = _survey(str(log), "-o", str(out), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["ok"] and s["drone_id"] == "drone1" and s["frames_used"] > 40
    if with_estimates:  # every other frame has the descent node's estimate; the others get one computed
        assert 0 < s["shaft_estimates_recomputed"] < s["frames"]
    else:
        assert s["shaft_estimates_recomputed"] == s["frames"]
    assert abs(s["diameter_median_m"] - DIAMETER) < 0.004
    assert s["ladder"]["found"] and abs(math.remainder(math.radians(s["ladder"]["bearing_deg"]) - LADDER_BEARING,
                                                       2 * math.pi)) * DIAMETER / 2 < 0.006
    assert json.loads((out / "survey.json").read_text())["bins_fitted"] == s["bins_fitted"]

    from plyfile import PlyData

    ply = PlyData.read(str(out / "cloud.ply"))
    v = ply["vertex"]
    assert len(v) == s["voxels"] and {"x", "y", "z", "count", "wall", "deviation", "red"} <= set(v.data.dtype.names)
    r_xy = np.hypot(v["x"], v["y"])[v["wall"] == 1]
    assert abs(np.median(r_xy) - DIAMETER / 2) < 0.01  # the shaft frame: origin on the axis
    assert np.all(v["z"] < 0)

    rows = list(csv.DictReader((out / "profile.csv").open()))
    fitted = [row for row in rows if row["fitted"] == "1"]
    assert len(fitted) == s["bins_fitted"] and all(abs(float(row["diameter_m"]) - DIAMETER) < 0.006 for row in fitted)
    assert [float(rows[k + 1]["depth_lo_m"]) - float(rows[k]["depth_lo_m"]) for k in range(3)] == pytest.approx([0.05] * 3)
    dmap = list(csv.reader((out / "deformation.csv").open()))
    assert len(dmap[0]) == 73 and len(dmap) > 10
    assert (out / "survey.png").stat().st_size > 10_000


def test_survey_refuses_what_is_not_a_log(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    r = _survey(str(bad), "-o", str(tmp_path / "o"))
    assert r.returncode == 2 and "bad.mcap" in r.stderr and "Traceback" not in r.stderr
    r = _survey(str(tmp_path / "missing.mcap"), "-o", str(tmp_path / "o"))
    assert r.returncode == 2 and "no such log" in r.stderr


def test_a_log_without_tof_frames_says_so(tmp_path):
    log = tmp_path / "no_tof.mcap"
    _write_log(log, with_estimates=False, with_frames=False)
    r = _survey(str(log), "-o", str(tmp_path / "o"), "--json")
    assert r.returncode == 1
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert not s["ok"] and "no ToF depth frame" in s["reason"]


def test_the_mission_report_shows_the_survey(tmp_path):
    from groundstation.logs.report import build_report

    log = tmp_path / "mission.mcap"
    _write_log(log, with_estimates=True)
    res = build_report(log, tmp_path / "report.html")
    text = (tmp_path / "report.html").read_text()
    assert res and '<figure id="survey">' in text and "Shaft survey" in text
    plain = tmp_path / "no_tof.mcap"
    _write_log(plain, with_estimates=False, with_frames=False)
    build_report(plain, tmp_path / "plain.html")
    assert '<figure id="survey">' not in (tmp_path / "plain.html").read_text()
