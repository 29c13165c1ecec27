"""``sewerdrone bench sim``: what it reports (not how fast: speed is the benchmark's business)."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

pytest.importorskip("cv2")

from evaluation import bench_sim as bench  # noqa: E402


def _run(capsys, *argv: str) -> dict:
    parser = argparse.ArgumentParser()
    parser.add_argument("--json", action="store_true")
    bench.configure(parser)
    assert bench.run(parser.parse_args(["--json", *argv])) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1, "--json prints exactly one object on stdout"
    return json.loads(lines[0])


def test_reports_wall_and_cpu_real_time_factors_and_frame_cpu_times(capsys):
    r = _run(capsys, "--duration", "6", "--window", "2", "--cores", "0")
    assert r["windows"] == 3 and r["sim_seconds"] == pytest.approx(6.0, abs=0.02)
    assert r["real_time_factor"] > 0 and r["real_time_factor_cpu"] > 0
    assert 0 < r["cpu_seconds"] and 0 < r["cpu_share_of_wall"] <= 1.05
    # both cameras at their default rates, every frame timed
    assert r["tracking_frames"] == pytest.approx(180, abs=1) and r["tof_frames"] == pytest.approx(90, abs=1)
    for cam in ("tracking_cpu_ms", "tof_cpu_ms"):
        assert 0 < r[cam]["median"] <= r[cam]["p90"]
    # what was published is what a Zenoh peer would receive: images, infos and truth, encoded
    assert r["messages_published"] >= r["tracking_frames"] + r["tof_frames"]
    assert r["published_megabytes"] > 180 * 640 * 480 / 1e6 * 0.99
    # the client flies at its 20 Hz cadence: OFFBOARD reached and the vehicle climbed
    assert r["final_mode"] == "OFFBOARD"
    # the figure says which renderers produced it
    from sim.cameras import native_renderers

    assert r["native"] is native_renderers()
    assert (r["native_missing"] == "") is native_renderers()
    # figures from different machines compare: the CPU, its load, CPU seconds per simulated second
    assert r["cpu_model"] and r["cpu_count"] >= 1
    assert r["cpu_s_per_sim_s"] == pytest.approx(r["cpu_seconds"] / r["sim_seconds"], rel=0.02)
    assert r["load_avg"]["before"] is None or len(r["load_avg"]["before"]) == 3
    # the benchmark's own MAVLink client (a stand-in for the bridge, not product code) is timed apart
    c = r["client"]
    assert c["in_process"] is True and "OffboardClient" in c["what"] and 0 < c["cpu_s_per_sim_s"] < r["cpu_s_per_sim_s"]
    assert r["sim_cpu_s_per_sim_s"] + c["cpu_s_per_sim_s"] == pytest.approx(r["cpu_s_per_sim_s"], abs=2e-4)
    assert r["real_time_factor"] >= r["real_time_factor_with_client"] > 0
    assert r["real_time_factor_cpu"] >= r["real_time_factor_cpu_with_client"] > 0


def test_the_flight_goes_down_the_first_shaft_and_back(capsys):
    from sim import scenario

    s = scenario.default_scenario().shafts[0]
    c = bench.OffboardClient.__new__(bench.OffboardClient)  # the flight plan only: no connection
    c._pattern_start, c.shaft_xy = 0.0, (4.0, -0.05)
    square_s = c.LEG_S * 4
    zs = [c.target(t)[2] for t in np.arange(0.0, 60.0, 0.05)]
    xy_low = {c.target(t)[:2] for t in np.arange(0.0, 60.0, 0.05) if c.target(t)[2] < 0}
    assert min(zs) == pytest.approx(c.SHAFT_BOTTOM_M) and -s.depth_m < c.SHAFT_BOTTOM_M < 0
    assert xy_low == {(4.0, -0.05)}  # only on the shaft's axis below the street
    assert c.target(square_s - 0.1)[2] == 2.0 and c.target(0.5)[:2] == (0.0, 0.0)
    assert max(zs[-20:]) <= 2.0  # climbs back to 2 m


def test_a_real_run_descends_below_the_street_without_contact(capsys):
    r = _run(capsys, "--duration", "45", "--window", "5", "--cores", "0")
    assert r["min_z_m"] < -0.5 and r["windows_in_shaft"] >= 1 and r["collisions"] == 0
    assert r["real_time_factor_cpu_in_shaft"] > 0


def test_reports_when_the_fallback_renderers_ran(capsys, monkeypatch):
    from sim import cameras

    monkeypatch.setattr(cameras, "_native_lib", lambda: None)
    r = _run(capsys, "--duration", "1", "--window", "1", "--cores", "0", "--no-client")
    assert r["native"] is False and r["native_missing"]
    # without a client nothing is taken out
    assert r["client"]["in_process"] is False and r["client"]["cpu_s_per_sim_s"] == 0.0
    assert r["real_time_factor"] == r["real_time_factor_with_client"]


def test_bad_durations_are_refused(capsys):
    parser = argparse.ArgumentParser()
    parser.add_argument("--json", action="store_true")
    bench.configure(parser)
    assert bench.run(parser.parse_args(["--duration", "2", "--window", "5"])) == 2
    assert "--window" in capsys.readouterr().err


def test_cpu_timed_proxy_counts_every_frame():
    class Fake:
        def render(self, T):
            return None if T == "drop" else T

    p = bench._CpuTimed(Fake())
    assert p.render("a") == "a" and p.render("drop") is None
    assert len(p.cpu_s) == 2 and all(v >= 0 for v in p.cpu_s)

    class FakeOut:
        def render(self, T, *, out=None):
            return ("into", out)

    q = bench._CpuTimed(FakeOut())  # passes the runner's payload on to a renderer that draws into it
    assert q.render("a", out="buf") == ("into", "buf") and len(q.cpu_s) == 1
    stats = bench._ms_stats([0.001, 0.002, 0.003])
    assert stats["median"] == pytest.approx(2.0) and stats["mean"] == pytest.approx(2.0)
    assert bench._ms_stats([])["median"] == 0.0
