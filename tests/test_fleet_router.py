"""A fleet on one router (issue 17 §3), all real: ``sewerdrone router`` with mutual TLS and the fleet's
access control, two drones and two ground stations (``sewerdrone groundstation``), each in its own
process, every link TLS on loopback.

The fleet: drones ``d1``, ``d2``; ground station ``gsA`` may command ``d1`` and watches both, ``gsB``
may command and watch ``d2`` only. A drone is a minimal real publisher (the ground station tests'
FakeDrone on a real Zenoh client link): liveliness token, tracking frames, vehicle and mission state,
command and target queryables.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sewerdrone import messages as m
from sewerdrone.errors import LinkError, LinkTimeout, NoReply
from sewerdrone.link import ZenohLink, wait_for
from sewerdrone.secure import client_tls_config
from sewerdrone.settings import LinkSettings
from tests.conftest import free_port

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
SHOTS = ROOT / "artifacts" / "screenshots"
LAUNCH_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run"]
TOKEN = "op-Fleet7Qz3LmPq9Rw2xYk"

FLEET_TOML = """
drones = ["d1", "d2"]

[groundstations.gsA]
command = ["d1"]

[groundstations.gsB]
command = ["d2"]
watch = ["d2"]
"""

POSITIONS = {"d1": (2.6, 0.0, 1.4), "d2": (5.0, 1.0, 2.0)}
STATES = {"d1": m.MissionStateName.AWAIT_TARGET, "d2": m.MissionStateName.SEARCH}

# One drone: FakeDrone on a Zenoh client link with its own certificate. stdin lines:
#   forge OTHER   publish under OTHER's keys (mission state and log), then a marker under its own
#   spy OTHER     subscribe to OTHER's keys (what it receives is counted)
#   leave / join  drop / declare again its liveliness token
#   pose OTHER    declare OTHER's command queryable (answering "impostor") and a token sewerdrone/OTHER/alive/impostor
#   status        one JSON line: the requests it answered, forged messages reaching it, what it spied
DRONE = r"""
import json, sys, threading
import numpy as np
sys.path.insert(0, "tests/groundstation")
from fake_drone import FakeDrone
from sewerdrone import messages as m
from sewerdrone.link import ZenohLink
from sewerdrone.secure import client_tls_config
from sewerdrone.settings import LinkSettings

me, ep, certs, state, pos = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], json.loads(sys.argv[5])
link = ZenohLink(LinkSettings(drone_id=me, mode="client", connect=(ep,), extra_config=client_tls_config(certs, me)))
drone = FakeDrone(link, me, rate_hz=5.0, use_sim=False)
drone.position = np.array(pos, float)
drone.state, drone.reason = m.MissionStateName(state), f"{me}: test drone"
foreign, spied, n = [], [], [0]

def on_own(key, msg):
    if "forged" in str(getattr(msg, "reason", "")) + str(getattr(msg, "message", "")):
        foreign.append(key)

link.subscribe(f"sewerdrone/{me}/**", on_own)
drone.start()
token = [drone._handles[0]]
print("READY", flush=True)
for line in sys.stdin:
    cmd, _, arg = line.strip().partition(" ")
    if cmd == "forge":
        link.publish(m.key(arg, m.Keys.MISSION_STATE), m.MissionState(
            m.Header(1), m.MissionStateName.ABORT, m.MissionStateName.SEARCH, f"forged by {me}"))
        link.publish(m.key(arg, m.Keys.LOG), m.LogEvent(m.Header(1), m.LogLevel.ERROR, "mission", "e", f"forged by {me}"))
        n[0] += 1
        link.publish(m.key(me, m.Keys.LOG), m.LogEvent(m.Header(2), m.LogLevel.INFO, "mission", "e", f"marker {n[0]}"))
        print("FORGED", n[0], flush=True)
    elif cmd == "spy":
        link.subscribe(f"sewerdrone/{arg}/**", lambda k, msg: spied.append(k))
        print("SPYING", flush=True)
    elif cmd == "pose":
        link.declare_queryable(m.key(arg, m.Keys.COMMAND),
                               lambda k, c: m.CommandAck(c.request_id, c.command, True, "impostor", m.MissionStateName.IDLE))
        link.declare_token(m.key(arg, "alive/impostor"))
        print("POSING", flush=True)
    elif cmd == "leave":
        token[0].close()
        print("LEFT", flush=True)
    elif cmd == "join":
        token[0] = link.declare_token(m.key(me, "alive/onboard"))
        print("JOINED", flush=True)
    elif cmd == "status":
        print("STATUS", json.dumps({"requests": [type(r).__name__ for r in drone.requests], "foreign": foreign,
                          "spied": len(spied), "state": drone.state.value}), flush=True)
