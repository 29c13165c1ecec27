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


# -- the replay app (its transport controls need the operator, issue 17 §4) and the rate limits ------


class _FuzzReplay:
    """A ReplayControl that validates as the log's Replayer does (ValueError naming the argument)."""

    start_ns, end_ns = 1_700_000_000_000_000_000, 1_700_000_060_000_000_000

    def __init__(self) -> None:
        self.pos, self.speed, self.playing = self.start_ns, 1.0, False

    def play(self) -> None:
        self.playing = True

    def pause(self) -> None:
        self.playing = False

    def set_speed(self, x: float) -> None:
        if not 0.25 <= x <= 16:
            raise ValueError(f"speed must be within [0.25, 16], got {x}")
        self.speed = float(x)

    def seek(self, t_ns: int) -> None:
        if not self.start_ns <= t_ns <= self.end_ns:
            raise ValueError(f"t_ns must lie within the log, got {t_ns}")
        self.pos = int(t_ns)

    def step(self, n_frames: int) -> None:
        self.pos = min(self.end_ns, max(self.start_ns, self.pos + int(n_frames) * 66_666_667))

    def status(self) -> dict:
        return {"position_ns": self.pos, "start_ns": self.start_ns, "end_ns": self.end_ns, "playing": self.playing,
                "speed": self.speed, "live": False}

    def events(self) -> list:
        return [{"t_ns": self.start_ns, "kind": "state", "text": "IDLE"}]


_VIEWER = "vw-Hs82kdLq0PzX7mNc4B"
_replay_app = create_app(GroundStationSettings(token=OPERATOR, viewer_token=_VIEWER, enable_3d=False), link=InMemoryLink(),
                         replay=_FuzzReplay())
replay_schema = schemathesis.openapi.from_asgi("/openapi.json", _replay_app)


@replay_schema.parametrize()
@settings(max_examples=15, suppress_health_check=list(HealthCheck), deadline=None)
def test_the_replay_api_never_fails_whoever_asks(case):
    """As the operator, as a viewer (403 on the controls) and with no token (401): never a 5xx."""
    for token in (OPERATOR, _VIEWER, None):
        case.headers = {k: v for k, v in (case.headers or {}).items() if k.lower() != "authorization"}
        if token is not None:
            case.headers["Authorization"] = f"Bearer {token}"
        response = case.call(app=_replay_app) if hasattr(case, "call") else case.call_asgi()
        assert response.status_code < 500, (token is None, response.text)
        controls = ("/api/replay/play", "/api/replay/pause", "/api/replay/speed", "/api/replay/seek", "/api/replay/step")
        if token == _VIEWER and case.method.upper() == "POST" and case.path in controls:
            # never done for a viewer: 403, or 400/422 for a body refused before the role is checked
            assert response.status_code in (400, 403, 422), response.text


_limited_link = InMemoryLink()
_limited_drone = FakeDrone(_limited_link.peer(), use_sim=False)
_limited_app = create_app(GroundStationSettings(token=OPERATOR, enable_3d=False, command_rate_per_s=0.1, command_burst=2,
                                                request_timeout_s=0.2), link=_limited_link)
limited_schema = schemathesis.openapi.from_asgi("/openapi.json", _limited_app)


@limited_schema.include(path_regex=r"/api/drones/\{drone_id\}/(targets|commands)").parametrize()
@settings(max_examples=15, suppress_health_check=list(HealthCheck), deadline=None)
def test_rate_limited_targets_and_commands_answer_429_not_5xx(case):
    _limited_drone.start() if not getattr(_limited_drone, "_started_for_fuzz", False) else None
    _limited_drone._started_for_fuzz = True
    case.headers = {**(case.headers or {}), "Authorization": f"Bearer {OPERATOR}"}
    response = case.call_and_validate(excluded_checks=[positive_data_acceptance])
    assert response.status_code < 500, response.text
