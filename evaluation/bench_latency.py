"""``sewerdrone bench latency``: the operator's page measured end to end through the real stack.

The whole system runs as in ``sewerdrone demo``: the simulator (world, cameras, PX4-like vehicle), the
onboard processes (MAVLink bridge, the real AAMED detector, descent, mission) and the ground station,
over Zenoh on loopback, and a real headless Chromium shows the page with the 3D view open (software
WebGL). The drone takes off and hovers while the operator looks at it (``--no-fly``: it stays on the
ground), then:

* **capture → drawn**: every frame the page draws reports the camera's capture stamp (the simulator
  stamps a frame when it renders it) and the time the page painted it (``window.gs.draws``);
* **drawn frames per second**: how many of the camera's frames the page drew, per second;
* **click → reply**: clicks on the camera's image go the whole way: page → ground station → Zenoh →
  the mission's own target queryable (which asks the detector) → back to the page
  (``window.gs.clicks``); clicks land on bare ground, so the mission is not sent anywhere. They come at
  an operator's quick pace (``--click-interval``, 0.6 s), within the ground station's rate limit, so each
  goes to the drone (``clicks_rate_limited`` counts any that did not).

Targets on a 2-core machine with everything running: capture → drawn p95 ≤ 150 ms, ≥ 20 frames/s
drawn with the 3D view open, click → reply p95 ≤ 100 ms. ``--json`` prints the figures
(``capture_to_drawn_p95_ms``, ``drawn_fps``, ``click_rtt_p95_ms``, ``three_d``, the load, ...).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import secrets
import socket
import sys
import tempfile
import time
from typing import Any

log = logging.getLogger(__name__)

CHROMIUM = "/usr/bin/chromium"
LAUNCH_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run"]
TARGET_CAPTURE_TO_DRAWN_P95_MS = 150.0
TARGET_DRAWN_FPS = 20.0
TARGET_CLICK_RTT_P95_MS = 100.0
DRONE = "bench"
#: Where the clicks land (CSS pixels of the 640 px wide camera canvas): the bottom corners, ground
#: right below and beside the drone, never a manhole.
CLICK_SPOTS = ((24.0, 462.0), (616.0, 462.0), (40.0, 440.0), (600.0, 440.0))
CLICK_INTERVAL_S = 0.6


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=10.0, help="how long to measure drawn frames (default 10)")
    parser.add_argument("--clicks", type=int, default=60, help="number of clicks to time (default 60)")
    parser.add_argument("--click-interval", type=float, default=CLICK_INTERVAL_S,
                        help=f"seconds from one click to the next (default {CLICK_INTERVAL_S}: a quick operator, "
                             "within the ground station's 2 targets a second, so every click reaches the drone)")
    parser.add_argument("--no-3d", action="store_true", help="measure with the 3D view closed (for comparison)")
    parser.add_argument("--no-fly", action="store_true", help="measure on the ground (no take-off)")
    parser.add_argument("--timeout", type=float, default=240.0, help="give up after this many seconds (default 240)")
    parser.add_argument("--chromium", default=CHROMIUM, help="Chromium executable (default /usr/bin/chromium)")


def _percentile(values: list[float], q: float) -> float | None:
    import numpy as np

    return None if not values else round(float(np.percentile(np.asarray(values, float), q)), 2)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _say(text: str) -> None:
    print(f"bench latency: {text}", file=sys.stderr, flush=True)


class _Api:
    def __init__(self, base: str, token: str) -> None:
        import httpx

        self.client = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=5.0)

    def state(self) -> dict[str, Any]:
        import httpx

        try:
            r = self.client.get(f"/api/drones/{DRONE}/state")
            return r.json() if r.status_code == 200 else {}
        except (httpx.HTTPError, ValueError):
            return {}

    def command(self, name: str) -> dict[str, Any]:
        r = self.client.post(f"/api/drones/{DRONE}/commands", json={"command": name})
        return r.json()

    def close(self) -> None:
        self.client.close()


def _mission(st: dict[str, Any]) -> str | None:
    return (st.get("mission") or {}).get("state")


def _wait(pred: Any, limit_s: float, what: str, deadline: float) -> None:
    end = min(deadline, time.monotonic() + limit_s)
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.5)
    raise RuntimeError(f"timed out waiting for {what}")


def measure(*, seconds: float = 10.0, clicks: int = 60, click_interval_s: float = CLICK_INTERVAL_S,
            three_d: bool = True, fly: bool = True,
            timeout_s: float = 240.0, chromium: str = CHROMIUM, browser: Any = None) -> dict[str, Any]:
    """Run the real stack and the page; returns the figures (see the module docstring).

    ``browser`` is an already launched Playwright (sync) Chromium to reuse (tests); by default one is
    launched from ``chromium``.
    """
    from playwright.sync_api import sync_playwright

    from sewerdrone.demo import start_processes, stop_processes

    if not os.path.exists(chromium) and browser is None:
        raise FileNotFoundError(f"chromium not found at {chromium} (apt-get install -y chromium)")
    deadline = time.monotonic() + timeout_s
    token = secrets.token_urlsafe(18)
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    tmp = tempfile.TemporaryDirectory(prefix="bench-latency-")
    args = argparse.Namespace(port=port, host="127.0.0.1", scenario=None, seed=None, algorithm="aamed",
                              drone_id=DRONE, log_dir=tmp.name, no_record=True, no_3d=not three_d)
    _say("starting the simulator, the onboard processes and the ground station…")
    procs, _url = start_processes(args, token)
    api = _Api(base, token)
    try:
        _wait(lambda: _mission(api.state()) == "IDLE", 90.0, "the mission to report IDLE", deadline)
        if fly:
            _say("taking off…")
            t_cmd = time.monotonic()
            while True:
                ack = api.command("takeoff")
                if ack.get("accepted"):
                    break
                if time.monotonic() - t_cmd > 60 or time.monotonic() > deadline:
                    raise RuntimeError(f"take-off refused: {ack.get('reason') or ack.get('detail')}")
                time.sleep(1.0)
            _wait(lambda: _mission(api.state()) in ("SEARCH", "AWAIT_TARGET"), 120.0, "the drone to reach its search height",
                  deadline)
            _say(f"hovering ({_mission(api.state())})")
        with contextlib.ExitStack() as stack:
            if browser is None:
                p = stack.enter_context(sync_playwright())
                b = p.chromium.launch(executable_path=chromium, args=LAUNCH_ARGS)
                stack.callback(b.close)
            else:
                b = browser
            ctx = b.new_context(viewport={"width": 1400, "height": 1900})  # camera and 3D view both on screen
            stack.callback(ctx.close)
            page = ctx.new_page()
            page.goto(f"{base}/?token={token}&drone={DRONE}&3d={'1' if three_d else '0'}")
            page.wait_for_function("window.gs && window.gs.frames > 10", timeout=60000)
            three_d_open = False
            if three_d:
                page.frame_locator("#scene3d").locator("canvas").first.wait_for(timeout=180000)
                scene_frame = next(f for f in page.frames if "/viser/" in f.url)
                scene_frame.wait_for_function("window.__budget3d && window.__budget3d.frames > 0", timeout=60000)
                # open = shown, loaded and on screen (an iframe scrolled away may not be drawn at all)
                three_d_open = bool(page.evaluate(
                    "(() => { const f = document.getElementById('scene3d'); const r = f.getBoundingClientRect();"
                    " return window.gs.show3d && !f.hidden && r.top >= 0 && r.bottom <= window.innerHeight; })()"))
            if three_d and not three_d_open:
                raise RuntimeError("the 3D view is not on screen (the page's layout changed?): its figures would not count")
            time.sleep(2.0)  # the page settles (first 3D frames, first detections)
            _say(f"measuring drawn frames for {seconds:.0f} s (3D view {'open' if three_d_open else 'closed'})…")
            page.evaluate("window.gs.draws = []")
            frames_3d = lambda: next((f.evaluate("window.__budget3d ? [window.__budget3d.frames, window.__budget3d.messages]"  # noqa: E731
                                                 " : [0, 0]") for f in page.frames if "/viser/" in f.url), [0, 0])
            b0 = frames_3d()
            st0 = api.state()
            t0_ms = time.time() * 1000.0
            time.sleep(seconds)
            t1_ms = time.time() * 1000.0
            draws = page.evaluate("window.gs.draws")
            b1 = frames_3d()
            st1 = api.state()
            lat = [d["drawn_ms"] - d["stamp_ms"] for d in draws if d["stamp_ms"] >= t0_ms and d["drawn_ms"] <= t1_ms]
            _say(f"timing {clicks} clicks through the mission's target queryable…")
            n0 = page.evaluate("window.gs.clicks.length")
            next_click = time.monotonic()
            for i in range(clicks):
                time.sleep(max(0.0, next_click - time.monotonic()))
                next_click = time.monotonic() + click_interval_s
                x, y = CLICK_SPOTS[i % len(CLICK_SPOTS)]
                page.click("#camera", position={"x": x, "y": y})
                page.wait_for_function(f"window.gs.clicks.length >= {n0 + i + 1}", timeout=15000)
            click_data = page.evaluate(f"window.gs.clicks.slice({n0})")
            timings = page.evaluate("performance.getEntriesByType('resource').filter((e) => e.name.includes('/targets'))"
                                    ".map((e) => ({start: e.startTime, end: e.responseEnd,"
                                    " app: (e.serverTiming.find((t) => t.name === 'app') || {}).duration}))")
            overlay = page.evaluate("window.gs.lastOverlay")
    finally:
        api.close()
        _say("stopping the stack…")
        stop_processes(procs)
        tmp.cleanup()
    rtts = [c["rtt_ms"] for c in click_data]
    split = _click_split(click_data, timings)
    reasons = sorted({str(c.get("reason")) for c in click_data})
    cam = (st1.get("streams") or {}).get("camera/tracking/image") or next(
        (v for k, v in (st1.get("streams") or {}).items() if k.endswith("tracking/image")), {})
    out = {
        "capture_to_drawn_p50_ms": _percentile(lat, 50),
        "capture_to_drawn_p95_ms": _percentile(lat, 95),
        "capture_to_drawn_max_ms": None if not lat else round(max(lat), 2),
        "drawn_fps": round(len(lat) / seconds, 2),
        "camera_fps_at_ground_station": cam.get("rate_hz"),
        "frames_drawn": len(lat),
        "click_rtt_p50_ms": _percentile(rtts, 50),
        "click_rtt_p95_ms": _percentile(rtts, 95),
        "clicks": len(rtts),
        "click_interval_s": click_interval_s,
        "clicks_rate_limited": sum(1 for c in click_data if c.get("status") == 429),  # answered without the drone
        "click_replies": reasons[:4],
        # where a click's time went (p95 of each part): the page (before the request left and after the
        # reply came), the transport, the ground station (its Server-Timing less the drone's part), the drone
        "click_split_p95_ms": {k: _percentile(v, 95) for k, v in split.items()},
        "three_d": three_d_open,
        "three_d_frames_per_s": round((b1[0] - b0[0]) / seconds, 2),
        "three_d_messages_per_s": round((b1[1] - b0[1]) / seconds, 2),  # scene messages the 3D view applied
        "mission_state": _mission(st1) or _mission(st0),
        "detector_overlay": overlay,
        "target_capture_to_drawn_p95_ms": TARGET_CAPTURE_TO_DRAWN_P95_MS,
        "target_drawn_fps": TARGET_DRAWN_FPS,
        "target_click_rtt_p95_ms": TARGET_CLICK_RTT_P95_MS,
        "cpus": os.cpu_count(),
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    out["meets_targets"] = bool(
        out["capture_to_drawn_p95_ms"] is not None and out["capture_to_drawn_p95_ms"] <= TARGET_CAPTURE_TO_DRAWN_P95_MS
        and out["drawn_fps"] >= TARGET_DRAWN_FPS
        and out["click_rtt_p95_ms"] is not None and out["click_rtt_p95_ms"] <= TARGET_CLICK_RTT_P95_MS)
    return out


def _click_split(clicks: list[dict[str, Any]], timings: list[dict[str, float]]) -> dict[str, list[float]]:
    """Each click's round trip cut in four with the page's resource timing of its request: the page's
    own share, the transport (the browser's network process and the sockets: the HTTP exchange less the
    ground station's ``Server-Timing``), the ground station's (its ``Server-Timing`` less the drone's part,
    which it reports as ``rtt_ms``) and the drone's. Clicks are sequential, so the k-th request entry at or after
    a click's start is its own."""
    out: dict[str, list[float]] = {"page": [], "transport": [], "ground_station": [], "drone": []}
    entries = sorted(timings, key=lambda e: e["start"])
    j = 0
    for c in clicks:
        start = c.get("start_ms")
        if start is None:
            continue
        while j < len(entries) and entries[j]["start"] < start - 1.0:
            j += 1
        if j >= len(entries):
            break
        e = entries[j]
        j += 1
        http = e["end"] - e["start"]
        drone = float(c.get("drone_ms") or 0.0)
        app = e.get("app")
        app = http if app is None else min(float(app), http)  # no Server-Timing: all of it counts as the station's
        out["page"].append(c["rtt_ms"] - http)
        out["transport"].append(http - app)
        out["ground_station"].append(max(0.0, app - drone))
        out["drone"].append(drone)
    return out


def run(args: argparse.Namespace) -> int:
    if args.seconds <= 0 or args.clicks < 1 or args.timeout <= 0 or not 0 <= args.click_interval <= 10:
        print("bench latency: --seconds and --timeout must be positive, --clicks ≥ 1, --click-interval within [0, 10] s",
              file=sys.stderr)
        return 2
    try:
        res = measure(seconds=args.seconds, clicks=args.clicks, click_interval_s=args.click_interval,
                      three_d=not args.no_3d, fly=not args.no_fly,
                      timeout_s=args.timeout, chromium=args.chromium)
    except (FileNotFoundError, RuntimeError) as exc:
        print(f"bench latency: {exc}", file=sys.stderr)
        return 1
    if getattr(args, "json", False):
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:32s} {v}")
    return 0
