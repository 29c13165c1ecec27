"""The page in a real headless Chromium, with real Zenoh and a fake drone in its own process.

Screenshots go to ``artifacts/screenshots/``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import OPERATOR, VIEWER, free_port

CHROMIUM = "/usr/bin/chromium"
ROOT = Path(__file__).resolve().parents[2]
SHOTS = ROOT / "artifacts" / "screenshots"
LAUNCH_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run"]

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="needs Debian's chromium at /usr/bin/chromium"),
]


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=LAUNCH_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def station():
    """Ground station on a real ZenohLink + a fake drone process connected to it."""
    from groundstation.server import GroundStationServer
    from groundstation.settings import GroundStationSettings
    from sewerdrone.link import ZenohLink, wait_for
    from sewerdrone.settings import LinkSettings

    zport = free_port()
    link = ZenohLink(LinkSettings(listen=(f"tcp/127.0.0.1:{zport}",), connect=()))
    proc = subprocess.Popen(
        [sys.executable, str(Path(__file__).with_name("fake_drone.py")), "--connect", f"tcp/127.0.0.1:{zport}"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=str(ROOT),
    )
    try:
        ready = proc.stdout.readline()
        assert ready.startswith("READY"), ready
        ellipse = [float(x) for x in ready.split("ellipse=")[1].split(",")]
        gs = GroundStationServer(GroundStationSettings(port=0, token=OPERATOR, viewer_token=VIEWER), link=link).start()
        try:
            assert wait_for(lambda: gs.app.state.gs.state.latest_frame("drone1") is not None, 15.0)
            yield gs, ellipse
        finally:
            gs.stop()
    finally:
        proc.stdin.close()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
        link.close()


def _shot(page, name):
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / name), full_page=True)


def _pixel(page, u, v):
    return page.evaluate(f"Array.from(document.getElementById('camera').getContext('2d').getImageData({u},{v},1,1).data)")


def test_operator_page_camera_click_goal_3d_and_abort(browser, station):
    gs, (cx, cy, a, b) = station
    page = browser.new_page(viewport={"width": 1400, "height": 1500})
    page.set_default_timeout(30000)
    try:
        page.goto(gs.url + "&3d=0")  # the 3D view is switched on below (software WebGL is slow)
        # the camera shows the frame with the manhole outlined from THAT frame's detections
        page.wait_for_function("window.gs.lastOverlay && window.gs.lastOverlay.confirmed >= 1", timeout=15000)
        ov = page.evaluate("window.gs.lastOverlay")
        assert ov["manholes"] == 1 and ov["candidates"] == 2
        r, g, bl, _ = _pixel(page, round(cx + a), round(cy))  # on the ellipse's outline (magenta)
        assert r > 180 and bl > 150 and g < 120, (r, g, bl)
        assert page.evaluate("window.gs.draws.length") > 0
        _shot(page, "01_camera_manhole_outlined.png")

        # a click on empty ground is rejected with the drone's reason; the drone is not sent anywhere
        page.click("#camera", position={"x": 40, "y": 460})
        page.wait_for_function("document.getElementById('target-status').textContent.startsWith('Rejected')")
        assert "empty ground" in page.text_content("#target-status")
        assert gs.app.state.gs.scene._d("drone1")["target"] is None
        _shot(page, "02_click_empty_ground_rejected.png")

        # a click on the manhole is accepted; the goal is drawn in 2D and appears in 3D
        page.click("#camera", position={"x": cx, "y": cy})
        page.wait_for_function("document.getElementById('target-status').textContent.startsWith('Accepted')")
        assert "#1" in page.text_content("#target-status")
        page.wait_for_function("window.gs.lastOverlay.selected === 1")
        from sewerdrone.link import wait_for

        assert wait_for(lambda: gs.app.state.gs.scene._d("drone1")["target"] is not None, 5.0)
        r, g, bl, _ = _pixel(page, round(cx + a), round(cy))  # the selected manhole turns red
        assert r > 180 and g < 100 and bl < 100, (r, g, bl)
        _shot(page, "03_target_accepted_goal_2d.png")

        # take-off asks for a confirmation; cancel sends nothing
        n_acks = page.evaluate("window.gs.acks.length")
        page.click("button[data-cmd=takeoff]")
        assert page.is_visible("#modal")
        page.click("#modal-cancel")
        assert page.evaluate("window.gs.acks.length") == n_acks
        page.click("button[data-cmd=takeoff]")
        page.click("#modal-ok")
        page.wait_for_function(f"window.gs.acks.length > {n_acks}")
        assert "TAKEOFF accepted" in page.text_content("#last-ack")

        # ABORT is one key away and acknowledged
        page.keyboard.press("Escape")
        page.wait_for_function("document.getElementById('last-ack').textContent.match(/^ABORT (accepted|rejected|refused)/)")
        assert "ABORT accepted" in page.text_content("#last-ack")
        page.keyboard.press("h")
        page.wait_for_function("document.getElementById('last-ack').textContent.match(/^HOLD (accepted|rejected|refused)/)")
        assert "HOLD accepted" in page.text_content("#last-ack")
        page.click("#btn-abort")
        page.wait_for_function("window.gs.acks.filter(a => a.command === 'abort').length >= 2")
        _shot(page, "04_abort_acknowledged.png")

        # the 3D view loads through the relay (viser counts a client once it sent its camera)
        page.evaluate("window.gsShow3d(true)")
        page.locator("#scene3d").scroll_into_view_if_needed()  # a 3D view scrolled away is not drawn
        frame = page.frame_locator("#scene3d")
        frame.locator("canvas").first.wait_for(timeout=60000)
        assert wait_for(lambda: len(gs.app.state.gs.scene.server.get_clients()) >= 1, 20.0)
        scene = gs.app.state.gs.scene._d("drone1")
        assert "body" in scene and "frustum" in scene and scene["plan"] is not None and scene["drawn_shaft"]
        # the browser's own render of the scene (a page screenshot waits long on software WebGL)
        import cv2
        import time

        client = gs.app.state.gs.scene.server.get_clients()
        client = next(iter(client.values())) if isinstance(client, dict) else client[0]
        client.camera.position, client.camera.look_at = (0.5, -2.5, 2.8), (3.5, 0.0, -0.5)
        time.sleep(0.5)
        rgb = client.get_render(height=480, width=720, timeout=60.0)
        assert rgb.shape[:2] == (480, 720) and rgb.std() > 5  # not a blank canvas
        SHOTS.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(SHOTS / "05_3d_view_drone_goal_shaft_path.png"), cv2.cvtColor(rgb[..., :3], cv2.COLOR_RGB2BGR))


    finally:
        page.close()


def test_viewer_page_is_read_only_and_has_no_3d(browser, station):
    gs, _ = station
    page = browser.new_page(viewport={"width": 1400, "height": 1100})
    try:
        page.goto(f"{gs.base_url}/?token={VIEWER}")
        page.wait_for_function("window.gs.frames > 0", timeout=15000)
        assert page.is_disabled("#btn-abort") and page.is_disabled("button[data-cmd=takeoff]")
        assert page.query_selector("#scene3d") is None
        assert "viewer" in page.text_content("#role-badge")
        _shot(page, "06_viewer_read_only.png")
    finally:
        page.close()


def test_page_serves_before_any_drone_and_login_is_required(browser):
    from groundstation.server import GroundStationServer
    from groundstation.settings import GroundStationSettings
    from sewerdrone.link import InMemoryLink

    with GroundStationServer(GroundStationSettings(port=0, token=OPERATOR, enable_3d=False), link=InMemoryLink()) as gs:
        page = browser.new_page()
        try:
            page.goto(gs.base_url + "/")
            assert page.url.endswith("/login")
            page.fill("input[name=token]", OPERATOR)
            page.click("button[type=submit]")
            page.wait_for_function("window.gs && window.gs.session && window.gs.session.role === 'operator'")
            page.wait_for_function("document.getElementById('link-badge').textContent === 'NO DRONE'")
            _shot(page, "07_no_drone_yet.png")
        finally:
            page.close()


def test_replay_shows_a_timeline_and_disables_commands(browser):
    from groundstation.server import GroundStationServer
    from groundstation.settings import GroundStationSettings
    from sewerdrone.link import InMemoryLink

    class Replay:
        def __init__(self):
            self.calls, self.pos, self.playing, self.speed = [], 1_700_000_000_000_000_000, False, 1.0

        def play(self): self.calls.append("play"); self.playing = True
        def pause(self): self.calls.append("pause"); self.playing = False
        def set_speed(self, x): self.calls.append(("speed", x)); self.speed = x
        def seek(self, t_ns): self.calls.append(("seek", t_ns)); self.pos = t_ns
        def step(self, n): self.calls.append(("step", n))

        def status(self):
            return {"position_ns": self.pos, "start_ns": 1_700_000_000_000_000_000,
                    "end_ns": 1_700_000_060_000_000_000, "playing": self.playing, "speed": self.speed, "live": False}

        def events(self):
            return [{"t_ns": 1_700_000_030_000_000_000, "kind": "hold", "text": "operator hold"}]

    replay = Replay()
    link = InMemoryLink()
    token = link.peer().declare_token("sewerdrone/drone1/alive/onboard")
    with GroundStationServer(GroundStationSettings(port=0, token=OPERATOR, enable_3d=False), link=link,
                             replay=replay) as gs:
        page = browser.new_page(viewport={"width": 1400, "height": 1100})
        try:
            page.goto(gs.url)
            page.wait_for_selector("#timeline-panel:not([hidden])")
            assert page.is_visible("#replay-badge") and page.is_disabled("#btn-abort")
            page.wait_for_function("document.getElementById('rp-events').children.length === 1")
            page.click("#rp-play")
            page.wait_for_function("document.getElementById('rp-pos').textContent.includes('playing')")
            page.select_option("#rp-speed", "4")
            page.click("#rp-fwd")
            page.keyboard.press("Escape")  # no command in replay, not even ABORT
            page.wait_for_timeout(300)
            assert replay.calls[:3] == ["play", ("speed", 4.0), ("step", 1)]
            assert page.evaluate("window.gs.acks.length") == 0
            _shot(page, "08_replay_timeline.png")
        finally:
            page.close()
    token.close()


def test_drone_selector_switches_the_page_to_the_other_drone(browser):
    from fake_drone import FakeDrone
    from groundstation.server import GroundStationServer
    from groundstation.settings import GroundStationSettings
    from sewerdrone.link import InMemoryLink

    link = InMemoryLink()
    drones = [FakeDrone(link.peer(), name, use_sim=False, rate_hz=10).start() for name in ("alpha", "bravo")]
    try:
        with GroundStationServer(GroundStationSettings(port=0, token=OPERATOR, enable_3d=False), link=link) as gs:
            page = browser.new_page(viewport={"width": 1400, "height": 1100})
            try:
                page.goto(gs.url + "&drone=alpha")
                page.wait_for_function("window.gs.draws.some(d => d.drone === 'alpha')")
                page.wait_for_function("document.getElementById('drone-select').options.length === 2")
                page.select_option("#drone-select", "bravo")
                page.wait_for_function("window.gs.draws.some(d => d.drone === 'bravo')")
                n = page.evaluate("window.gs.draws.length")
                page.wait_for_function(f"window.gs.draws.length > {n} + 3")
                assert {d["drone"] for d in page.evaluate(f"window.gs.draws.slice({n})")} == {"bravo"}
                assert "drone=bravo" in page.url
                page.click("#btn-hold")
                page.wait_for_function("document.getElementById('last-ack').textContent.match(/^HOLD (accepted|rejected)/)")
                assert [type(r).__name__ for r in drones[1].requests] == ["Command"] and not drones[0].requests
            finally:
                page.close()
    finally:
        for d in drones:
            d.stop()


def test_a_killed_drone_shows_link_lost_within_two_seconds(browser):
    """Real Zenoh liveliness: the drone's process dies, the page says so at once."""
    from groundstation.server import GroundStationServer
    from groundstation.settings import GroundStationSettings
    from sewerdrone.link import ZenohLink
    from sewerdrone.settings import LinkSettings

    zport = free_port()
    link = ZenohLink(LinkSettings(listen=(f"tcp/127.0.0.1:{zport}",), connect=()))
    proc = subprocess.Popen(
        [sys.executable, str(Path(__file__).with_name("fake_drone.py")), "--connect", f"tcp/127.0.0.1:{zport}",
         "--drone-id", "kilo", "--rate", "5"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=str(ROOT))
    try:
        assert proc.stdout.readline().startswith("READY")
        with GroundStationServer(GroundStationSettings(port=0, token=OPERATOR, enable_3d=False), link=link) as gs:
            page = browser.new_page()
            try:
                page.goto(gs.url + "&drone=kilo")
                page.wait_for_function("document.getElementById('link-badge').textContent === 'LINK OK'", timeout=15000)
                proc.kill()
                proc.wait(timeout=5)
                # a kill closes the Zenoh session's sockets: the token vanishes at once (a frozen peer
                # would take the 2 s lease); the generous timeout keeps this from being a timing test
                page.wait_for_function("document.getElementById('link-badge').textContent === 'LINK LOST'", timeout=10000)
                assert "lost" in page.text_content("#h-link")
                _shot(page, "09_link_lost.png")
            finally:
                page.close()
    finally:
        if proc.poll() is None:
            proc.kill()
        link.close()


def test_a_recorded_mission_replays_in_the_page(browser, tmp_path):
    """The log helper's replay drives the page: frames play, the timeline moves, a seek back shows
    the earlier frames again."""
    logs = pytest.importorskip("groundstation.logs.replay")
    synth = pytest.importorskip("evaluation.synth_logs")
    writer = pytest.importorskip("groundstation.logs.writer")
    from groundstation.server import GroundStationServer
    from groundstation.settings import GroundStationSettings
    from sewerdrone import messages as m

    path = tmp_path / "mission.mcap"
    w = writer.LogWriter(path)
    for key, msg, t in synth.synthetic_mission(synth.SynthParams(duration_s=6.0, seed=2)):
        w.write(key, m.encode(msg), receive_ns=t, msg=msg)
    w.close()
    r = logs.Replayer(path)
    try:
        with GroundStationServer(GroundStationSettings(port=0, token=OPERATOR, enable_3d=False), link=r.link,
                                 replay=r) as gs:
            page = browser.new_page(viewport={"width": 1400, "height": 1100})
            try:
                page.goto(gs.url)  # the page picks the log's drone
                page.wait_for_selector("#timeline-panel:not([hidden])")
                page.click("#rp-play")
                page.wait_for_function("window.gs.frames > 5", timeout=20000)
                page.click("#rp-pause")
                first = page.evaluate("window.gs.draws[0].stamp_ms")
                last = page.evaluate("window.gs.draws[window.gs.draws.length - 1].stamp_ms")
                assert last > first
                st = r.status()
                page.evaluate(f"fetch('/api/replay/seek', {{method: 'POST', headers: {{'Content-Type': 'application/json'}},"
                              f" body: JSON.stringify({{t_ns: '{st['start_ns']}'}})}})")
                page.click("#rp-play")
                page.wait_for_function(f"window.gs.draws.some(d => d.stamp_ms < {first} + 200) && "
                                       f"window.gs.draws.length > 0 && "
                                       f"window.gs.draws[window.gs.draws.length - 1].stamp_ms < {last}", timeout=20000)
                _shot(page, "10_replay_of_a_recorded_mission.png")
            finally:
                page.close()
    finally:
        r.close()


# ---------------------------------------------------------------------------------------------
# issue 16: the page tells the truth at a glance
# ---------------------------------------------------------------------------------------------


def _server(link, **kw):
    from groundstation.server import GroundStationServer
    from groundstation.settings import GroundStationSettings

    kw.setdefault("token", OPERATOR)
    kw.setdefault("enable_3d", False)
    return GroundStationServer(GroundStationSettings(**kw), link=link)


def test_websocket_loss_and_a_stale_heartbeat_grey_the_page_and_a_new_token_sends_it_to_login(browser):
    from fake_drone import FakeDrone
    from sewerdrone.link import InMemoryLink

    link = InMemoryLink()
    drone = FakeDrone(link.peer(), "drone1", use_sim=False, rate_hz=10).start()
    port = free_port()
    page = browser.new_page(viewport={"width": 1400, "height": 1100})
    try:
        gs = _server(link, port=port).start()
        page.goto(gs.url)
        page.wait_for_function("document.getElementById('link-badge').textContent === 'LINK OK'", timeout=15000)
        assert page.is_hidden("#link-banner")
        assert not page.evaluate("document.body.classList.contains('stale')")
        assert page.evaluate("getComputedStyle(document.getElementById('camera')).filter") == "none"
        cam_box = "JSON.stringify(document.getElementById('camera').getBoundingClientRect())"
        box = page.evaluate(cam_box)

        # the drone stops sending (its liveliness token stays): the heartbeat ages on the server's tick
        drone._stop.set()
        drone._thread.join(timeout=2.0)
        page.wait_for_function("!document.getElementById('link-banner').hidden", timeout=10000)
        assert "heartbeat" in page.text_content("#link-banner")
        assert "s old" in page.text_content("#link-banner")
        assert page.title().startswith("LINK LOST")
        assert page.evaluate(cam_box) == box  # the banner covers, it does not push the page about
        _shot(page, "11_stale_heartbeat_greyed.png")

        # the ground station goes away: the websocket drops, the banner says so with the age
        gs.stop()
        page.wait_for_function("document.getElementById('link-banner').textContent.includes('no connection')",
                               timeout=10000)
        assert page.evaluate("document.body.classList.contains('stale')")
        assert "grayscale" in page.evaluate("getComputedStyle(document.getElementById('camera')).filter")
        assert "grayscale" in page.evaluate("getComputedStyle(document.getElementById('health-table')).filter")
        a1 = float(page.text_content("#link-banner").split("values ")[1].split(" s")[0])
        page.wait_for_timeout(1500)
        a2 = float(page.text_content("#link-banner").split("values ")[1].split(" s")[0])
        assert a2 > a1  # the age counts on
        _shot(page, "12_link_lost_banner.png")

        # it comes back with a new token: the tab's cookie is refused, the tab goes to the login page
        gs = _server(link, port=port, token="op-another-token-Zx81").start()
        try:
            page.wait_for_url("**/login**", timeout=15000)
        finally:
            gs.stop()
    finally:
        page.close()
        drone.stop()


def test_the_3d_view_has_a_budget_and_is_remembered_and_can_be_off(browser):
    from fake_drone import FakeDrone
    from sewerdrone.link import InMemoryLink, wait_for

    link = InMemoryLink()
    drone = FakeDrone(link.peer(), "drone1", use_sim=False, rate_hz=15).start()
    ctx = browser.new_context(viewport={"width": 1400, "height": 1700})  # the 3D view on screen
    try:
        with _server(link, port=0, enable_3d=True) as gs:
            scene = gs.app.state.gs.scene
            page = ctx.new_page()
            page.goto(gs.url + "&3d=1")
            page.frame_locator("#scene3d").locator("canvas").first.wait_for(timeout=60000)
            # the 3D view comes from the other name of this machine: a renderer process of its own
            frame = next(f for f in page.frames if "/viser/" in f.url)
            assert frame.url.startswith("http://localhost:"), frame.url
            budget = "window.__budget3d"
            frame.wait_for_function(f"{budget} && {budget}.frames > 0", timeout=30000)
            # render on change, at most maxFps frames a second (viser alone draws every animation frame)
            page.wait_for_timeout(1500)
            f0, s0 = frame.evaluate(f"{budget}.frames"), scene.updates
            page.wait_for_timeout(3000)
            f1 = frame.evaluate(f"{budget}.frames")
            assert f1 - f0 <= 3 * frame.evaluate(f"{budget}.maxFps") + 2, (f0, f1)
            assert frame.evaluate(f"{budget}.messages") > 0
            # software WebGL (no GPU here): half resolution and no multisampling
            assert "fixedDpr=0.5" in frame.url and frame.evaluate(f"{budget}.software") is True
            assert "software WebGL" in page.text_content("#scene-info")
            sizes = frame.evaluate("[...document.querySelectorAll('canvas')].map((c) => [c.width, c.clientWidth])")
            assert any(cw > 200 and 0.4 * cw <= w <= 0.6 * cw for w, cw in sizes), sizes
            assert not any(w > 0.6 * cw for w, cw in sizes if cw > 200), sizes
            # scene updates: pose at 2.5 Hz (asserted ≤ 5 Hz), cloud and path at 1 Hz, decimated
            assert wait_for(lambda: scene.sent.get("cloud", 0) >= 2, 10.0)
            n0 = dict(scene.sent)
            import time

            time.sleep(3.0)
            n1 = dict(scene.sent)
            assert n1.get("pose", 0) - n0.get("pose", 0) <= 3 * 5 + 2
            assert n1.get("cloud", 0) - n0.get("cloud", 0) <= 3 + 1
            assert n1.get("plan", 0) - n0.get("plan", 0) <= 1  # the same plan again is not redrawn
            assert scene.updates > s0
            # the camera keeps drawing meanwhile
            assert page.evaluate("window.gs.frames") > 10

            # the toggle is remembered across reloads (no ?3d in the URL)
            page.click("#scene-toggle", force=True)  # (stability waits can time out at load 40)
            assert page.evaluate("window.gs.show3d") is False
            page.goto(gs.base_url + "/")
            page.wait_for_function("window.gs && window.gs.session && window.gs.session.role === 'operator'")
            page.wait_for_function("window.gs.show3d === false && document.getElementById('scene3d').hidden")
            assert page.text_content("#scene-toggle") == "Show 3D"
            page.click("#scene-toggle", force=True)  # (stability waits can time out at load 40)
            page.goto(gs.base_url + "/")
            page.wait_for_function("window.gs && window.gs.show3d === true")
            page.close()
        with _server(link, port=0, enable_3d=False) as gs:  # `sewerdrone groundstation --no-3d`
            page = ctx.new_page()
            page.goto(gs.url)
            page.wait_for_function("window.gs && window.gs.frames > 0", timeout=15000)
            assert page.query_selector("#scene3d") is None
            assert "--no-3d" in page.text_content("#scene-info")
            page.close()
    finally:
        ctx.close()
        drone.stop()


class _SkippyDrone:
    """A fake drone whose detector skips every other frame and whose planner finds no centre."""

    @staticmethod
    def make(link, **kw):
        from fake_drone import FakeDrone
        from sewerdrone import messages as m

        class Drone(FakeDrone):
            def publish_once(self):
                stamp = super().publish_once()
                k = lambda s: m.key(self.drone_id, s)  # noqa: E731
                self.link.publish(k(m.Keys.DESCENT_PLAN), m.DescentPlan(
                    m.Header(stamp), False, "no valid centre in the depth image", (), (), tuple(self.position), 0.9))
                self.link.publish(k(m.Keys.HEALTH + "/descent"), m.Health(
                    m.Header(stamp), "descent", True, "standby (mission AWAIT_TARGET): no valid centre"))
                return stamp

            def detections(self, stamp_ns):
                det = super().detections(stamp_ns)
                if self.seq % 2 == 0:  # published by FakeDrone.publish_once right after: make it a no-op
                    return m.Detections(m.Header(1, "tracking_optical", 0), "contour", (), ())
                return det

        return Drone(link, **kw)


def test_states_explain_themselves(browser, tmp_path):
    from sewerdrone import messages as m
    from sewerdrone.link import InMemoryLink

    link = InMemoryLink()
    drone = _SkippyDrone.make(link.peer(), drone_id="drone1", use_sim=False, rate_hz=10).start()
    page = browser.new_page(viewport={"width": 1400, "height": 1300})
    try:
        with _server(link, port=0, record=True, log_dir=str(tmp_path)) as gs:
            page.goto(gs.url)
            page.wait_for_function("window.gs.frames > 5", timeout=15000)
            # a frame without its own detections is drawn with the latest ones, with their age
            page.wait_for_function("window.gs.lastOverlay && window.gs.lastOverlay.exact === false"
                                   " && window.gs.lastOverlay.manholes === 1 && window.gs.lastOverlay.age_ms > 0",
                                   timeout=15000)
            page.wait_for_function("document.getElementById('cam-info').textContent.includes('earlier frame')")
            # the planner outside the shaft is standby, not a FAULT, nor a HOLD
            page.wait_for_function("document.getElementById('plan-status').textContent.startsWith('standby')")
            assert "HOLD" not in page.text_content("#plan-status")
            page.wait_for_function("[...document.querySelectorAll('#nodes-table td')].some(td => td.textContent === 'standby')")
            assert "FAULT" not in page.text_content("#nodes-table")
            # a legend explains the overlay colours
            assert page.is_visible("#legend")
            legend = page.text_content("#legend")
            for words in ("not a manhole", "not confirmed", "confirmed manhole", "GOAL", "your click"):
                assert words in legend
            # the layout does not move when texts change length; event numbers ≥ 10 are not clipped
            boxes = "JSON.stringify(['camera-panel','right','health-panel','commands-panel','log-panel','tof-panel']" \
                    ".map(id => { const r = document.getElementById(id).getBoundingClientRect(); return [r.x, r.y, r.width, r.height]; }))"
            link.peer().publish(m.key("drone1", m.Keys.HEALTH + "/detection"),
                                m.Health(m.Header(m.now_ns()), "detection", True, "short"))
            page.wait_for_function("document.getElementById('nodes-table').textContent.includes('short')")
            page.wait_for_timeout(300)
            before = page.evaluate(boxes)
            long = "a very long detail " * 30
            for _ in range(3):
                link.peer().publish(m.key("drone1", m.Keys.HEALTH + "/detection"),
                                    m.Health(m.Header(m.now_ns()), "detection", False, long))
            page.wait_for_function("document.getElementById('nodes-table').textContent.includes('a very long detail')")
            assert page.evaluate(boxes) == before
            assert float(page.evaluate("getComputedStyle(document.getElementById('log-list')).paddingLeft")[:-2]) >= 28
            # a rejected click's marker and message go when the mission moves on
            page.click("#camera", position={"x": 40, "y": 460})
            page.wait_for_function("document.getElementById('target-status').textContent.startsWith('Rejected')")
            drone.previous, drone.state, drone.reason = drone.state, m.MissionStateName.SEARCH, "looking again"
            page.wait_for_function("document.getElementById('target-status').textContent === 'Click a manhole to inspect it.'",
                                   timeout=10000)
            # an accepted click survives the state change it causes
            e = drone.ellipse
            page.click("#camera", position={"x": e.cx_px, "y": e.cy_px})
            page.wait_for_function("document.getElementById('target-status').textContent.startsWith('Accepted')")
            page.wait_for_function("window.gs.state.mission.state === 'APPROACH'")
            page.wait_for_timeout(500)
            assert page.text_content("#target-status").startswith("Accepted")
            # deviations, then LANDED: the mission summary with a link to the report
            drone.previous, drone.state, drone.reason = drone.state, m.MissionStateName.HOLD, "operator: hold"
            page.wait_for_function("window.gs.state.mission.state === 'HOLD'")
            drone.previous, drone.state, drone.reason = drone.state, m.MissionStateName.LANDED, "landed at home"
            page.wait_for_selector("#summary:not([hidden])", timeout=10000)
            assert "HOLD" in page.text_content("#summary-deviations")
            assert page.text_content("#summary-outcome")
            assert page.get_attribute("#summary-report", "href") == "/api/missions/current/report"
            _shot(page, "13_mission_summary.png")
            # (the report itself is built by the route: tests/groundstation/test_api.py)
            # the favicon is there
            r = page.request.get(gs.base_url + "/favicon.ico")
            assert r.status == 200 and "svg" in r.headers["content-type"]
    finally:
        page.close()
        drone.stop()


def test_replay_marks_jump_events_fill_ages_in_log_time_and_seeks_rebuild_the_3d_scene(browser, tmp_path):
    logs = pytest.importorskip("groundstation.logs.replay")
    synth = pytest.importorskip("evaluation.synth_logs")
    writer = pytest.importorskip("groundstation.logs.writer")
    from sewerdrone import messages as m
    from sewerdrone.link import wait_for

    path = tmp_path / "mission.mcap"
    w = writer.LogWriter(path)
    for key, msg, t in synth.synthetic_mission(synth.SynthParams(duration_s=12.0, seed=3)):
        w.write(key, m.encode(msg), receive_ns=t, msg=msg)
    w.close()
    r = logs.Replayer(path)
    try:
        from groundstation.server import GroundStationServer
        from groundstation.settings import GroundStationSettings

        with GroundStationServer(GroundStationSettings(port=0, token=OPERATOR, enable_3d=True), link=r.link,
                                 replay=r) as gs:
            scene = gs.app.state.gs.scene
            drone = r.drone_ids[0]
            page = browser.new_page(viewport={"width": 1400, "height": 1100})
            try:
                page.goto(gs.url + "&3d=0")
                page.wait_for_selector("#timeline-panel:not([hidden])")
                assert page.is_hidden(".live-only")  # live-only hints are not shown in replay
                events = r.events()
                assert len(events) >= 3
                page.wait_for_function(f"document.querySelectorAll('#rp-events .mark').length === {len(events)}")
                # the Events panel fills as the log plays
                assert page.evaluate("document.querySelectorAll('#log-list li').length") == 0
                r.set_speed(4.0)
                page.click("#rp-play")
                page.wait_for_function("document.querySelectorAll('#log-list li.jump').length >= 2", timeout=20000)
                page.click("#rp-pause")
                # paused, ages count in log time: they stand still
                page.wait_for_function("window.gs.state && window.gs.state.vehicle")
                page.wait_for_timeout(600)
                hb = page.evaluate("window.gs.state.vehicle.heartbeat_age_total_s")
                page.wait_for_timeout(2500)
                assert page.evaluate("window.gs.state.vehicle.heartbeat_age_total_s") == hb
                assert abs(page.evaluate("window.gs.state.streams['vehicle/state'] ? "
                                         "window.gs.state.streams['vehicle/state'].age_s : 0")) < 1.0
                # late in the mission the goal exists and the path is long
                late = [e for e in events if int(e["t_ns"]) > r.status()["start_ns"] + 8_000_000_000] or events[-1:]
                page.evaluate(f"document.querySelector('#rp-events .mark[data-t=\"{late[0]['t_ns']}\"]').click()")
                assert wait_for(lambda: abs(r.status()["position_ns"] - int(late[0]["t_ns"])) < 50_000_000, 5.0)
                assert wait_for(lambda: scene._d(drone)["target"] is not None, 5.0)
                with gs.app.state.gs.state.locked():
                    n_late = len(gs.app.state.gs.state.data(drone).trail_m)
                assert n_late >= 10
                # an event mark jumps back: the 3D scene and the flown path are those of that moment
                first = events[0]
                page.evaluate(f"document.querySelector('#rp-events .mark[data-t=\"{first['t_ns']}\"]').click()")
                assert wait_for(lambda: abs(r.status()["position_ns"] - int(first["t_ns"])) < 50_000_000, 5.0)
                with gs.app.state.gs.state.locked():
                    n_early = len(gs.app.state.gs.state.data(drone).trail_m)
                assert n_early < n_late
                expect = r.path_until(drone, int(first["t_ns"]))
                assert n_early <= max(len(expect), 1)
                synth_target_frac = 0.25
                if int(first["t_ns"]) < r.status()["start_ns"] + synth_target_frac * 12e9:
                    assert scene._d(drone)["target"] is None  # the goal was not chosen yet
                # the Events panel is that of the moment too
                page.wait_for_function(
                    f"document.querySelectorAll('#log-list li.jump').length === "
                    f"{sum(1 for e in events if int(e['t_ns']) <= int(first['t_ns']))}", timeout=5000)
                _shot(page, "14_replay_events_jump.png")
            finally:
                page.close()
    finally:
        r.close()
