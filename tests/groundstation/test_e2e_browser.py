"""The whole system: simulator + onboard + ground station (``sewerdrone demo``), driven from the page
in a real headless Chromium like an operator would. Slow (about a minute)."""

from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import OPERATOR, free_port

ROOT = Path(__file__).resolve().parents[2]
SHOTS = ROOT / "artifacts" / "screenshots"

pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    pytest.mark.skipif(not os.path.exists("/usr/bin/chromium"), reason="needs Debian's chromium"),
    pytest.mark.skipif(any(importlib.util.find_spec(mod) is None for mod in ("sewerdrone.demo", "sim.cli", "onboard.cli")),
                       reason="needs the simulator and the onboard processes"),
]


def test_operator_flies_the_real_stack_from_the_page():
    import httpx
    from playwright.sync_api import sync_playwright

    port = free_port()
    base = f"http://127.0.0.1:{port}"
    SHOTS.parent.mkdir(parents=True, exist_ok=True)
    out = open(SHOTS.parent / "e2e_demo_output.txt", "w")
    proc = subprocess.Popen([sys.executable, "-m", "sewerdrone.cli", "demo", "--port", str(port), "--no-record"],
                            stdout=out, stderr=subprocess.STDOUT, start_new_session=True, cwd=str(ROOT),
                            env=dict(os.environ, SEWERDRONE_OPERATOR_TOKEN=OPERATOR))
    headers = {"Authorization": f"Bearer {OPERATOR}"}
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                r = httpx.get(f"{base}/api/drones/drone1/state", headers=headers, timeout=2)
                if r.status_code == 200 and (r.json().get("mission") or {}).get("state") == "IDLE":
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        else:
            pytest.fail("the demo did not come up (no IDLE mission state)")
        with sync_playwright() as p:
            b = p.chromium.launch(executable_path="/usr/bin/chromium",
                                  args=["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run"])
            page = b.new_page(viewport={"width": 1400, "height": 1500})
            page.set_default_timeout(30000)
            page.goto(f"{base}/?token={OPERATOR}&drone=drone1&3d=0")  # screenshots of a page with software WebGL wait long; the 3D view is measured open by the bench test below
            page.wait_for_function("window.gs.frames > 3")
            page.click("button[data-cmd=takeoff]")
            page.click("#modal-ok")
            page.wait_for_function("document.getElementById('last-ack').textContent.match(/^TAKEOFF (accepted|rejected)/)")
            assert "TAKEOFF accepted" in page.text_content("#last-ack")
            page.wait_for_function("window.gs.state && window.gs.state.mission && window.gs.state.mission.state === 'AWAIT_TARGET'",
                                   timeout=60000)
            page.wait_for_function("window.gs.lastOverlay && window.gs.lastOverlay.confirmed >= 1")
            SHOTS.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(SHOTS / "e2e_01_manhole_outlined.png"))
            page.click("#camera", position={"x": 30, "y": 470})
            page.wait_for_function("document.getElementById('target-status').textContent.match(/^(Rejected|Accepted)/)")
            assert page.text_content("#target-status").startswith("Rejected")
            stamp = page.evaluate("window.gs.lastOverlay.det_stamp")  # the detections the overlay shows
            det = httpx.get(f"{base}/api/drones/drone1/detections/{stamp}", headers=headers).json()
            mh = next(m for m in det["manholes"] if m["confirmed"])
            n = page.evaluate("window.gs.clicks.length")
            page.click("#camera", position={"x": mh["ellipse"]["cx_px"], "y": mh["ellipse"]["cy_px"]})
            page.wait_for_function(f"window.gs.clicks.length > {n}")
            assert page.evaluate("window.gs.clicks[window.gs.clicks.length - 1]")["accepted"], page.evaluate(
                "window.gs.clicks[window.gs.clicks.length - 1]")
            page.wait_for_function(f"window.gs.lastOverlay.selected === {mh['track_id']}")
            page.screenshot(path=str(SHOTS / "e2e_02_target_accepted.png"))
            page.keyboard.press("Escape")
            page.wait_for_function("document.getElementById('last-ack').textContent.match(/^ABORT (accepted|rejected)/)")
            assert "ABORT accepted" in page.text_content("#last-ack")
            b.close()
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
        out.close()
    # the demo prints one address to open (the page with the token), not one per process
    text = (SHOTS.parent / "e2e_demo_output.txt").read_text()
    urls = [line for line in text.splitlines() if "http://" in line or "https://" in line]
    assert len(urls) == 1 and f"?token={OPERATOR}" in urls[0], urls


def test_latency_bench_measures_the_real_stack_with_the_3d_view_open():
    """``sewerdrone bench latency`` end to end (on the ground, short): the figures exist and come from the
    real parts (capture stamps of the simulator, clicks answered by the mission's target queryable)."""
    from evaluation.bench_latency import measure

    res = measure(seconds=5.0, clicks=3, fly=False, timeout_s=240.0)
    for k in ("capture_to_drawn_p50_ms", "capture_to_drawn_p95_ms", "click_rtt_p50_ms", "click_rtt_p95_ms"):
        assert isinstance(res[k], float) and res[k] > 0, (k, res)
    assert res["three_d"] is True and res["frames_drawn"] > 0 and res["drawn_fps"] > 0
    assert res["clicks"] == 3 and all(r and r != "None" for r in res["click_replies"]), res["click_replies"]
    assert {"capture_to_drawn_p95_ms", "drawn_fps", "click_rtt_p95_ms", "three_d", "load_avg_1min"} <= set(res)
    # at an operator's pace every click reaches the drone, and its time is split into parts that add up
    assert res["clicks_rate_limited"] == 0 and res["click_replies"] == ["no ellipse here"], res["click_replies"]
    split = res["click_split_p95_ms"]
    assert set(split) == {"page", "transport", "ground_station", "drone"} and all(v >= 0 for v in split.values())
    assert split["drone"] > 0 and sum(split.values()) >= res["click_rtt_p50_ms"]
