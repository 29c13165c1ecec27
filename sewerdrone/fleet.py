"""A fleet on one router: several drones and ground stations, each with its own rights.

One file, the *fleet file*, says who is in the fleet and who may command whom::

    # fleet.toml
    drones = ["d1", "d2"]

    [groundstations.gs-north]
    command = ["d1"]            # drones it may command (queries on sewerdrone/<id>/command, /target)
    # watch = ["d1", "d2"]      # drones it may see; default: every drone of the fleet

    [groundstations.gs-south]
    command = ["d2"]

From it, :func:`make_fleet_certificates` issues one certificate per member (its common name is the drone
id or the ground station's name), and :func:`fleet_access_control` builds the router's Zenoh
``access_control`` block (deny by default), so that at the router

- drone ``<id>`` may publish, hold liveliness tokens, declare subscribers and queryables and answer
  queries **only under its own keys** ``sewerdrone/<id>/**``, receives only what is under them, and never
  sends a query (a command or a target request) to anyone;
- a ground station may subscribe to ``sewerdrone/**`` but receives only its *watched* drones' data and
  liveliness, and may send a command or a target request (and hold the ground station's liveliness token
  ``sewerdrone/<id>/alive/groundstation`` the drone's failsafe watches) only for the drones it may
  *command*;
- every other certificate of the CA gets nothing.

Zenoh's access control matches a message's key expression by *inclusion* in a rule's key expressions,
so a subscription to ``sewerdrone/*/**`` needs a rule on ``sewerdrone/**``; what it delivers is limited
on the egress side, per concrete key. See docs/deployment.md §8.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sewerdrone import messages as m
from sewerdrone.errors import SettingsError
from sewerdrone.settings import check_name

log = logging.getLogger(__name__)

#: Names a fleet member may not take: the router's certificate and the CA's file.
RESERVED_NAMES = ("router", "ca")

#: The queryables a ground station uses to command a drone (``sewerdrone/<id>/<suffix>``).
COMMAND_KEYS = (m.Keys.COMMAND, m.Keys.TARGET)


@dataclass(frozen=True)
class GroundStationRights:
    """One ground station of the fleet.

    Attributes
    ----------
    name : str
        Its certificate's common name.
    command : tuple of str
        Drone ids it may command (commands and target requests).
    watch : tuple of str
        Drone ids whose data and liveliness it receives (always includes ``command``).
    """

    name: str
    command: tuple[str, ...]
    watch: tuple[str, ...]


@dataclass(frozen=True)
class Fleet:
    """The members of a fleet and the ground stations' rights (see the module's docstring).

    Attributes
    ----------
    drones : tuple of str
        Drone ids; each is also its certificate's common name.
    groundstations : tuple of GroundStationRights
    """

    drones: tuple[str, ...]
    groundstations: tuple[GroundStationRights, ...]

    def __post_init__(self) -> None:
        if isinstance(self.drones, str) or not self.drones:
            raise SettingsError("fleet.drones", "must be a non-empty list of drone ids")
        seen: set[str] = set()
        for d in self.drones:
            check_name("fleet.drones", d)
            _check_member_name("fleet.drones", d, seen)
        if not self.groundstations:
            raise SettingsError("fleet.groundstations", "the fleet needs at least one ground station")
        for g in self.groundstations:
            field = f"fleet.groundstations.{g.name}"
            check_name("fleet.groundstations", g.name)
            _check_member_name("fleet.groundstations", g.name, seen)
            for kind in ("command", "watch"):
                ids = getattr(g, kind)
                if isinstance(ids, str):
                    raise SettingsError(f"{field}.{kind}", "must be a list of drone ids, not one string")
                unknown = [d for d in ids if d not in self.drones]
                if unknown:
                    raise SettingsError(f"{field}.{kind}", f"{unknown[0]!r} is not a drone of the fleet "
                                                           f"({', '.join(self.drones)})")
            if not set(g.command) <= set(g.watch):
                raise SettingsError(f"{field}.watch", "must include every drone it may command")

    @property
    def names(self) -> tuple[str, ...]:
        """Every certificate's common name: the drones, the ground stations and ``router``."""
        return ("router", *self.drones, *(g.name for g in self.groundstations))

    def rights(self, groundstation: str) -> GroundStationRights:
        """The rights of one ground station; SettingsError naming it when it is not in the fleet."""
        for g in self.groundstations:
            if g.name == groundstation:
                return g
        raise SettingsError("fleet.groundstations", f"no ground station {groundstation!r} in the fleet "
                                                    f"({', '.join(g.name for g in self.groundstations)})")

    def may_command(self, groundstation: str, drone_id: str) -> bool:
        """Whether ``groundstation`` may command ``drone_id`` (what the router enforces)."""
        return drone_id in self.rights(groundstation).command


def _check_member_name(field: str, name: str, seen: set[str]) -> None:
    if name in RESERVED_NAMES:
        raise SettingsError(field, f"{name!r} is reserved (the router's certificate or the CA's file)")
    if name in seen:
        raise SettingsError(field, f"{name!r} is named twice in the fleet (drones and ground stations share "
                                   "one set of certificate names)")
    seen.add(name)


