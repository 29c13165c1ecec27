"""Validated settings objects, one per process; a wrong value raises SettingsError naming the field.

Settings come from keyword arguments, a TOML file (:func:`load_toml`) and ``SEWERDRONE_*``
environment variables, in that order of increasing precedence, never from import-time globals.
"""

from __future__ import annotations

import dataclasses
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sewerdrone.errors import SettingsError

DEFAULT_RENDEZVOUS = "tcp/127.0.0.1:7447"
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws)/[^:/\s]+:\d{1,5}$|^(tcp|udp|tls|quic|ws)/\[[0-9a-fA-F:]+\]:\d{1,5}$")
_NAME = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def check_name(field_name: str, value: str) -> str:
    """A drone id or node name: 1–64 letters, digits, '_' or '-'."""
    if not isinstance(value, str) or not _NAME.match(value):
        raise SettingsError(field_name, f"must be 1–64 letters, digits, '_' or '-', got {value!r}")
    return value


def check_range(field_name: str, value: Any, lo: float, hi: float) -> float:
    """A finite number within [lo, hi]."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SettingsError(field_name, f"must be a number, got {type(value).__name__}")
    if not (lo <= float(value) <= hi):
        raise SettingsError(field_name, f"must be within [{lo}, {hi}], got {value}")
    return float(value)


@dataclass(frozen=True)
class LinkSettings:
    """How a process joins the Zenoh network.

    ``mode`` "peer" (default: one machine, explicit loopback endpoints, multicast scouting off) or
    "client" (to a Zenoh router at ``connect``). ``lease_ms`` bounds how soon a lost peer is seen.
    ``extra_config`` holds raw Zenoh config paths (e.g. TLS files) set as they are.
    """

    drone_id: str = "drone1"
    mode: str = "peer"
    listen: tuple[str, ...] = (DEFAULT_RENDEZVOUS,)
    connect: tuple[str, ...] = (DEFAULT_RENDEZVOUS,)
    lease_ms: int = 2000
    extra_config: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_name("link.drone_id", self.drone_id)
        if self.mode not in ("peer", "client"):
            raise SettingsError("link.mode", f"must be 'peer' or 'client', got {self.mode!r}")
        for name in ("listen", "connect"):
            eps = getattr(self, name)
            if isinstance(eps, str) or not all(isinstance(e, str) for e in eps):
                raise SettingsError(f"link.{name}", "must be a list of endpoint strings")
            for e in eps:
                if not _ENDPOINT.match(e):
                    raise SettingsError(f"link.{name}", f"endpoint {e!r} is not of the form 'tcp/HOST:PORT'")
        if self.mode == "client" and not self.connect:
            raise SettingsError("link.connect", "client mode needs at least one router endpoint")
        if isinstance(self.lease_ms, bool) or not isinstance(self.lease_ms, int) or not 500 <= self.lease_ms <= 60000:
            raise SettingsError("link.lease_ms", f"must be an integer within [500, 60000], got {self.lease_ms!r}")

    @classmethod
    def from_mapping(cls, data: dict[str, Any], *, prefix: str = "link") -> "LinkSettings":
        """Build from a mapping (a TOML table); unknown keys are errors that name them."""
        return from_mapping(cls, data, prefix=prefix)

    @classmethod
    def from_env(cls, **overrides: Any) -> "LinkSettings":
        """Defaults, then ``SEWERDRONE_DRONE_ID``, ``SEWERDRONE_ZENOH_MODE``, ``SEWERDRONE_ZENOH_CONNECT``,
        ``SEWERDRONE_ZENOH_LISTEN`` (comma-separated), ``SEWERDRONE_TLS_DIR`` + ``SEWERDRONE_TLS_NAME`` (mutual
        TLS with that role's certificate, docs/deployment.md), then ``overrides`` (None values are skipped)."""
        values: dict[str, Any] = {}
        env = os.environ
        if env.get("SEWERDRONE_DRONE_ID"):
            values["drone_id"] = env["SEWERDRONE_DRONE_ID"]
        if env.get("SEWERDRONE_ZENOH_MODE"):
            values["mode"] = env["SEWERDRONE_ZENOH_MODE"]
        for var, name in (("SEWERDRONE_ZENOH_CONNECT", "connect"), ("SEWERDRONE_ZENOH_LISTEN", "listen")):
            if var in env:
                values[name] = tuple(e.strip() for e in env[var].split(",") if e.strip())
        if env.get("SEWERDRONE_TLS_DIR"):
            from sewerdrone.secure import client_tls_config

            values["extra_config"] = client_tls_config(env["SEWERDRONE_TLS_DIR"], env.get("SEWERDRONE_TLS_NAME", "drone"))
        values.update({k: v for k, v in overrides.items() if v is not None})
        for name in ("listen", "connect"):
            if name in values and not isinstance(values[name], tuple):
                values[name] = tuple(values[name])
        return cls(**values)


def from_mapping(cls: type, data: dict[str, Any], *, prefix: str) -> Any:
    """Build the frozen dataclass ``cls`` from ``data``, naming unknown keys and bad values."""
    if not isinstance(data, dict):
        raise SettingsError(prefix, f"must be a table, got {type(data).__name__}")
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise SettingsError(f"{prefix}.{unknown[0]}", f"unknown setting; allowed: {', '.join(sorted(names))}")
    kwargs = {}
    for k, v in data.items():
        kwargs[k] = tuple(v) if isinstance(v, list) else v
    try:
        return cls(**kwargs)
    except SettingsError:
        raise
    except (TypeError, ValueError) as exc:
        raise SettingsError(prefix, str(exc)) from exc


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; a missing file or bad syntax raises SettingsError naming the file."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError as exc:
        raise SettingsError(str(p), "file not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise SettingsError(str(p), f"invalid TOML: {exc}") from exc