drone.stop()
link.close()
"""


class Proc:
    """A child process whose output goes to a file (never a full pipe), stdin kept for commands."""

    def __init__(self, name: str, argv: list[str], env: dict[str, str], logdir: Path) -> None:
        self.name = name
        self.log = logdir / f"{name}.log"
        self._out = self.log.open("w")
        self.p = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=self._out, stderr=subprocess.STDOUT, text=True,
                                  cwd=str(ROOT), env=env)
        self._read = 0

    def output(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_for_line(self, text: str, timeout_s: float = 30.0) -> str:
        """The first line from the current position on that contains ``text``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            lines = self.output()[self._read:].splitlines(keepends=True)
            done = 0
            for line in lines:
                if not line.endswith("\n"):
                    break
                done += len(line)
                if text in line:
                    self._read += done
                    return line.strip()
            if self.p.poll() is not None:
                raise AssertionError(f"{self.name} exited ({self.p.returncode}):\n{self.output()[-3000:]}")
            time.sleep(0.05)
        raise AssertionError(f"{self.name}: no {text!r} within {timeout_s} s:\n{self.output()[-3000:]}")

    def ask(self, line: str, answer: str) -> str:
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()
        return self.wait_for_line(answer, 10.0)

    def stop(self) -> None:
        if self.p.poll() is None:
            try:
                self.p.stdin.close()
            except OSError:
                pass
            self.p.terminate()
            try:
                self.p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(timeout=5)
        self._out.close()


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """The fleet's certificates (as ``sewerdrone router --make-certs DIR --fleet FILE``, which
    tests/test_fleet.py runs), the router, two drones, two ground stations."""
    from sewerdrone.fleet import load_fleet, make_fleet_certificates

    work = tmp_path_factory.mktemp("fleet")
    (work / "fleet.toml").write_text(FLEET_TOML)
    certs = make_fleet_certificates(work / "certs", load_fleet(work / "fleet.toml"))
    cli = [sys.executable, "-m", "sewerdrone.cli"]
    ep = f"tls/localhost:{free_port()}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("SEWERDRONE_")}
    env["PYTHONUNBUFFERED"] = "1"
    procs: dict[str, Proc] = {}
    try:
        procs["router"] = Proc("router", [*cli, "router", "--tls-dir", str(certs), "--fleet", str(work / "fleet.toml"),
                                          "--listen", ep], env, work)
        procs["router"].wait_for_line("listening on")
        for d in ("d1", "d2"):
            procs[d] = Proc(d, [sys.executable, "-c", DRONE, d, ep, str(certs), STATES[d].value,
                                json.dumps(POSITIONS[d])], env, work)
        urls = {}
        for g in ("gsA", "gsB"):
            port = free_port()
            genv = dict(env, SEWERDRONE_ZENOH_MODE="client", SEWERDRONE_ZENOH_CONNECT=ep, SEWERDRONE_TLS_DIR=str(certs),
                        SEWERDRONE_TLS_NAME=g, SEWERDRONE_OPERATOR_TOKEN=TOKEN)
            # gsA knows its rights from the fleet file (its page shows d2 as watch-only); gsB does not
            fleet_arg = ["--fleet", str(work / "fleet.toml")] if g == "gsA" else []
            procs[g] = Proc(g, [*cli, "groundstation", "--port", str(port), "--no-3d", *fleet_arg], genv, work)
            urls[g] = f"http://127.0.0.1:{port}"
        for name in ("d1", "d2"):
            procs[name].wait_for_line("READY", 60)
        for g in ("gsA", "gsB"):
            procs[g].wait_for_line("Ground station:", 60)
        yield {"procs": procs, "urls": urls, "certs": certs, "ep": ep}
    finally:
        for p in reversed(list(procs.values())):
            p.stop()


def _get(fleet, gs, path):
    import httpx

    return httpx.get(fleet["urls"][gs] + path, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=10)


def _post(fleet, gs, path, body):
    import httpx

    return httpx.post(fleet["urls"][gs] + path, json=body, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=15)


def _alive(fleet, gs):
    return {d["drone_id"]: d["alive"] for d in _get(fleet, gs, "/api/drones").json()["drones"]}


def _status(fleet, drone):
    return json.loads(fleet["procs"][drone].ask("status", "STATUS ").split(" ", 1)[1])


def _link(fleet, name):
    return ZenohLink(LinkSettings(drone_id="d1", mode="client", connect=(fleet["ep"],),
                                  extra_config=client_tls_config(fleet["certs"], name)))


