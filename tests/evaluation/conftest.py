"""The descent tests' forward model (a ToF camera looking into a known shaft) serves the harness tests too;
``px4_stand_in``: ``sewerdrone sim --autopilot-only`` in another process, the stand-in for PX4 SITL."""

import socket
import subprocess
import sys

import pytest

from tests.conftest import free_port
from tests.onboard.descent.conftest import info, pose, render  # noqa: F401  (pytest fixtures)


@pytest.fixture
def px4_stand_in():
    """``(offboard_port, gcs_port)`` of a running stand-in (UDP on 127.0.0.1; udpin URLs for the bridge
    and the simulator's pose); stopped after the test."""
    a, b = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    proc = subprocess.Popen(
        [sys.executable, "-c", "import sys; from sewerdrone.cli import main; sys.exit(main())", "sim", "--autopilot-only",
         "--mavlink", f"udpout:127.0.0.1:{a}", "--gcs-mavlink", f"udpout:127.0.0.1:{b}", "--duration", "400"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    try:
        yield a, b
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
