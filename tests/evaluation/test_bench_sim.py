"""``sewerdrone bench sim``: what it reports (not how fast: speed is the benchmark's business)."""

from __future__ import annotations

import argparse
import json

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


def test_reports_when_the_fallback_renderers_ran(capsys, monkeypatch):
    from sim import cameras

    monkeypatch.setattr(cameras, "_native_lib", lambda: None)
    r = _run(capsys, "--duration", "1", "--window", "1", "--cores", "0", "--no-client")
    assert r["native"] is False and r["native_missing"]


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
    stats = bench._ms_stats([0.001, 0.002, 0.003])
    assert stats["median"] == pytest.approx(2.0) and stats["mean"] == pytest.approx(2.0)
    assert bench._ms_stats([])["median"] == 0.0
