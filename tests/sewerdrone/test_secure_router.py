"""A Zenoh router with mutual TLS and access control, started on loopback: only the ground station
may command a drone; a certificate of another name gets nothing."""

from __future__ import annotations

import subprocess
import sys

import pytest

from sewerdrone import messages as m
from sewerdrone.errors import LinkError, LinkTimeout, SettingsError
from sewerdrone.link import ZenohLink, wait_for
from sewerdrone.secure import client_tls_config, make_dev_certificates
from sewerdrone.settings import LinkSettings
from tests.conftest import free_port

ROUTER = """
import sys
from sewerdrone.secure import open_secure_router
s = open_secure_router(sys.argv[1], [sys.argv[2]])
print("ready", flush=True)
sys.stdin.read()
s.close()
"""


@pytest.fixture(scope="module")
def secure_router(tmp_path_factory):
    certs = make_dev_certificates(tmp_path_factory.mktemp("certs"), names=("router", "groundstation", "drone", "intruder"))
    ep = f"tls/localhost:{free_port()}"
    proc = subprocess.Popen([sys.executable, "-c", ROUTER, str(certs), ep], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    yield certs, ep
    proc.stdin.close()
    proc.wait(timeout=10)


def _client(certs, ep, name):
    return ZenohLink(LinkSettings(drone_id="d1", mode="client", connect=(ep,), extra_config=client_tls_config(certs, name)))


def test_only_the_groundstation_can_command(secure_router):
    certs, ep = secure_router
    drone, gs, intruder = (_client(certs, ep, n) for n in ("drone", "groundstation", "intruder"))
    try:
        drone.declare_queryable(
            "sewerdrone/d1/command",
            lambda k, req: m.CommandAck(req.request_id, req.command, True, "", m.MissionStateName.HOLD),
        )
        got = []
        gs.subscribe("sewerdrone/d1/log", lambda k, msg: got.append(msg))
        cmd = m.Command("r1", "operator", m.CommandName.ABORT)

        def gs_commands():
            try:
                return gs.request("sewerdrone/d1/command", cmd, timeout_s=1.0).accepted
            except (LinkTimeout, LinkError):
                return False

        assert wait_for(gs_commands, 8, 0.2)
        with pytest.raises(LinkTimeout):
            intruder.request("sewerdrone/d1/command", cmd, timeout_s=1.0)
        other_drone = _client(certs, ep, "drone")
        try:
            with pytest.raises(LinkTimeout):
                other_drone.request("sewerdrone/d1/command", cmd, timeout_s=1.0)  # a drone cannot command another
        finally:
            other_drone.close()

        ev = m.LogEvent(m.Header(1), m.LogLevel.INFO, "t", "e", "from the drone")

        def drone_publishes():
            drone.publish("sewerdrone/d1/log", ev)
            return bool(got)

        assert wait_for(drone_publishes, 5, 0.2)
        n = len(got)
        intruder.publish("sewerdrone/d1/log", m.LogEvent(m.Header(2), m.LogLevel.INFO, "t", "e", "forged"))
        drone.publish("sewerdrone/d1/log", ev)
        assert wait_for(lambda: len(got) > n, 3)
        assert all(e.message != "forged" for e in got)
    finally:
        for link in (intruder, gs, drone):
            link.close()


def test_missing_certificates_name_the_file(tmp_path):
    with pytest.raises(SettingsError, match="ca.pem is missing"):
        client_tls_config(tmp_path, "groundstation")


def test_private_keys_are_0600_from_their_first_byte(tmp_path, monkeypatch):
    """Each key file exists with rights 0600 before a byte is written (no chmod afterwards), whatever the
    umask, and an existing looser file at the path is replaced, not reused."""
    import os
    import stat

    from sewerdrone import secure

    seen = []
    real_write = os.write

    def spy_write(fd, data):
        seen.append(stat.S_IMODE(os.fstat(fd).st_mode))
        return real_write(fd, data)

    monkeypatch.setattr(secure.os, "write", spy_write)
    old_umask = os.umask(0)
    try:
        (tmp_path / "drone.key").write_text("old")
        os.chmod(tmp_path / "drone.key", 0o666)
        secure.make_dev_certificates(tmp_path, names=("router", "drone"))
    finally:
        os.umask(old_umask)
    assert seen and all(mode == 0o600 for mode in seen), [oct(x) for x in seen]
    for name in ("router", "drone"):
        assert stat.S_IMODE(os.stat(tmp_path / f"{name}.key").st_mode) == 0o600
        assert b"PRIVATE KEY" in (tmp_path / f"{name}.key").read_bytes()


def test_a_symlink_at_a_key_path_is_not_followed(tmp_path):
    from sewerdrone.secure import write_private_file

    victim = tmp_path / "victim"
    victim.write_text("keep me")
    (tmp_path / "k").symlink_to(victim)
    write_private_file(tmp_path / "k", b"secret")
    assert victim.read_text() == "keep me" and (tmp_path / "k").read_bytes() == b"secret"
    assert not (tmp_path / "k").is_symlink()
