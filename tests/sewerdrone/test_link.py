"""The link: in-memory semantics, two real Zenoh peers, and clients through a Zenoh router process."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from sewerdrone import messages as m
from sewerdrone.errors import LinkError, LinkTimeout, SettingsError
from sewerdrone.link import InMemoryLink, ZenohLink, key_matches, wait_for
from sewerdrone.settings import LinkSettings
from tests.conftest import free_port

LOG = m.LogEvent(m.Header(1), m.LogLevel.INFO, "test", "hello", "hello world")


def _ack(_key, req):
    return m.CommandAck(req.request_id, req.command, True, "ok", m.MissionStateName.HOLD)


def test_key_matching():
    assert key_matches("sewerdrone/*/alive/**", "sewerdrone/d1/alive/onboard")
    assert key_matches("sewerdrone/d1/**", "sewerdrone/d1/camera/tof/depth")
    assert not key_matches("sewerdrone/*/log", "sewerdrone/d1/x/log")
    assert key_matches("a/**", "a")


def test_in_memory_link_semantics():
    a = InMemoryLink()
    b = a.peer()
    got, raw, alive = [], [], []
    b.subscribe("sewerdrone/d1/**", lambda k, msg: got.append((k, msg)))
    b.subscribe_raw("sewerdrone/d1/log", lambda k, p: raw.append(p))
    a.publish("sewerdrone/d1/log", LOG)
    assert got == [("sewerdrone/d1/log", LOG)] and raw == [m.encode(LOG)]
    a.publish_raw("sewerdrone/d1/log", b"junk")
    assert len(got) == 1 and b.decode_errors == 1  # logged and dropped, not raised

    with pytest.raises(LinkTimeout):
        b.request("sewerdrone/d1/command", m.Command("r", "op", m.CommandName.HOLD))
    a.declare_queryable("sewerdrone/d1/command", _ack)
    assert b.request("sewerdrone/d1/command", m.Command("r", "op", m.CommandName.HOLD)).accepted

    b.watch_liveliness("sewerdrone/*/alive/**", lambda k, ok: alive.append((k, ok)))
    tok = a.declare_token("sewerdrone/d1/alive/onboard")
    tok.close()
    assert alive == [("sewerdrone/d1/alive/onboard", True), ("sewerdrone/d1/alive/onboard", False)]


def test_a_message_nobody_subscribed_to_is_type_checked_but_not_encoded(monkeypatch):
    a = InMemoryLink()
    encoded = []
    real = m.encode
    monkeypatch.setattr(m, "encode", lambda msg: encoded.append(msg) or real(msg))
    a.publish("sewerdrone/d1/log", LOG)  # nobody listens: no bytes are made
    assert encoded == []
    with pytest.raises(TypeError, match="not a message type"):
        a.publish("sewerdrone/d1/log", {"not": "a message"})
    got = []
    a.peer().subscribe("sewerdrone/d1/**", lambda k, msg: got.append(msg))
    a.publish("sewerdrone/d1/log", LOG)  # a subscriber came: encoded and delivered
    assert encoded == [LOG] and got == [LOG]


def test_failing_callback_does_not_break_the_link():
    a = InMemoryLink()
    got = []
    a.subscribe("x/**", lambda k, msg: 1 / 0)
    a.subscribe("x/**", lambda k, msg: got.append(msg))
    a.publish("x/y", LOG)
    assert got == [LOG]


def test_two_zenoh_peers_publish_request_liveliness(zenoh_settings):
    a = ZenohLink(zenoh_settings)
    b = ZenohLink(zenoh_settings)  # rendezvous port is taken: b listens elsewhere and connects to a
    try:
        got, alive = [], []
        b.subscribe("sewerdrone/testdrone/**", lambda k, msg: got.append((k, msg)))
        b.watch_liveliness("sewerdrone/*/alive/**", lambda k, ok: alive.append((k, ok)))
        a.declare_queryable("sewerdrone/testdrone/command", _ack)
        tok = a.declare_token("sewerdrone/testdrone/alive/onboard")
        assert wait_for(lambda: ("sewerdrone/testdrone/alive/onboard", True) in alive, 5)

        def published():
            a.publish("sewerdrone/testdrone/log", LOG)
            return bool(got)

        assert wait_for(published, 5, 0.1)
        assert got[0] == ("sewerdrone/testdrone/log", LOG)
        ack = b.request("sewerdrone/testdrone/command", m.Command("r1", "op", m.CommandName.ABORT), timeout_s=3)
        assert ack == m.CommandAck("r1", m.CommandName.ABORT, True, "ok", m.MissionStateName.HOLD)

        a.publish_raw("sewerdrone/testdrone/log", b"not a message")
        assert wait_for(lambda: b.decode_errors == 1, 3)

        with pytest.raises(LinkTimeout):
            b.request("sewerdrone/testdrone/nobody", m.Command("r2", "op", m.CommandName.HOLD), timeout_s=0.3)
        tok.close()
        assert wait_for(lambda: ("sewerdrone/testdrone/alive/onboard", False) in alive, 5)
    finally:
        b.close()
        a.close()


def test_bad_request_gets_an_error_reply(zenoh_settings):
    a = ZenohLink(zenoh_settings)
    b = ZenohLink(zenoh_settings)
    try:
        a.declare_queryable("sewerdrone/testdrone/command", lambda k, req: 1 / 0)
        time.sleep(0.5)
        with pytest.raises(LinkError, match="handler failed"):
            b.request("sewerdrone/testdrone/command", m.Command("r", "op", m.CommandName.HOLD), timeout_s=3)
    finally:
        b.close()
        a.close()


ROUTER = """
import sys, time
from sewerdrone.link import run_router
s = run_router([sys.argv[1]])
print("ready", flush=True)
sys.stdin.read()
s.close()
"""


def test_clients_through_a_router_process():
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([sys.executable, "-c", ROUTER, ep], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert router.stdout.readline().strip() == "ready"
        cs = LinkSettings(drone_id="testdrone", mode="client", connect=(ep,))
        drone, gs = ZenohLink(cs), ZenohLink(cs)
        try:
            got, alive = [], []
            gs.subscribe("sewerdrone/testdrone/log", lambda k, msg: got.append(msg))
            gs.watch_liveliness("sewerdrone/*/alive/**", lambda k, ok: alive.append(ok))
            drone.declare_queryable("sewerdrone/testdrone/command", _ack)
            drone.declare_token("sewerdrone/testdrone/alive/onboard")

            def published():
                drone.publish("sewerdrone/testdrone/log", LOG)
                return bool(got)

            assert wait_for(published, 5, 0.1) and got[0] == LOG
            assert wait_for(lambda: True in alive, 5)
            ack = gs.request("sewerdrone/testdrone/command", m.Command("r", "op", m.CommandName.HOLD), timeout_s=3)
            assert ack.accepted
            drone.close()
            assert wait_for(lambda: False in alive, 5)  # a clean close shows at once
        finally:
            gs.close()
            drone.close()
    finally:
        router.stdin.close()
        router.wait(timeout=10)


def test_link_settings_validation():
    with pytest.raises(SettingsError, match="link.mode"):
        LinkSettings(mode="router")
    with pytest.raises(SettingsError, match="link.connect"):
        LinkSettings(connect=("localhost:7447",))
    with pytest.raises(SettingsError, match="link.drone_id"):
        LinkSettings(drone_id="a/b")
    with pytest.raises(SettingsError, match="link.lease_ms"):
        LinkSettings(lease_ms=10)
    with pytest.raises(SettingsError, match="link.surprise"):
        LinkSettings.from_mapping({"surprise": 1})
    s = LinkSettings.from_mapping({"mode": "client", "connect": ["tcp/10.0.0.2:7447"]})
    assert s.connect == ("tcp/10.0.0.2:7447",)


def test_link_settings_from_env(monkeypatch):
    monkeypatch.setenv("SEWERDRONE_DRONE_ID", "alpha")
    monkeypatch.setenv("SEWERDRONE_ZENOH_CONNECT", "tcp/127.0.0.1:9000, tcp/127.0.0.1:9001")
    s = LinkSettings.from_env(mode="peer")
    assert s.drone_id == "alpha" and s.connect == ("tcp/127.0.0.1:9000", "tcp/127.0.0.1:9001")


# -- peer mode on one machine, authenticated (issue 17 §4) --------------------------------------

INTRUDER = """
import json, sys, time
import zenoh
from sewerdrone import messages as m
ep, mode, certs = sys.argv[1], sys.argv[2], sys.argv[3]
cfg = zenoh.Config()
cfg.insert_json5("mode", '"peer"')
cfg.insert_json5("scouting/multicast/enabled", "false")
cfg.insert_json5("listen/endpoints", "[]")
if mode == "tcp":
    ep = "tcp/" + ep.split("/", 1)[1]
