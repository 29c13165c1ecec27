"""Property-based fuzzing of the HTTP API from its own OpenAPI schema: no input gives a 5xx, and every
answer is a documented status code with a body that matches the schema."""

from __future__ import annotations

import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis.checks import positive_data_acceptance  # noqa: E402

from conftest import OPERATOR  # noqa: E402
from fake_drone import FakeDrone  # noqa: E402
from groundstation.api.app import create_app  # noqa: E402
from groundstation.settings import GroundStationSettings  # noqa: E402
from sewerdrone.link import InMemoryLink  # noqa: E402

_link = InMemoryLink()
_drone = FakeDrone(_link.peer(), use_sim=False)
_app = create_app(GroundStationSettings(token=OPERATOR, enable_3d=False, command_rate_per_s=100, command_burst=100,
                                        request_timeout_s=0.2), link=_link)
schema = schemathesis.openapi.from_asgi("/openapi.json", _app)


@pytest.fixture(scope="module", autouse=True)
def _drone_on_the_link():
    _drone.start()
    yield
    _drone.stop()
    _app.state.gs.close()


@schema.parametrize()
@settings(max_examples=25, suppress_health_check=list(HealthCheck), deadline=None)
def test_api_never_fails_on_any_input(case):
    case.headers = {**(case.headers or {}), "Authorization": f"Bearer {OPERATOR}"}
    # Schema-valid requests for drones that are not on the link are rightly 404: not a failure.
    response = case.call_and_validate(excluded_checks=[positive_data_acceptance])
    assert response.status_code < 500, response.text
