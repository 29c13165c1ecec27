"""Shared test fixtures: free ports and Zenoh link settings on loopback."""

from __future__ import annotations

import socket

import pytest

from sewerdrone.settings import LinkSettings


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port that was free a moment ago on 127.0.0.1."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def zenoh_settings() -> LinkSettings:
    """Peer-mode settings with a private rendezvous port, so tests never meet each other."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    return LinkSettings(drone_id="testdrone", listen=(ep,), connect=(ep,))