def test_each_drone_is_listed_by_liveliness_to_the_ground_stations_that_watch_it(fleet):
    assert wait_for(lambda: _alive(fleet, "gsA") == {"d1": True, "d2": True}, 20, 0.2), _alive(fleet, "gsA")
    # gsB watches d2 only: d1's token and data never reach it
    assert wait_for(lambda: _alive(fleet, "gsB") == {"d2": True}, 20, 0.2), _alive(fleet, "gsB")
    drones = {d["drone_id"]: d for d in _get(fleet, "gsA", "/api/drones").json()["drones"]}
    assert drones["d1"]["nodes"] == ["onboard"] and drones["d2"]["nodes"] == ["onboard"]
    # the token goes, the drone is listed as lost; it comes back, alive again
    fleet["procs"]["d1"].ask("leave", "LEFT")
    try:
        assert wait_for(lambda: _alive(fleet, "gsA").get("d1") is False, 10, 0.1), _alive(fleet, "gsA")
        assert _alive(fleet, "gsA")["d2"] is True
    finally:
        fleet["procs"]["d1"].ask("join", "JOINED")
    assert wait_for(lambda: _alive(fleet, "gsA").get("d1") is True, 10, 0.1)
    assert "d1" not in _alive(fleet, "gsB")


def test_a_drone_publishing_under_another_drones_key_is_refused(fleet):
    """d1 publishes d2's mission state and log: neither d2 nor a ground station watching d2 ever gets it,
    while d1's own message sent just after arrives (so the link was up and the forgery was dropped)."""
    watcher = _link(fleet, "gsA")  # a ground station's certificate, watching every drone
    got: list[tuple[str, object]] = []
    watcher.subscribe("sewerdrone/*/log", lambda k, msg: got.append((k, msg)))
    watcher.subscribe("sewerdrone/d2/mission/state", lambda k, msg: got.append((k, msg)))
    try:
        d1 = fleet["procs"]["d1"]

        def marker_arrived(n):
            return any(k == "sewerdrone/d1/log" and getattr(msg, "message", "") == f"marker {n}" for k, msg in got)

        # repeat until a marker (sent right after its forgeries) arrives: the subscriptions are in place
        for _ in range(40):
            n = int(d1.ask("forge d2", "FORGED").split()[1])
            if wait_for(lambda: marker_arrived(n), 0.5):
                break
        assert marker_arrived(n), "d1's own messages never arrived"
        for _ in range(3):
            n = int(d1.ask("forge d2", "FORGED").split()[1])
        assert wait_for(lambda: marker_arrived(n), 5)
        forged = [k for k, msg in got if "forged" in str(getattr(msg, "reason", "")) + str(getattr(msg, "message", ""))]
        assert forged == []
        # d2's real state does arrive (about 1.7 Hz)
        assert wait_for(lambda: any(k == "sewerdrone/d2/mission/state" for k, _ in got), 5)
        assert not [k for k, msg in got if "forged" in str(getattr(msg, "reason", "")) + str(getattr(msg, "message", ""))]
        assert _status(fleet, "d2")["foreign"] == []
        # nor does the ground station show it: d2's state is d2's
        assert "forged" not in str(_get(fleet, "gsA", "/api/drones/d2/state").json()["mission"])
    finally:
        watcher.close()


def test_a_drone_cannot_listen_to_another_drone(fleet):
    fleet["procs"]["d2"].ask("spy d1", "SPYING")
    time.sleep(1.0)  # d1 publishes at 5 Hz: several messages would have come
    assert _status(fleet, "d2")["spied"] == 0


def test_a_drone_cannot_pose_as_another(fleet):
    """d1 declares d2's command queryable and a liveliness token under d2's keys: the router drops both;
    gsB's commands to d2 are answered by d2 alone, and no ground station lists the impostor's token."""
    fleet["procs"]["d1"].ask("pose d2", "POSING")
    time.sleep(0.5)
    n = len(_status(fleet, "d2")["requests"])
    for _ in range(3):
        r = _post(fleet, "gsB", "/api/drones/d2/commands", {"command": "hold"})
        assert r.json()["delivered"] and r.json()["reason"] == "ok", r.json()  # d2's answer, not "impostor"
    assert len(_status(fleet, "d2")["requests"]) == n + 3
    nodes = {d["drone_id"]: d["nodes"] for d in _get(fleet, "gsA", "/api/drones").json()["drones"]}
    assert nodes["d2"] == ["onboard"], nodes


