"""The soak bench: its memory estimates and bookkeeping, and a short run of the whole system."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from evaluation import soak

ROOT = Path(__file__).resolve().parents[2]


# -- growth estimate ------------------------------------------------------------------------


def test_growth_is_zero_for_flat_memory_and_ignores_the_warm_up():
    times = [float(t) for t in range(-20, 100)]
    # a big start-up climb before t = 10 s, then flat
    rss = [50_000.0 + 1000.0 * (t + 20) if t < 10 else 80_000.0 for t in times]
    g = soak.rss_growth(times, rss, warmup_s=10.0)
    assert g
    assert g.pct == pytest.approx(0.0)
    assert g.start_kb == g.end_kb == 80_000.0
    assert g.samples == 90


def test_growth_of_a_linear_leak_is_measured_between_the_median_windows():
    times = [float(t) for t in range(0, 121)]
    rss = [100_000.0 + 100.0 * t for t in times]  # +12 % over 120 s
    g = soak.rss_growth(times, rss, warmup_s=0.0, window=11)
    # medians of t = 0..10 (t = 5) and t = 110..120 (t = 115): 110 s of leak
    assert g.start_kb == pytest.approx(100_500.0)
    assert g.end_kb == pytest.approx(111_500.0)
    assert g.pct == pytest.approx(100.0 * 11_000.0 / 100_500.0)
    assert g.peak_kb == 112_000.0


def test_growth_is_robust_to_a_single_spike_and_to_unreadable_samples():
    times = [float(t) for t in range(60)]
    rss: list[float | None] = [100_000.0] * 60
    rss[-2] = 500_000.0     # one transient spike in the last window
    rss[3] = None           # the process could not be read once
    g = soak.rss_growth(times, rss, warmup_s=0.0, window=10)
    assert g.pct == pytest.approx(0.0)
    assert g.peak_kb == 500_000.0
    assert g.samples == 59


def test_growth_without_enough_samples_is_falsy_with_a_reason():
    g = soak.rss_growth([0.0, 1.0, 2.0], [1.0, 2.0, 3.0], warmup_s=2.0)
    assert not g
    assert "1 sample" in g.reason and "warm-up" in g.reason


def test_growth_rejects_bad_arguments_by_name():
    with pytest.raises(ValueError, match="times_s and rss_kb"):
        soak.rss_growth([0.0, 1.0], [1.0], warmup_s=0.0)
    with pytest.raises(ValueError, match="window"):
        soak.rss_growth([0.0, 1.0], [1.0, 1.0], warmup_s=0.0, window=0)


# -- /proc readers --------------------------------------------------------------------------


def test_process_tree_and_rss_of_a_real_child():
    child = subprocess.Popen([sys.executable, "-c", "import time; x = b'x' * (64 << 20); time.sleep(30)"])
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and (soak.vm_rss_kb(child.pid) or 0) < 64 * 1024:
            time.sleep(0.05)
        tree = soak.descendants(os.getpid())
        assert os.getpid() in tree and child.pid in tree
        assert soak.descendants(child.pid) == [child.pid]
        rss = soak.vm_rss_kb(child.pid)
        assert rss is not None and rss >= 64 * 1024
        assert soak.tree_rss_kb([child.pid, os.getpid()]) >= rss + soak.vm_rss_kb(os.getpid()) - 1024
        pss = soak.pss_kb(child.pid)
        assert pss is not None and 0 < pss <= rss
        assert child.pid not in soak.browser_pids(os.getpid())   # a python, not a chromium
    finally:
        child.kill()
        child.wait()
    assert soak.vm_rss_kb(child.pid) is None
    assert soak.tree_rss_kb([child.pid]) is None


def test_descendants_from_a_given_parent_map():
    ppids = {1: 0, 10: 1, 11: 10, 12: 10, 13: 12, 20: 1}
    assert sorted(soak.descendants(10, ppids)) == [10, 11, 12, 13]
    assert soak.descendants(99, ppids) == [99]


# -- commands -------------------------------------------------------------------------------


def test_hover_commands_alternate_hold_and_resume_and_never_leave_a_state_without_one():
    assert soak._hover_command("AWAIT_TARGET") == "hold"
    assert soak._hover_command("SEARCH") == "hold"
    assert soak._hover_command("HOLD") == "resume"
    for st in ("TAKEOFF", "FAILSAFE", "LAND", None):
        assert soak._hover_command(st) == "start_descent"


def test_hover_takes_off_again_only_with_battery_for_a_flight():
    assert soak._hover_command("LANDED", 80.0) == "takeoff"
    assert soak._hover_command("IDLE", 50.0, min_takeoff_battery_pct=50.0) == "takeoff"
    # low or unknown battery: a command the drone must reject with an ack instead
    assert soak._hover_command("LANDED", 19.0) == "hold"
    assert soak._hover_command("IDLE", None) == "hold"
    assert soak._battery_pct({"vehicle": {"battery_pct": 42}}) == 42.0
    assert soak._battery_pct({"vehicle": None}) is None
    assert soak._mission_state({"mission": {"state": "HOLD"}}) == "HOLD"
    assert soak._mission_state(None) is None


def test_a_command_counts_as_lost_unless_the_drone_acked_it():
    c = soak._Commands()
    c.record("hold", {"delivered": True, "accepted": True, "rtt_ms": 12.0})
    c.record("takeoff", {"delivered": True, "accepted": False, "reason": "already flying", "rtt_ms": 8.0})
    c.record("resume", {"delivered": False, "accepted": False, "reason": "no reply from drone1 within 2.0 s"})
    c.record("hold", None, "HTTP 500: boom")
    assert (c.sent, c.acked, c.accepted, c.rejected, c.lost) == (4, 2, 1, 1, 2)
    assert c.rtt_ms == [12.0, 8.0]
    assert c.lost_reasons == ["resume: no reply from drone1 within 2.0 s", "hold: HTTP 500: boom"]


# -- the whole system -----------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.browser
@pytest.mark.skipif(not os.path.exists(soak.CHROMIUM), reason="needs Debian's chromium")
@pytest.mark.skipif(any(importlib.util.find_spec(mod) is None for mod in ("sim.cli", "onboard.cli", "groundstation.cli")),
                    reason="needs the simulator, the onboard processes and the ground station")
def test_short_soak_of_the_whole_system(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "sewerdrone.cli", "bench", "soak", "--minutes", "0.4", "--command-period-s", "1", "--json",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=240, cwd=str(ROOT))
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)
    for key in ("rss_growth_pct", "commands_lost", "commands_sent", "minutes", "per_process", "frames_drawn"):
        assert key in result
    assert set(result["per_process"]) == set(soak.PROCESS_NAMES)
    for name, fig in result["per_process"].items():
        assert fig["start_mb"] > 10, name
        assert fig["growth_pct"] is not None, name
    assert result["rss_growth_pct"] is not None
    assert result["commands_sent"] >= 8
    assert result["commands_lost"] == 0, result["lost_reasons"]
    assert result["commands_acked"] == result["commands_sent"]
    assert "HOLD" in result["states_seen"]
    assert result["frames_drawn"] > 0
    assert result["process_exits"] == []
    assert (tmp_path / "soak_rss.png").stat().st_size > 1000
    assert (tmp_path / "soak_rss.csv").read_text().count("\n") >= 10
    assert json.loads((tmp_path / "soak.json").read_text())["commands_sent"] == result["commands_sent"]
    assert "[soak soak" in proc.stderr   # progress lines on stderr
