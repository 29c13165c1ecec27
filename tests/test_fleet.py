"""The fleet file and the router's access control built from it (sewerdrone.fleet), without a network;
the real router is in tests/test_fleet_router.py."""

from __future__ import annotations

import stat

import pytest

from sewerdrone.errors import SettingsError
from sewerdrone.fleet import fleet_access_control, fleet_from_mapping, load_fleet
from sewerdrone.link import key_matches

FLEET = {"drones": ["d1", "d2", "d3"],
         "groundstations": {"north": {"command": ["d1", "d2"]}, "south": {"command": ["d3"], "watch": ["d3"]}}}


def _includes(rule_key: str, key: str) -> bool:
    """Zenoh's ACL matches by inclusion; for the concrete keys used here that is a match."""
    return key_matches(rule_key, key)


def _allowed(acl, subject_cn, flow, message, key):
    subj = [s["id"] for s in acl["subjects"] if subject_cn in s["cert_common_names"]]
    rule_ids = {r for p in acl["policies"] if set(p["subjects"]) & set(subj) for r in p["rules"]}
    for r in acl["rules"]:
        if r["id"] in rule_ids and flow in r["flows"] and message in r["messages"] and r["permission"] == "allow":
            if any(_includes(k, key) for k in r["key_exprs"]):
                return True
    return False


def test_a_fleet_file_in_toml_and_its_defaults(tmp_path):
    p = tmp_path / "fleet.toml"
    p.write_text('drones = ["d1", "d2"]\n[groundstations.gs1]\ncommand = ["d1"]\n[groundstations.gs2]\ncommand = []\nwatch = ["d2"]\n')
    f = load_fleet(p)
    assert f.drones == ("d1", "d2")
    assert f.rights("gs1").watch == ("d1", "d2")  # watches every drone by default
    assert f.may_command("gs1", "d1") and not f.may_command("gs1", "d2") and not f.may_command("gs2", "d2")
    assert f.names == ("router", "d1", "d2", "gs1", "gs2")


def test_a_fleet_file_in_json(tmp_path):
    p = tmp_path / "fleet.json"
    p.write_text('{"drones": ["a"], "groundstations": {"g": {"command": ["a"]}}}')
    assert load_fleet(p).may_command("g", "a")


@pytest.mark.parametrize("data, field", [
    ({"drones": [], "groundstations": {"g": {"command": []}}}, "fleet.drones"),
    ({"drones": "d1", "groundstations": {"g": {"command": []}}}, "fleet.drones"),
    ({"drones": ["d/1"], "groundstations": {"g": {"command": []}}}, "fleet.drones"),
    ({"drones": ["d1"], "groundstations": {}}, "fleet.groundstations"),
    ({"drones": ["d1"], "groundstations": {"g": {"command": ["d9"]}}}, "fleet.groundstations.g.command"),
    ({"drones": ["d1"], "groundstations": {"g": {"command": "d1"}}}, "fleet.groundstations.g.command"),
    ({"drones": ["d1", "d2"], "groundstations": {"g": {"command": ["d1"], "watch": ["d2"]}}}, "fleet.groundstations.g.watch"),
    ({"drones": ["d1"], "groundstations": {"g": {"command": [], "fly": True}}}, "fleet.groundstations.g.fly"),
    ({"drones": ["d1"], "groundstations": {"d1": {"command": []}}}, "fleet.groundstations"),  # one name, two members
    ({"drones": ["router"], "groundstations": {"g": {"command": []}}}, "fleet.drones"),  # the router's certificate
    ({"drones": ["d1"], "groundstations": {"g": {"command": []}}, "extra": 1}, "fleet.extra"),
])
def test_bad_fleet_files_name_the_field(data, field):
    with pytest.raises(SettingsError) as exc:
        fleet_from_mapping(data)
    assert exc.value.field == field, str(exc.value)


def test_bad_fleet_file_syntax_names_the_file(tmp_path):
    p = tmp_path / "f.toml"
    p.write_text("drones = [")
    with pytest.raises(SettingsError, match="f.toml"):
        load_fleet(p)
    with pytest.raises(SettingsError, match="not found"):
        load_fleet(tmp_path / "missing.json")


def test_each_drone_publishes_only_under_its_own_keys():
    acl = fleet_access_control(fleet_from_mapping(FLEET))
    assert acl["default_permission"] == "deny" and acl["enabled"]
    for msg in ("put", "delete", "liveliness_token", "declare_queryable", "declare_subscriber", "reply"):
        assert _allowed(acl, "d1", "ingress", msg, "sewerdrone/d1/mission/state")
        assert not _allowed(acl, "d1", "ingress", msg, "sewerdrone/d2/mission/state")
        assert not _allowed(acl, "d1", "ingress", msg, "other/d1/x")
    # and never queries anyone, itself included
    assert not _allowed(acl, "d1", "ingress", "query", "sewerdrone/d1/command")
    assert not _allowed(acl, "d1", "ingress", "query", "sewerdrone/d2/command")
    # what reaches it: only its own keys
    assert _allowed(acl, "d1", "egress", "query", "sewerdrone/d1/command")
    assert not _allowed(acl, "d1", "egress", "put", "sewerdrone/d2/vehicle/state")