def test_a_groundstation_commands_only_the_drones_it_has_the_right_to(fleet):
    assert wait_for(lambda: _alive(fleet, "gsA") == {"d1": True, "d2": True}, 20, 0.2)
    before = {d: len(_status(fleet, d)["requests"]) for d in ("d1", "d2")}
    # gsA may command d1: the drone's own ack comes back
    r = _post(fleet, "gsA", "/api/drones/d1/commands", {"command": "hold"})
    assert r.status_code == 200, r.text
    assert r.json()["delivered"] and r.json()["accepted"] and r.json()["state"] == "HOLD", r.json()
    # gsA sees d2 but may not command it: the router refuses the query, d2 never gets it
    r = _post(fleet, "gsA", "/api/drones/d2/commands", {"command": "abort"})
    assert r.status_code == 200, r.text
    assert not r.json()["delivered"] and not r.json()["accepted"], r.json()
    assert "refused" in r.json()["reason"] and r.json()["rtt_ms"] < 1000, r.json()  # at once, not a 2 s timeout
    r = _post(fleet, "gsA", "/api/drones/d2/targets", {"track_id": 1})
    assert not r.json()["delivered"] and not r.json()["accepted"], r.json()
    # gsB may command d2
    r = _post(fleet, "gsB", "/api/drones/d2/commands", {"command": "hold"})
    assert r.json()["delivered"] and r.json()["accepted"], r.json()
    after = {d: _status(fleet, d)["requests"] for d in ("d1", "d2")}
    assert after["d1"][before["d1"]:] == ["Command"]
    assert after["d2"][before["d2"]:] == ["Command"]  # gsB's HOLD only; not gsA's ABORT nor its target
    assert _status(fleet, "d2")["state"] == "HOLD"


def test_the_router_refuses_a_query_from_a_certificate_without_the_right(fleet):
    """Straight on the link, whatever the ground station's page knows: gsB's certificate gets no answer
    from d1, a drone's none from another drone, gsA's one from d1."""
    cmd = m.Command("r-fleet", "operator", m.CommandName.HOLD)
    links = {n: _link(fleet, n) for n in ("gsA", "gsB", "d2")}
    try:
        def gs_a_commands():
            try:
                return links["gsA"].request("sewerdrone/d1/command", cmd, timeout_s=1.0).accepted
            except (LinkTimeout, LinkError):
                return False

        assert wait_for(gs_a_commands, 10, 0.2)
        n = len(_status(fleet, "d1")["requests"])
        for who in ("gsB", "d2"):
            with pytest.raises(NoReply, match="refused"):  # at once: the router said no
                links[who].request("sewerdrone/d1/command", cmd, timeout_s=1.0)
            with pytest.raises(LinkTimeout):
                links[who].request("sewerdrone/d1/target", m.TargetRequest("r-t", "operator", track_id=1), timeout_s=1.0)
        assert len(_status(fleet, "d1")["requests"]) == n
    finally:
        for link in links.values():
            link.close()


@pytest.mark.browser
@pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="needs Debian's chromium at /usr/bin/chromium")
def test_the_page_switches_between_drones_and_shows_each_ones_state(fleet):
    from playwright.sync_api import sync_playwright

    assert wait_for(lambda: _alive(fleet, "gsA") == {"d1": True, "d2": True}, 20, 0.2)
    states = {d: _status(fleet, d)["state"] for d in ("d1", "d2")}
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=LAUNCH_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(fleet["urls"]["gsA"] + f"/?token={TOKEN}&drone=d1")
            page.wait_for_function("document.getElementById('drone-select').options.length === 2", timeout=15000)
            for d in ("d2", "d1", "d2"):
                if page.evaluate("document.getElementById('drone-select').value") != d:
                    page.select_option("#drone-select", d)
                    assert f"drone={d}" in page.url
                pos = ", ".join(f"{x:.2f}" for x in POSITIONS[d]) + " m"
                page.wait_for_function(f"document.getElementById('h-position').textContent === {json.dumps(pos)}",
                                       timeout=10000)
                page.wait_for_function(
                    f"document.getElementById('mission-badge').textContent === {json.dumps(states[d])}", timeout=10000)
                assert page.evaluate("document.getElementById('link-badge').textContent") != "LINK LOST"
                # gsA may command d1, not d2 (its fleet file): d2 is watch-only on its page
                watch_only = d == "d2"
                assert page.is_disabled("#btn-hold") == watch_only and page.is_disabled("#btn-abort") == watch_only
                assert page.is_visible("#rights-status") == watch_only
                if watch_only:
                    assert "may not command d2" in page.inner_text("#rights-status")
                    SHOTS.mkdir(parents=True, exist_ok=True)
                    page.screenshot(path=str(SHOTS / "fleet_gsA_d2_watch_only.png"), full_page=True)
            options = page.evaluate("Array.from(document.getElementById('drone-select').options).map(o => o.textContent)")
            assert sorted(options) == ["d1", "d2 · watch only"]
        finally:
            browser.close()
