"""Validated settings of the ground station (one frozen object per process, no import-time globals)."""

from __future__ import annotations

import os
import re
import secrets
import stat
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from sewerdrone.secure import OPERATOR_TOKEN_ENV, VIEWER_TOKEN_ENV, read_token_file, token_from  # noqa: F401 (re-exported)
from sewerdrone.settings import LinkSettings, SettingsError, check_name, check_range, from_mapping

#: Tokens nobody should ever deploy: refused whatever their length.
_PLACEHOLDERS = ("changeme", "password", "secret", "token", "admin", "default", "test", "example",
                 "placeholder", "operator", "viewer", "x", "a", "0", "1234", "12345678", "abc", "abcd", "qwerty")
_MIN_TOKEN_CHARS = 16
_ORIGIN = re.compile(r"^https?://[A-Za-z0-9.\-\[\]:]+$")

def _check_tls_file(field_name: str, value: str | Path | None, *, private: bool) -> None:
    if value is None:
        return
    if not isinstance(value, (str, Path)) or not str(value):
        raise SettingsError(field_name, f"must be a path, got {type(value).__name__}")
    p = Path(value)
    if not p.is_file():
        raise SettingsError(field_name, f"{p}: no such file")
    if private:
        mode = stat.S_IMODE(p.stat().st_mode)
        if mode & 0o077:
            raise SettingsError(field_name, f"{p}: a private key must be readable by its owner only, its rights are "
                                            f"{mode:04o} (chmod 600 {p})")


def _check_token(field_name: str, value: str | None) -> str | None:
    """A secret token: at least 16 characters, not a placeholder, not repetitive."""
    if value is None:
        return None
    if not isinstance(value, str):
        raise SettingsError(field_name, f"must be a string, got {type(value).__name__}")
    norm = re.sub(r"[^a-z0-9]", "", value.lower())
    if "changeme" in norm or any(re.fullmatch(f"({p})+[0-9]*", norm) for p in _PLACEHOLDERS):
        raise SettingsError(field_name, "is a placeholder; use a random token (secrets.token_urlsafe)")
    if len(value) < _MIN_TOKEN_CHARS:
        raise SettingsError(field_name, f"must be at least {_MIN_TOKEN_CHARS} characters, got {len(value)}")
    if len(set(value)) < 6:
        raise SettingsError(field_name, "is too repetitive to be a secret (fewer than 6 distinct characters)")
    if any(c.isspace() for c in value) or not value.isprintable():
        raise SettingsError(field_name, "must not contain spaces or control characters")
    return value


