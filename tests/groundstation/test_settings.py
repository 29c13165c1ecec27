import pytest

from groundstation.settings import GroundStationSettings
from sewerdrone.errors import SettingsError
from sewerdrone.settings import LinkSettings


@pytest.mark.parametrize("token", ["changeme", "changeme-changeme-1234", "password1234567890", "secretsecretsecret",
                                   "aaaaaaaaaaaaaaaaaaaaaa", "short-Tk3f", "ab12ab12ab12ab12ab12"])
def test_weak_tokens_are_refused(token):
    with pytest.raises(SettingsError) as exc:
        GroundStationSettings(token=token)
    assert exc.value.field == "groundstation.token"


def test_viewer_token_is_checked_and_must_differ():
    with pytest.raises(SettingsError, match="viewer_token"):
        GroundStationSettings(viewer_token="changeme")
    with pytest.raises(SettingsError, match="must differ"):
        GroundStationSettings(token="Xk3-9fQz_Lm2Pq7Rw8", viewer_token="Xk3-9fQz_Lm2Pq7Rw8")


def test_generated_token_is_random_and_strong():
    a = GroundStationSettings().with_generated_tokens().token
    b = GroundStationSettings().with_generated_tokens().token
    assert a != b and len(a) >= 16
    s = GroundStationSettings(token="Xk3-9fQz_Lm2Pq7Rw8")
    assert s.with_generated_tokens() is s


@pytest.mark.parametrize("kwargs, field", [
    ({"port": 70000}, "groundstation.port"),
    ({"port": True}, "groundstation.port"),
    ({"host": ""}, "groundstation.host"),
    ({"drone_ids": "drone1"}, "groundstation.drone_ids"),
    ({"drone_ids": ("bad/id",)}, "groundstation.drone_ids"),
    ({"cors_origins": ("not an origin",)}, "groundstation.cors_origins"),
    ({"command_rate_per_s": 0}, "groundstation.command_rate_per_s"),
    ({"request_timeout_s": 100}, "groundstation.request_timeout_s"),
])
def test_bad_values_name_the_field(kwargs, field):
    with pytest.raises(SettingsError) as exc:
        GroundStationSettings(**kwargs)
    assert exc.value.field == field


def test_from_mapping_builds_the_link():
    s = GroundStationSettings.from_mapping({"port": 9000, "drone_ids": ["d1"], "link": {"drone_id": "d1"}})
    assert s.port == 9000 and s.drone_ids == ("d1",) and isinstance(s.link, LinkSettings)
    with pytest.raises(SettingsError, match="unknown"):
        GroundStationSettings.from_mapping({"prot": 1})
