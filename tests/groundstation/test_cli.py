"""``sewerdrone groundstation``: serves its page before any drone is on the link and prints the URL."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys

import httpx
import pytest

from conftest import free_port


def test_cli_prints_the_url_with_the_token_and_serves_without_a_drone():
    zport = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "sewerdrone.cli", "groundstation", "--port", "0", "--no-3d",
         "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--zenoh-connect", f"tcp/127.0.0.1:{zport}"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        line = proc.stdout.readline()
        match = re.search(r"(http://127\.0\.0\.1:\d+)/\?token=(\S+)", line)
        assert match, line
        base, token = match.groups()
        assert len(token) >= 16
        assert "Operator token (generated)" in proc.stdout.readline()
        r = httpx.get(f"{base}/?token={token}", follow_redirects=True)
        assert r.status_code == 200 and "<canvas id=\"camera\"" in r.text
        assert httpx.get(f"{base}/api/drones", headers={"Authorization": f"Bearer {token}"}).json() == {"drones": []}
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_cli_refuses_a_placeholder_token():
    env = dict(os.environ, SEWERDRONE_OPERATOR_TOKEN="changeme")
    r = subprocess.run([sys.executable, "-m", "sewerdrone.cli", "groundstation", "--no-3d"],
                       capture_output=True, text=True, timeout=30, env=env)
    assert r.returncode == 2 and "placeholder" in r.stderr


@pytest.mark.parametrize("option", ["--token", "--viewer-token"])
def test_cli_refuses_a_token_on_the_command_line(option):
    r = subprocess.run([sys.executable, "-m", "sewerdrone.cli", "groundstation", option, "Xk3-9fQz_Lm2Pq7Rw8yZ", "--no-3d"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "ps" in r.stderr and "-file" in r.stderr and "SEWERDRONE_" in r.stderr


def test_cli_refuses_a_token_file_others_can_read(tmp_path):
    p = tmp_path / "token"
    p.write_text("Xk3-9fQz_Lm2Pq7Rw8yZ\n")
    p.chmod(0o644)
    r = subprocess.run([sys.executable, "-m", "sewerdrone.cli", "groundstation", "--token-file", str(p), "--no-3d"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "0644" in r.stderr and "chmod 600" in r.stderr


def _serve(args, env=None):
    zport = free_port()
    return subprocess.Popen(
        [sys.executable, "-m", "sewerdrone.cli", "groundstation", "--port", "0", "--no-3d",
         "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--zenoh-connect", f"tcp/127.0.0.1:{zport}", *args],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)


def _stop(proc):
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()


@pytest.mark.parametrize("source", ["file", "env"])
def test_cli_takes_the_token_from_a_private_file_or_the_environment(tmp_path, source):
    tok = "Xk3-9fQz_Lm2Pq7Rw8yZ"
    env = dict(os.environ)
    env.pop("SEWERDRONE_OPERATOR_TOKEN", None)
    if source == "file":
        p = tmp_path / "token"
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        os.write(fd, (tok + "\n").encode())
        os.close(fd)
        args = ["--token-file", str(p)]
    else:
        env["SEWERDRONE_OPERATOR_TOKEN"] = tok
        args = []
    proc = _serve(args, env)
    try:
        line = proc.stdout.readline()
        match = re.search(r"(http://127\.0\.0\.1:\d+)/\?token=(\S+)", line)
        assert match and match.group(2) == tok, line
        with open(f"/proc/{proc.pid}/cmdline", "rb") as f:
            assert tok.encode() not in f.read()  # what `ps` shows
        base = match.group(1)
        assert httpx.get(f"{base}/api/drones", headers={"Authorization": f"Bearer {tok}"}).status_code == 200
        assert httpx.get(f"{base}/api/drones", params={"token": tok}).status_code == 401
    finally:
        _stop(proc)


def test_cli_serves_https_with_a_secure_cookie(tmp_path):
    from sewerdrone.secure import make_dev_certificates

    certs = make_dev_certificates(tmp_path, names=("groundstation",))
    env = dict(os.environ, SEWERDRONE_OPERATOR_TOKEN="Xk3-9fQz_Lm2Pq7Rw8yZ")
    proc = _serve(["--tls-cert", str(certs / "groundstation.pem"), "--tls-key", str(certs / "groundstation.key")], env)
    try:
        line = proc.stdout.readline()
        match = re.search(r"(https://127\.0\.0\.1:\d+)/\?token=(\S+)", line)
        assert match, line
        base, tok = match.groups()
        import ssl

        with httpx.Client(verify=ssl.create_default_context(cafile=str(certs / "ca.pem"))) as c:
            r = c.get(f"{base}/?token={tok}", follow_redirects=False)
            assert r.status_code == 303 and "Secure" in r.headers["set-cookie"]
            assert c.get(f"{base}/api/drones", headers={"Authorization": f"Bearer {tok}"}).json() == {"drones": []}
        with pytest.raises(httpx.HTTPError):
            httpx.get(f"{base.replace('https', 'http')}/api/health", timeout=3)  # no plain HTTP on that port
    finally:
        _stop(proc)