@dataclass(frozen=True)
class GroundStationSettings:
    """How the ground station serves the operator.

    Parameters
    ----------
    host, port : str, int
        Where the page, the API and the 3D relay listen (one port; 0 = a free port, for tests).
    token : str or None
        The operator's token (commands, targets, the 3D view). None: one is generated at start
        (:meth:`with_generated_tokens`) and printed with the page's URL.
    viewer_token : str or None
        Optional read-only token: watch the page, no commands, no targets, no 3D relay.
    link : LinkSettings
        The Zenoh link (``link.drone_id`` is only a default; drones are found by liveliness).
    log_dir : str or None
        Where mission logs live (listed under ``/api/missions``).
    record : bool
        Record everything on the link, and the operator's requests with their replies, into a new
        MCAP file in ``log_dir`` (one per ground-station run).
    drone_ids : tuple of str
        Serve only these drones; empty = every drone found by its liveliness token.
    command_drones : tuple of str or None
        In a fleet (docs/deployment.md §8): the drones this ground station's certificate may command,
        from the fleet file; the page shows the others as watch-only (the router refuses their commands
        anyway). None: not in a fleet, every drone served may be commanded.
    cors_origins : tuple of str
        Extra origins allowed by CORS (the page's own origin needs none).
    viser_port : int
        Port of the internal viser server on 127.0.0.1 (0 = free port); reached through ``/viser-ws``.
    enable_3d : bool
        Run the viser 3D scene.
    command_rate_per_s, command_burst : float, int
        Rate limit of non-safety commands per operator (HOLD and ABORT are never limited).
    request_timeout_s : float
        How long a command or target request waits for the drone's reply.
    tls_cert, tls_key : str or None
        Serve the page over HTTPS with this certificate chain and private key (PEM; the key readable by
        its owner only); the login cookie is then ``Secure``. Both or neither.
    """

    host: str = "127.0.0.1"
    port: int = 8080
    token: str | None = None
    viewer_token: str | None = None
    link: LinkSettings = field(default_factory=LinkSettings)
    log_dir: str | None = None
    record: bool = False
    drone_ids: tuple[str, ...] = ()
    command_drones: tuple[str, ...] | None = None
    cors_origins: tuple[str, ...] = ()
    viser_port: int = 0
    enable_3d: bool = True
    command_rate_per_s: float = 2.0
    command_burst: int = 5
    request_timeout_s: float = 2.0
    tls_cert: str | None = None
    tls_key: str | None = None

    @property
    def tls(self) -> bool:
        """Whether the page is served over HTTPS."""
        return self.tls_cert is not None

    @property
    def scheme(self) -> str:
        return "https" if self.tls else "http"

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host or any(c.isspace() for c in self.host):
            raise SettingsError("groundstation.host", f"must be a host name or address, got {self.host!r}")
        for name in ("port", "viser_port"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 65535:
                raise SettingsError(f"groundstation.{name}", f"must be an integer port within [0, 65535], got {v!r}")
        _check_token("groundstation.token", self.token)
        _check_token("groundstation.viewer_token", self.viewer_token)
        if self.token is not None and self.viewer_token is not None and self.token == self.viewer_token:
            raise SettingsError("groundstation.viewer_token", "must differ from the operator token")
        if not isinstance(self.link, LinkSettings):
            raise SettingsError("groundstation.link", f"must be LinkSettings, got {type(self.link).__name__}")
        if self.log_dir is not None and not isinstance(self.log_dir, (str, Path)):
            raise SettingsError("groundstation.log_dir", f"must be a path, got {type(self.log_dir).__name__}")
        if not isinstance(self.record, bool):
            raise SettingsError("groundstation.record", "must be true or false")
        if self.record and self.log_dir is None:
            raise SettingsError("groundstation.record", "needs log_dir: where to write the mission log")
        if isinstance(self.drone_ids, str):
            raise SettingsError("groundstation.drone_ids", "must be a list of drone ids, not one string")
        for d in self.drone_ids:
            check_name("groundstation.drone_ids", d)
        if self.command_drones is not None:
            if isinstance(self.command_drones, str):
                raise SettingsError("groundstation.command_drones", "must be a list of drone ids, not one string")
            for d in self.command_drones:
                check_name("groundstation.command_drones", d)
        if isinstance(self.cors_origins, str):
            raise SettingsError("groundstation.cors_origins", "must be a list of origins, not one string")
        for o in self.cors_origins:
            if not isinstance(o, str) or not _ORIGIN.match(o):
                raise SettingsError("groundstation.cors_origins", f"{o!r} is not an origin like 'http://host:port'")
        if not isinstance(self.enable_3d, bool):
            raise SettingsError("groundstation.enable_3d", "must be true or false")
        check_range("groundstation.command_rate_per_s", self.command_rate_per_s, 0.1, 100.0)
        if isinstance(self.command_burst, bool) or not isinstance(self.command_burst, int) or not 1 <= self.command_burst <= 100:
            raise SettingsError("groundstation.command_burst", f"must be an integer within [1, 100], got {self.command_burst!r}")
        check_range("groundstation.request_timeout_s", self.request_timeout_s, 0.05, 30.0)
        if (self.tls_cert is None) != (self.tls_key is None):
            missing = "tls_key" if self.tls_key is None else "tls_cert"
            raise SettingsError(f"groundstation.{missing}", "HTTPS needs both a certificate (tls_cert) and its key (tls_key)")
        _check_tls_file("groundstation.tls_cert", self.tls_cert, private=False)
        _check_tls_file("groundstation.tls_key", self.tls_key, private=True)

    def with_generated_tokens(self) -> "GroundStationSettings":
        """A copy whose operator token is set (a fresh ``secrets.token_urlsafe(24)`` when it was None)."""
        if self.token is not None:
            return self
        return replace(self, token=secrets.token_urlsafe(24))

    @classmethod
    def from_mapping(cls, data: dict[str, Any], *, prefix: str = "groundstation") -> "GroundStationSettings":
        """Build from a mapping (a TOML table); a ``link`` sub-table becomes :class:`LinkSettings`."""
        data = dict(data)
        if "link" in data and isinstance(data["link"], dict):
            data["link"] = LinkSettings.from_mapping(data["link"], prefix=f"{prefix}.link")
        return from_mapping(cls, data, prefix=prefix)
