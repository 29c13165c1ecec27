"""``sewerdrone bench latency``: camera frame published onboard → drawn in the browser, and click →
reply shown in the browser, on one machine, over real Zenoh, with the real app in a real headless
Chromium.

A drone stand-in runs in its own process: it publishes 640×480 tracking frames at 30 Hz (fisheye
camera info when the simulator is installed, so the ground station undistorts as in the product),
each stamped with its publish time, plus Detections of the same stamp, and answers TargetRequests
from a queryable. The page reports each frame's draw time through its JS hook (``window.gs.draws``)
and each click's round trip (``window.gs.clicks``). Targets: frame p95 ≤ 100 ms, click p95 ≤ 50 ms.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import subprocess
import sys
import time
from typing import Any

log = logging.getLogger(__name__)

CHROMIUM = "/usr/bin/chromium"
TARGET_FRAME_P95_MS = 100.0
TARGET_CLICK_P95_MS = 50.0
ELLIPSE = (320.0, 300.0, 70.0, 45.0)  # cx, cy, a, b of the manhole in the undistorted image


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=10.0, help="how long to stream frames (default 10)")
    parser.add_argument("--rate", type=float, default=30.0, help="frame rate in Hz (default 30)")
    parser.add_argument("--clicks", type=int, default=60, help="number of clicks to time (default 60)")
    parser.add_argument("--chromium", default=CHROMIUM, help="Chromium executable (default /usr/bin/chromium)")


def _percentile(values: list[float], q: float) -> float | None:
    import numpy as np

    return None if not values else round(float(np.percentile(np.asarray(values, float), q)), 2)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---------------------------------------------------------------------------------------------
# The drone stand-in (its own process)
# ---------------------------------------------------------------------------------------------


def _drone_main(connect: str, rate_hz: float) -> int:
    """Publish frames + detections at ``rate_hz``; answer target requests. Stops when stdin closes."""
    import threading

    import numpy as np

    from sewerdrone import messages as m
    from sewerdrone.link import ZenohLink
    from sewerdrone.settings import LinkSettings

    link = ZenohLink(LinkSettings(listen=("tcp/127.0.0.1:0",), connect=(connect,)))
    drone = "bench"
    try:
        from sim.cameras import tracking_camera_info

        info = tracking_camera_info()
    except ImportError:
        from sewerdrone.geometry import camera_mount_transform, intrinsics_matrix

        K = intrinsics_matrix(300.0, 300.0, 319.5, 239.5)
        info = m.CameraInfo(m.Header(0), "tracking", 640, 480, tuple(K.ravel()), (), m.DistortionModel.NONE,
                            tuple(camera_mount_transform((0.1, 0, 0), 0.785).ravel()), 30.0)
    rng = np.random.default_rng(0)
    frames = [np.clip(110 + 25 * rng.standard_normal((480, 640)), 0, 255).astype(np.uint8) for _ in range(4)]
    cx, cy, a, b = ELLIPSE
    for f in frames:
        yy, xx = np.mgrid[0:480, 0:640]
        f[((xx - cx) / a) ** 2 + ((yy - cy) / b) ** 2 <= 1] = 20
    ell = m.Ellipse(cx, cy, a, b, 0.0, 0.9)
    mh = m.Manhole(1, ell, (4.0, 0.0, 0.0), (cx, cy), 0.6, 0.9, True, 10)

    def on_target(_k: str, req: Any) -> Any:
        ok = req.pixel_uv is not None and ((req.pixel_uv[0] - cx) / a) ** 2 + ((req.pixel_uv[1] - cy) / b) ** 2 <= 1
        if ok:
            return m.TargetReply(req.request_id, True, "ok", 1, (4.0, 0.0, 0.0))
        return m.TargetReply(req.request_id, False, "no manhole there")

    token = link.declare_token(m.key(drone, "alive/onboard"))
    q = link.declare_queryable(m.key(drone, m.Keys.TARGET), on_target)
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    print("READY", flush=True)
    period, seq, t_next = 1.0 / rate_hz, 0, time.monotonic()
    link.publish(m.key(drone, m.Keys.TRACKING_INFO), info)
    while not stop.is_set():
        seq += 1
        stamp = time.time_ns()  # the publish time, embedded as the frame's stamp
        link.publish(m.key(drone, m.Keys.TRACKING_IMAGE),
                     m.image_from_array(frames[seq % 4], stamp_ns=stamp, camera="tracking", seq=seq), video=True)
        link.publish(m.key(drone, m.Keys.DETECTIONS), m.Detections(m.Header(stamp, seq=seq), "bench", (ell,), (mh,)))
        if seq % 30 == 0:
            link.publish(m.key(drone, m.Keys.TRACKING_INFO), info)
        t_next += period
        stop.wait(max(0.0, t_next - time.monotonic()))
    q.close()
    token.close()
    link.close()
    return 0


# ---------------------------------------------------------------------------------------------
# The benchmark
# ---------------------------------------------------------------------------------------------


def measure(*, seconds: float = 10.0, rate_hz: float = 30.0, clicks: int = 60, chromium: str = CHROMIUM,
            browser: Any = None) -> dict[str, Any]:
    """Run the benchmark; returns the figures (see the module docstring).

    ``browser`` is an already launched Playwright (sync) Chromium to reuse (tests); by default one is
    launched from ``chromium``.
    """
    from playwright.sync_api import sync_playwright

    from groundstation.server import GroundStationServer
    from groundstation.settings import GroundStationSettings
    from sewerdrone.link import ZenohLink, wait_for
    from sewerdrone.settings import LinkSettings

    if not os.path.exists(chromium):
        raise FileNotFoundError(f"chromium not found at {chromium} (apt-get install -y chromium)")
    zport = _free_port()
    link = ZenohLink(LinkSettings(listen=(f"tcp/127.0.0.1:{zport}",), connect=()))
    proc = subprocess.Popen([sys.executable, "-c", f"from evaluation.bench_latency import _drone_main; "
                             f"raise SystemExit(_drone_main('tcp/127.0.0.1:{zport}', {float(rate_hz)!r}))"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        if not proc.stdout.readline().startswith("READY"):
            raise RuntimeError("the drone stand-in did not start")
        settings = GroundStationSettings(port=0, enable_3d=False, drone_ids=("bench",))
        with GroundStationServer(settings, link=link) as gs:
            if not wait_for(lambda: gs.app.state.gs.state.latest_frame("bench") is not None, 15.0):
                raise RuntimeError("no frame reached the ground station")
            with contextlib.ExitStack() as stack:
                if browser is None:
                    p = stack.enter_context(sync_playwright())
                    b = p.chromium.launch(executable_path=chromium, args=[
                        "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run"])
                    stack.callback(b.close)
                else:
                    b = browser
                page = b.new_page(viewport={"width": 1400, "height": 1000})
                stack.callback(page.close)
                page.goto(gs.url + "&drone=bench")
                page.wait_for_function("window.gs && window.gs.frames > 10", timeout=20000)
                print(f"streaming {seconds:.0f} s at {rate_hz:.0f} Hz…", file=sys.stderr)
                page.evaluate("window.gs.draws = []")
                t0_ms = time.time() * 1000.0
                time.sleep(seconds)
                draws = page.evaluate("window.gs.draws")
                lat = [d["drawn_ms"] - d["stamp_ms"] for d in draws if d["stamp_ms"] >= t0_ms]
                print(f"timing {clicks} clicks…", file=sys.stderr)
                cx, cy, _, _ = ELLIPSE
                for i in range(clicks):
                    page.click("#camera", position={"x": cx + (i % 5) - 2, "y": cy + (i % 3) - 1})
                    page.wait_for_function(f"window.gs.clicks.length >= {i + 1}", timeout=10000)
                click_data = page.evaluate("window.gs.clicks")
    finally:
        try:
            proc.stdin.close()
            proc.wait(timeout=5)
        except (subprocess.TimeoutExpired, OSError):
            proc.kill()
        link.close()
    rtts = [c["rtt_ms"] for c in click_data]
    expected = seconds * rate_hz
    out = {
        "frame_p50_ms": _percentile(lat, 50),
        "frame_p95_ms": _percentile(lat, 95),
        "frame_max_ms": None if not lat else round(max(lat), 2),
        "frames_drawn": len(lat),
        "frames_expected": int(expected),
        "frames_drawn_fraction": round(len(lat) / expected, 3) if expected else None,
        "click_rtt_p50_ms": _percentile(rtts, 50),
        "click_rtt_p95_ms": _percentile(rtts, 95),
        "clicks": len(rtts),
        "clicks_accepted": sum(1 for c in click_data if c["accepted"]),
        "rate_hz": rate_hz,
        "target_frame_p95_ms": TARGET_FRAME_P95_MS,
        "target_click_rtt_p95_ms": TARGET_CLICK_P95_MS,
        "cpus": os.cpu_count(),
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    out["meets_targets"] = bool(out["frame_p95_ms"] is not None and out["frame_p95_ms"] <= TARGET_FRAME_P95_MS
                                and out["click_rtt_p95_ms"] is not None and out["click_rtt_p95_ms"] <= TARGET_CLICK_P95_MS)
    return out


def run(args: argparse.Namespace) -> int:
    if args.seconds <= 0 or args.rate <= 0 or args.rate > 120 or args.clicks < 1:
        print("bench latency: --seconds and --rate must be positive (rate ≤ 120), --clicks ≥ 1", file=sys.stderr)
        return 2
    try:
        res = measure(seconds=args.seconds, rate_hz=args.rate, clicks=args.clicks, chromium=args.chromium)
    except (FileNotFoundError, RuntimeError) as exc:
        print(f"bench latency: {exc}", file=sys.stderr)
        return 1
    if getattr(args, "json", False):
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:28s} {v}")
    return 0
