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


# -- tokens from a file or the environment, never the command line; HTTPS files (issue 17 §4) ---------

import os  # noqa: E402

from groundstation.settings import read_token_file, token_from  # noqa: E402

GOOD = "Xk3-9fQz_Lm2Pq7Rw8yZ"


def _file(tmp_path, text, mode):
    p = tmp_path / "token"
    p.write_text(text)
    p.chmod(mode)
    return p


@pytest.mark.parametrize("mode", [0o600, 0o400])
def test_a_token_file_readable_by_its_owner_only_is_read(tmp_path, mode):
    assert read_token_file(_file(tmp_path, GOOD + "\n", mode)) == GOOD


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660, 0o666])
def test_a_looser_token_file_is_refused_with_its_rights(tmp_path, mode):
    p = _file(tmp_path, GOOD, mode)
    with pytest.raises(SettingsError, match=f"{mode:04o}.*chmod 600") as exc:
        read_token_file(p, field_name="--token-file")
    assert exc.value.field == "--token-file"


@pytest.mark.parametrize("text, why", [("", "empty"), ("  \n", "empty"), (GOOD + "\nsecond", "more than one line"),
                                       ("x" * 5000, "longer than")])
def test_bad_token_files_say_why(tmp_path, text, why):
    with pytest.raises(SettingsError, match=why):
        read_token_file(_file(tmp_path, text, 0o600))


def test_missing_directory_and_symlinked_token_files_are_refused(tmp_path):
    with pytest.raises(SettingsError, match="no such file"):
        read_token_file(tmp_path / "nope")
    with pytest.raises(SettingsError, match="not a regular file|cannot open"):
        read_token_file(tmp_path)
    target = _file(tmp_path, GOOD, 0o600)
    link = tmp_path / "link"
    link.symlink_to(target)
    with pytest.raises(SettingsError, match="cannot open"):
        read_token_file(link)  # O_NOFOLLOW: the rights checked are those of the file read


def test_token_from_prefers_the_file_then_the_environment(tmp_path):
    p = _file(tmp_path, GOOD, 0o600)
    env = {"SEWERDRONE_OPERATOR_TOKEN": "Env-9fQz_Lm2Pq7Rw8yZ"}
    assert token_from(token_file=p, env_var="SEWERDRONE_OPERATOR_TOKEN", field_name="f", environ=env) == GOOD
    assert token_from(token_file=None, env_var="SEWERDRONE_OPERATOR_TOKEN", field_name="f", environ=env) == "Env-9fQz_Lm2Pq7Rw8yZ"
    assert token_from(token_file=None, env_var="SEWERDRONE_OPERATOR_TOKEN", field_name="f", environ={}) is None


def test_https_needs_both_files_and_a_private_key(tmp_path):
    from sewerdrone.secure import make_dev_certificates

    certs = make_dev_certificates(tmp_path, names=("groundstation",))
    cert, key = str(certs / "groundstation.pem"), str(certs / "groundstation.key")
    assert GroundStationSettings(tls_cert=cert, tls_key=key).scheme == "https"
    assert GroundStationSettings().scheme == "http"
    with pytest.raises(SettingsError) as exc:
        GroundStationSettings(tls_cert=cert)
    assert exc.value.field == "groundstation.tls_key"
    with pytest.raises(SettingsError) as exc:
        GroundStationSettings(tls_key=key)
    assert exc.value.field == "groundstation.tls_cert"
    with pytest.raises(SettingsError, match="no such file"):
        GroundStationSettings(tls_cert=str(tmp_path / "missing.pem"), tls_key=key)
    os.chmod(key, 0o644)
    with pytest.raises(SettingsError, match="owner only") as exc:
        GroundStationSettings(tls_cert=cert, tls_key=key)
    assert exc.value.field == "groundstation.tls_key"
