"""``sewerdrone groundstation``: serves its page before any drone is on the link and prints the URL."""

from __future__ import annotations

import re
import signal
import subprocess
import sys

import httpx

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
    r = subprocess.run([sys.executable, "-m", "sewerdrone.cli", "groundstation", "--token", "changeme", "--no-3d"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "placeholder" in r.stderr
