"""Fixtures of the ground station's tests: an app on an in-memory link with a fake drone as its peer."""

from __future__ import annotations

import socket
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fake_drone import FakeDrone  # noqa: E402

from groundstation.settings import GroundStationSettings  # noqa: E402
from sewerdrone.link import InMemoryLink, wait_for  # noqa: E402

OPERATOR = "op-Tk3f9QzLm2Pq7Rw8xY"
VIEWER = "vw-Hs82kdLq0PzX7mNc4B"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def settings() -> GroundStationSettings:
    return GroundStationSettings(port=0, token=OPERATOR, viewer_token=VIEWER, enable_3d=False)


@pytest.fixture
def bus():
    gs_link = InMemoryLink()
    drone_link = gs_link.peer()
    yield gs_link, drone_link
    drone_link.close()
    gs_link.close()


@pytest.fixture
def drone(bus):
    _, drone_link = bus
    d = FakeDrone(drone_link, "drone1", use_sim=False)
    yield d
    d.stop()


@pytest.fixture
def app_and_drone(settings, bus, drone):
    from groundstation.api.app import create_app

    gs_link, _ = bus
    app = create_app(settings, link=gs_link)
    drone.start()
    assert wait_for(lambda: app.state.gs.state.known("drone1"), 2.0)
    yield app, drone
    app.state.gs.close()


def auth(token: str = OPERATOR) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}