def test_each_groundstation_commands_and_watches_by_its_rights():
    acl = fleet_access_control(fleet_from_mapping(FLEET))
    for key in ("sewerdrone/d1/command", "sewerdrone/d2/target"):
        assert _allowed(acl, "north", "ingress", "query", key)
        assert not _allowed(acl, "south", "ingress", "query", key)
    assert _allowed(acl, "south", "ingress", "query", "sewerdrone/d3/command")
    assert not _allowed(acl, "north", "ingress", "query", "sewerdrone/d3/command")
    assert not _allowed(acl, "north", "ingress", "query", "sewerdrone/d1/vehicle/state")  # only the command keys
    # the liveliness token the drone's failsafe watches: only from a ground station that may command it
    assert _allowed(acl, "north", "ingress", "liveliness_token", "sewerdrone/d1/alive/groundstation")
    assert not _allowed(acl, "north", "ingress", "liveliness_token", "sewerdrone/d3/alive/groundstation")
    assert not _allowed(acl, "north", "ingress", "liveliness_token", "sewerdrone/d1/alive/onboard")
    # watching: north all three (by default), south d3 only
    assert all(_allowed(acl, "north", "egress", "put", f"sewerdrone/{d}/vehicle/state") for d in ("d1", "d2", "d3"))
    assert not _allowed(acl, "south", "egress", "put", "sewerdrone/d1/vehicle/state")
    assert not _allowed(acl, "south", "egress", "liveliness_token", "sewerdrone/d1/alive/onboard")
    # a ground station publishes nothing
    assert not _allowed(acl, "north", "ingress", "put", "sewerdrone/d1/mission/state")
    # a name outside the fleet gets nothing
    assert not any(_allowed(acl, "intruder", f, msg, "sewerdrone/d1/command")
                   for f in ("ingress", "egress") for msg in ("put", "query", "declare_subscriber"))


def test_router_make_certs_for_a_fleet(tmp_path):
    from sewerdrone.cli import main

    p = tmp_path / "fleet.toml"
    p.write_text('drones = ["d1", "d2"]\n[groundstations.gs1]\ncommand = ["d1"]\n')
    assert main(["router", "--make-certs", str(tmp_path / "certs"), "--fleet", str(p)]) == 0
    names = {f.name for f in (tmp_path / "certs").iterdir()}
    assert names == {"ca.pem", *(f"{n}.{ext}" for n in ("router", "d1", "d2", "gs1") for ext in ("pem", "key"))}
    assert all(stat.S_IMODE((tmp_path / "certs" / f"{n}.key").stat().st_mode) == 0o600 for n in ("d1", "gs1"))
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    cert = x509.load_pem_x509_certificate((tmp_path / "certs" / "d2.pem").read_bytes())
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "d2"  # its common name is its id


def test_router_refuses_a_bad_fleet_file(tmp_path, caplog):
    from sewerdrone.cli import main

    p = tmp_path / "fleet.toml"
    p.write_text('drones = ["d1"]\n[groundstations.gs1]\ncommand = ["d7"]\n')
    assert main(["router", "--make-certs", str(tmp_path / "c"), "--fleet", str(p)]) == 2
    assert "d7" in caplog.text and not (tmp_path / "c").exists()
    assert main(["router", "--fleet", str(p)]) == 2  # neither --make-certs nor --tls-dir


def test_groundstation_fleet_rights_need_its_certificate_name(tmp_path, monkeypatch, capsys):
    from sewerdrone.cli import main

    p = tmp_path / "fleet.toml"
    p.write_text('drones = ["d1"]\n[groundstations.gs1]\ncommand = ["d1"]\n')
    for var in ("SEWERDRONE_TLS_DIR", "SEWERDRONE_TLS_NAME"):
        monkeypatch.delenv(var, raising=False)
    assert main(["groundstation", "--fleet", str(p), "--port", "0"]) == 2
    assert "SEWERDRONE_TLS_NAME" in capsys.readouterr().err
    monkeypatch.setenv("SEWERDRONE_TLS_DIR", str(tmp_path))
    monkeypatch.setenv("SEWERDRONE_TLS_NAME", "gs9")
    assert main(["groundstation", "--fleet", str(p), "--port", "0"]) == 2
    assert "no ground station 'gs9'" in capsys.readouterr().err


def test_groundstation_settings_command_drones():
    from groundstation.settings import GroundStationSettings

    assert GroundStationSettings(command_drones=("d1",)).command_drones == ("d1",)
    assert GroundStationSettings().command_drones is None
    with pytest.raises(SettingsError, match="command_drones"):
        GroundStationSettings(command_drones="d1")
    with pytest.raises(SettingsError, match="command_drones"):
        GroundStationSettings(command_drones=("d/1",))


def test_router_prints_the_fleets_access_control(tmp_path, capsys):
    import json

    from sewerdrone.cli import main

    p = tmp_path / "fleet.toml"
    p.write_text('drones = ["d1", "d2"]\n[groundstations.gs1]\ncommand = ["d1"]\n')
    assert main(["router", "--fleet", str(p), "--print-acl"]) == 0
    acl = json.loads(capsys.readouterr().out)["access_control"]
    assert acl == fleet_access_control(load_fleet(p))
    assert main(["router", "--print-acl"]) == 2
