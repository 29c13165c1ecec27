"""The mission report (plots present, numbers right) and the mission list."""

from __future__ import annotations

import base64
import math
import re

import pytest

from groundstation.logs.catalog import list_missions, summarize
from groundstation.logs.report import build_report
from evaluation.synth_logs import SynthParams
from sewerdrone.airframe import AIRFRAME


def test_report_has_every_plot_and_the_missions_numbers(mission_log, tmp_path):
    out = tmp_path / "report.html"
    res = build_report(mission_log.path, out)
    assert res, res.reason
    page = out.read_text()
    for plot in ("xy_path", "altitude", "descent_3d", "deviation_depth", "detection_rate", "latencies"):
        m = re.search(rf'<figure id="{plot}"><img alt="[^"]*" src="data:image/png;base64,([^"]+)"', page)
        assert m, plot
        png = base64.b64decode(m.group(1))
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000  # a real, non-empty image
    n = res.numbers
    p = mission_log.params
    assert n.duration_s == pytest.approx(p.duration_s, abs=0.6)
    assert n.shaft_axis_xy_m == pytest.approx(p.manhole_xy_m, abs=0.02)
    assert n.shaft_diameter_m == pytest.approx(p.manhole_diameter_m)
    assert n.safe_zone_radius_m == pytest.approx(p.manhole_diameter_m / 2 - AIRFRAME.radius_m)
    # The scripted descent wobbles by at most ~3 cm around the axis.
    assert 0.005 < n.max_lateral_deviation_m < 0.035 and n.rms_lateral_deviation_m <= n.max_lateral_deviation_m
    assert n.outside_safe_zone_s == 0.0
    assert n.collisions == 1
    assert n.deepest_z_m == pytest.approx(-(p.shaft_depth_m - 0.7), abs=0.05)
    states = [s for s, _a, _d in n.states]
    assert states[:3] == ["IDLE", "TAKEOFF", "SEARCH"] and "HOLD" in states and states[-1] == "AT_BOTTOM"
    assert n.tracking_frames == sum(1 for k, _p, _t in mission_log.items if k.endswith("camera/tracking/image"))
    assert n.frames_with_manhole > 0 and n.plans_ok > 0
    assert "Max lateral deviation in the descent" in page and "Collisions" in page


def test_report_of_a_log_without_vehicle_state_says_why(tmp_path):
    from groundstation.logs.writer import LogWriter
    from sewerdrone import messages as msg

    path = tmp_path / "empty.mcap"
    with LogWriter(path) as w:
        w.write_message("sewerdrone/d/log", msg.LogEvent(msg.Header(5), msg.LogLevel.INFO, "n", "e", "x"), receive_ns=5)
    res = build_report(path)
    assert not res and "no vehicle state" in res.reason


def test_report_cli_writes_beside_the_log(tmp_path, make_log, capsys):
    from sewerdrone.cli import main

    wl = make_log(tmp_path / "m1.mcap", SynthParams(duration_s=4.0))
    assert main(["report", str(wl.path)]) == 0
    assert (tmp_path / "m1.html").is_file()
    assert "max lateral deviation" in capsys.readouterr().out


def test_mission_list(tmp_path, make_log):
    a = make_log(tmp_path / "a.mcap", SynthParams(duration_s=3.0, start_ns=1_700_000_000_000_000_000))
    b = make_log(tmp_path / "b.mcap", SynthParams(duration_s=5.0, start_ns=1_700_000_100_000_000_000), finish=False)
    build_report(a.path)
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / "broken.mcap").write_bytes(b"nope")
    missions = list_missions(tmp_path)
    names = [s.name for s in missions]
    assert names[:2] == ["b", "a"]  # newest first
    sa = next(s for s in missions if s.name == "a")
    sb = next(s for s in missions if s.name == "b")
    assert sa.start_ns == 1_700_000_000_000_000_000 and sa.duration_s == pytest.approx(3.0, abs=0.6)
    assert sa.report_path == str(tmp_path / "a.html") and sa.finished and sa.size_bytes > 0
    assert sb.report_path is None and not sb.finished  # still being written (or cut)
    broken = next(s for s in missions if s.name == "broken")
    assert "not an MCAP file" in broken.reason
    with pytest.raises(ValueError, match="directory"):
        list_missions(tmp_path / "nope")
    assert summarize(a.path) == sa


def test_a_log_whose_clocks_disagree_by_years_still_reports_in_bounded_memory(tmp_path):
    """One message stamped three years after the rest (two clocks in one log) must not make the detection-rate
    plot allocate a bin per second of the span (it once took 17 GB)."""
    import resource

    from sewerdrone import messages as m

    from groundstation.logs.writer import LogWriter
    from evaluation.synth_logs import synthetic_mission

    import dataclasses

    path = tmp_path / "two-clocks.mcap"
    w = LogWriter(path)
    last, state = 0, None
    for k, msg, t in synthetic_mission(SynthParams(duration_s=4.0, seed=2)):
        w.write(k, m.encode(msg), receive_ns=t, msg=msg)
        last = max(last, t)
        if isinstance(msg, m.MissionState):
            state = (k, msg)
    far = last + 3 * 365 * 86400 * 10**9
    k, msg = state
    late = dataclasses.replace(msg, header=dataclasses.replace(msg.header, stamp_ns=far))
    w.write(k, m.encode(late), receive_ns=far, msg=late)
    w.close()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    res = build_report(path, tmp_path / "r.html")
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert res, res.reason
    assert res.numbers.duration_s > 3 * 365 * 86400 * 0.99
    assert grown_mb < 1500, grown_mb