if mode == "own-ca":
    k, p = certs + "/drone.key", certs + "/drone.pem"
    cfg.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": certs + "/ca.pem", "connect_private_key": k,
                     "connect_certificate": p, "listen_private_key": k, "listen_certificate": p, "enable_mtls": True}))
cfg.insert_json5("connect/endpoints", json.dumps([ep]))
s = zenoh.open(cfg)
time.sleep(1.0)
cmd = m.encode(m.Command("x1", "intruder", m.CommandName.TAKEOFF))
answered = 0
for _ in range(3):
    s.put("sewerdrone/d1/log", m.encode(m.LogEvent(m.Header(2), m.LogLevel.INFO, "t", "e", "forged")))
    answered += sum(1 for r in s.get("sewerdrone/d1/command", payload=cmd, timeout=1.0) if r.ok is not None)
print("answered", answered, flush=True)
s.close()
"""


@pytest.mark.parametrize("mode", ["tcp", "tls-without-certificate", "own-ca"])
def test_peer_mode_with_mutual_tls_keeps_a_foreign_local_process_out(tmp_path, mode):
    """Drone and ground station as peers on loopback with this run's certificates; a local process of
    another user (no access to the 0600 keys) cannot command the drone nor publish into its session."""
    from sewerdrone.secure import client_tls_config, make_dev_certificates, make_peer_certificates

    certs = make_peer_certificates(tmp_path / "certs")
    other = make_dev_certificates(tmp_path / "other", names=("drone",))
    ep = f"tls/127.0.0.1:{free_port()}"
    drone = ZenohLink(LinkSettings(drone_id="d1", listen=(ep,), connect=(), extra_config=client_tls_config(certs, "drone")))
    gs = ZenohLink(LinkSettings(drone_id="d1", listen=("tls/127.0.0.1:0",), connect=(ep,),
                                extra_config=client_tls_config(certs, "groundstation")))
    try:
        commands = []
        drone.declare_queryable("sewerdrone/d1/command", lambda k, req: (commands.append(req.operator), _ack(k, req))[1])
        logs = []
        drone.subscribe("sewerdrone/d1/log", lambda k, msg: logs.append(msg.message))

        def gs_commands():
            try:
                return gs.request("sewerdrone/d1/command", m.Command("r1", "operator", m.CommandName.HOLD), timeout_s=1.0).accepted
            except (LinkTimeout, LinkError):
                return False

        assert wait_for(gs_commands, 10, 0.2), "our own ground station could not command the drone over mutual TLS"
        r = subprocess.run([sys.executable, "-c", INTRUDER, ep, mode, str(other)], capture_output=True, text=True, timeout=60)
        assert "answered 0" in r.stdout, (r.stdout, r.stderr[-2000:])
        assert "intruder" not in commands
        assert "forged" not in logs
        gs.publish("sewerdrone/d1/log", m.LogEvent(m.Header(3), m.LogLevel.INFO, "t", "e", "ours"))
        assert wait_for(lambda: "ours" in logs, 5)
    finally:
        gs.close()
        drone.close()


def test_a_squatter_on_the_rendezvous_port_gets_nothing(tmp_path):
    """A foreign process listening first on the rendezvous port: our peer connects to it, but mutual TLS
    (it checks the listener's certificate too) keeps the squatter from querying it."""
    from sewerdrone.secure import client_tls_config, make_dev_certificates, make_peer_certificates

    certs = make_peer_certificates(tmp_path / "certs")
    other = make_dev_certificates(tmp_path / "other", names=("drone",))
    ep = f"tls/127.0.0.1:{free_port()}"
    squatter = ZenohLink(LinkSettings(drone_id="d1", listen=(ep,), connect=(), extra_config=client_tls_config(other, "drone")))
    ours = ZenohLink(LinkSettings(drone_id="d1", listen=(ep,), connect=(ep,), extra_config=client_tls_config(certs, "drone")))
    try:
        asked = []
        ours.declare_queryable("sewerdrone/d1/command", lambda k, req: (asked.append(1), _ack(k, req))[1])
        time.sleep(1.5)
        with pytest.raises(LinkTimeout):
            squatter.request("sewerdrone/d1/command", m.Command("x", "intruder", m.CommandName.TAKEOFF), timeout_s=1.0)
        assert asked == []
    finally:
        ours.close()
        squatter.close()


def test_a_tcp_listener_beside_mutual_tls_is_refused(tmp_path):
    from sewerdrone.secure import client_tls_config, make_peer_certificates

    certs = make_peer_certificates(tmp_path / "certs")
    ep = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(LinkError, match="unauthenticated"):
        ZenohLink(LinkSettings(drone_id="d1", listen=(ep,), connect=(), extra_config=client_tls_config(certs, "drone")))