def fleet_from_mapping(data: Any) -> Fleet:
    """A :class:`Fleet` from a parsed fleet file (``{"drones": [...], "groundstations": {name: {...}}}``).

    Raises
    ------
    SettingsError
        Naming the field: unknown keys, a missing list, a drone that is not in the fleet, a reserved or
        repeated name.
    """
    if not isinstance(data, dict):
        raise SettingsError("fleet", f"must be a table, got {type(data).__name__}")
    unknown = sorted(set(data) - {"drones", "groundstations"})
    if unknown:
        raise SettingsError(f"fleet.{unknown[0]}", "unknown key; allowed: drones, groundstations")
    drones = data.get("drones")
    if not isinstance(drones, (list, tuple)) or not all(isinstance(d, str) for d in drones):
        raise SettingsError("fleet.drones", "must be a list of drone ids")
    gs_table = data.get("groundstations")
    if not isinstance(gs_table, dict) or not gs_table:
        raise SettingsError("fleet.groundstations", "must be a table of ground stations ([groundstations.NAME])")
    stations = []
    for name, entry in gs_table.items():
        field = f"fleet.groundstations.{name}"
        if not isinstance(entry, dict):
            raise SettingsError(field, "must be a table with 'command' (and optionally 'watch')")
        bad = sorted(set(entry) - {"command", "watch"})
        if bad:
            raise SettingsError(f"{field}.{bad[0]}", "unknown key; allowed: command, watch")
        command = entry.get("command")
        if not isinstance(command, (list, tuple)) or not all(isinstance(d, str) for d in command):
            raise SettingsError(f"{field}.command", "must be a list of drone ids (may be empty: watch only)")
        watch = entry.get("watch", list(drones))
        if not isinstance(watch, (list, tuple)) or not all(isinstance(d, str) for d in watch):
            raise SettingsError(f"{field}.watch", "must be a list of drone ids")
        stations.append(GroundStationRights(str(name), tuple(command), tuple(watch)))
    return Fleet(tuple(drones), tuple(stations))


def load_fleet(path: str | Path) -> Fleet:
    """Read a fleet file (TOML, or JSON when it ends in ``.json``); SettingsError naming the file or field."""
    p = Path(path)
    if p.suffix.lower() == ".json":
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise SettingsError(str(p), "file not found") from None
        except (ValueError, UnicodeDecodeError) as exc:
            raise SettingsError(str(p), f"invalid JSON: {exc}") from None
    else:
        from sewerdrone.settings import load_toml

        data = load_toml(p)
    return fleet_from_mapping(data)


# ---------------------------------------------------------------------------------------------
# The router's access control
# ---------------------------------------------------------------------------------------------

def _own(drone_id: str) -> list[str]:
    return [f"{m.ROOT}/{drone_id}/**"]


def fleet_access_control(fleet: Fleet) -> dict[str, Any]:
    """The router's ``access_control`` block for ``fleet`` (deny by default; see the module docstring).

    One subject per certificate common name, and one policy binding it to its own rules.
    """
    everything = [f"{m.ROOT}/**"]
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def rule(rid: str, flow: str, messages: list[str], keys: list[str]) -> str:
        rules.append({"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": keys})
        return rid

    for d in fleet.drones:
        own = _own(d)
        ids = [
            # what the drone sends: only under its own keys, and never a query
            rule(f"drone:{d}:in", "ingress",
                 ["put", "delete", "declare_subscriber", "declare_queryable", "reply", "liveliness_token",
                  "declare_liveliness_subscriber", "liveliness_query"], own),
            # what reaches it: its own keys only (its other processes' data, the ground stations'
            # commands and liveliness tokens on it)
            rule(f"drone:{d}:out", "egress", ["put", "delete", "query", "reply", "liveliness_token"], own),
            # others' subscriptions (e.g. a ground station's sewerdrone/*/**): its publishers' matching
            # status, so that it sends its video only when someone watches
            rule(f"drone:{d}:interest", "egress", ["declare_subscriber", "declare_liveliness_subscriber"], everything),
        ]
        subjects.append({"id": f"drone:{d}", "cert_common_names": [d]})
        policies.append({"rules": ids, "subjects": [f"drone:{d}"]})

    for g in fleet.groundstations:
        ids = [
            # it may ask for everything; the egress rules below decide what it gets
            rule(f"gs:{g.name}:declare", "ingress",
                 ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"], everything),
            # the drones' queryables (where its commands may go)
            rule(f"gs:{g.name}:queryables", "egress", ["declare_queryable"], everything),
        ]
        watched = [k for d in g.watch for k in _own(d)]
        if watched:
            ids.append(rule(f"gs:{g.name}:watch", "egress", ["put", "delete", "liveliness_token", "reply"], watched))
        commanded = [f"{m.ROOT}/{d}/{suffix}" for d in g.command for suffix in COMMAND_KEYS]
        if commanded:
            ids.append(rule(f"gs:{g.name}:command", "ingress", ["query"], commanded))
            ids.append(rule(f"gs:{g.name}:present", "ingress", ["liveliness_token"],
                            [f"{m.ROOT}/{d}/{m.Keys.ALIVE}/groundstation" for d in g.command]))
        subjects.append({"id": f"gs:{g.name}", "cert_common_names": [g.name]})
        policies.append({"rules": ids, "subjects": [f"gs:{g.name}"]})

    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def make_fleet_certificates(directory: str | Path, fleet: Fleet, *, hosts: tuple[str, ...] = ("localhost", "127.0.0.1"),
                            days: int = 365) -> Path:
    """A private CA and a certificate per member of ``fleet`` (``router``, each drone, each ground station)
    in ``directory`` (``<name>.pem`` 0644, ``<name>.key`` 0600 from its first byte)."""
    from sewerdrone.secure import make_dev_certificates

    return make_dev_certificates(directory, names=fleet.names, hosts=hosts, days=days)
