"""Zenoh across machines, secured: mutual TLS on every link and access control at the router.

Roles are certificate common names: ``router``, ``groundstation`` and one per drone (``drone``).
The router denies by default; the ground station may do everything; a drone may publish, subscribe,
hold liveliness tokens and *answer* queries, but may not *send* queries — so only the ground station
can command a drone (commands and targets are Zenoh queries). Any other certificate signed by the CA
gets nothing. See docs/deployment.md.

:func:`make_dev_certificates` writes a private CA and the role certificates (for trials and tests;
in the field, issue them from your own CA).

A fleet (several drones, each publishing only under its own keys, and ground stations with their own
rights) replaces the roles with one certificate per member: :mod:`sewerdrone.fleet`.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import stat
from pathlib import Path
from typing import Any

from sewerdrone.errors import SettingsError

ROLES = ("router", "groundstation", "drone")

#: Environment variables holding the tokens (never a command-line argument: ``ps`` shows those).
OPERATOR_TOKEN_ENV = "SEWERDRONE_OPERATOR_TOKEN"
VIEWER_TOKEN_ENV = "SEWERDRONE_VIEWER_TOKEN"
_MAX_TOKEN_FILE_BYTES = 4096


def read_token_file(path: str | os.PathLike, *, field_name: str = "token_file") -> str:
    """The token in ``path`` (one line; surrounding whitespace stripped).

    The file must be a regular file readable by its owner only (no group or other rights: 0600 or
    0400), like an SSH key; a looser one is refused, because anyone who can read it can fly the drone.

    Raises
    ------
    SettingsError
        Naming ``field_name``: missing file, not a regular file, rights too open, empty or too long.
    """
    p = os.fspath(path)
    try:
        # O_NOFOLLOW: check the file itself, not what a symlink points to today
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise SettingsError(field_name, f"{p}: no such file") from None
    except OSError as exc:
        raise SettingsError(field_name, f"{p}: cannot open it: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise SettingsError(field_name, f"{p}: not a regular file")
        mode = stat.S_IMODE(st.st_mode)
        if mode & 0o077:
            raise SettingsError(field_name, f"{p}: its rights are {mode:04o}; a token file must be readable by its owner "
                                            f"only (chmod 600 {p})")
        data = os.read(fd, _MAX_TOKEN_FILE_BYTES + 1)
    finally:
        os.close(fd)
    if len(data) > _MAX_TOKEN_FILE_BYTES:
        raise SettingsError(field_name, f"{p}: longer than {_MAX_TOKEN_FILE_BYTES} bytes: not a token file")
    try:
        token = data.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise SettingsError(field_name, f"{p}: not UTF-8 text") from None
    if not token:
        raise SettingsError(field_name, f"{p}: empty")
    if "\n" in token:
        raise SettingsError(field_name, f"{p}: holds more than one line; put only the token in it")
    return token


def token_from(*, token_file: str | os.PathLike | None, env_var: str, field_name: str,
               environ: dict[str, str] | None = None) -> str | None:
    """A token from ``token_file`` (preferred) or the environment variable ``env_var``; None if neither."""
    if token_file is not None:
        return read_token_file(token_file, field_name=field_name)
    env = os.environ if environ is None else environ
    value = env.get(env_var)
    return value.strip() if value and value.strip() else None

# Every message kind of Zenoh 1.x's access control.
_ALL_MESSAGES = [
    "put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
    "liveliness_token", "declare_liveliness_subscriber", "liveliness_query",
]


def make_dev_certificates(directory: str | Path, *, names: tuple[str, ...] = ROLES, hosts: tuple[str, ...] = ("localhost", "127.0.0.1"), days: int = 365) -> Path:
    """Write ``ca.pem`` and ``<name>.pem``/``<name>.key`` for each name (EC P-256) into ``directory``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "sewerdrone-ca")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    (out / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    sans: list[x509.GeneralName] = []
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        (out / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        write_private_file(out / f"{name}.key", key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
    return out


def write_private_file(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to a new file readable and writable by its owner only (0600) from its first byte.

    The file is created with that mode by ``os.open`` (a ``chmod`` after writing would leave a moment
    in which others could read it); an existing file is replaced, never reused with its old rights, and
    a symlink at ``path`` is not followed.
    """
    p = Path(path)
    try:
        if p.is_symlink() or p.exists():
            p.unlink()
    except OSError as exc:
        raise SettingsError(str(p), f"cannot replace it: {exc.strerror or exc}") from None
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    fd = os.open(p, flags, 0o600)
    try:
        os.fchmod(fd, 0o600)  # whatever the umask
        view = memoryview(data)
        while view:
            n = os.write(fd, view)
            view = view[n:]
    finally:
        os.close(fd)
    return p


def _files(cert_dir: str | Path, name: str) -> tuple[str, str, str]:
    d = Path(cert_dir)
    paths = (d / "ca.pem", d / f"{name}.pem", d / f"{name}.key")
    for p in paths:
        if not p.is_file():
            raise SettingsError("tls.cert_dir", f"{p} is missing (make them with `sewerdrone router --make-certs DIR`)")
    return tuple(str(p) for p in paths)  # type: ignore[return-value]


def access_control(*, groundstation_names: tuple[str, ...] = ("groundstation",), drone_names: tuple[str, ...] = ("drone",)) -> dict[str, Any]:
    """The router's ``access_control`` block: deny by default; only ground stations send queries."""
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {"id": "gs-all", "permission": "allow", "flows": ["ingress", "egress"], "messages": _ALL_MESSAGES, "key_exprs": ["sewerdrone/**"]},
            {
                "id": "drone-data", "permission": "allow", "flows": ["ingress", "egress"],
                "messages": [m for m in _ALL_MESSAGES if m != "query"], "key_exprs": ["sewerdrone/**"],
            },
            # the router forwards the ground station's queries *to* the drone (egress), never from it
            {"id": "drone-answer", "permission": "allow", "flows": ["egress"], "messages": ["query"], "key_exprs": ["sewerdrone/**"]},
        ],
        "subjects": [
            {"id": "groundstations", "cert_common_names": list(groundstation_names)},
            {"id": "drones", "cert_common_names": list(drone_names)},
        ],
        "policies": [
            {"rules": ["gs-all"], "subjects": ["groundstations"]},
            {"rules": ["drone-data", "drone-answer"], "subjects": ["drones"]},
        ],
    }


def router_config(cert_dir: str | Path, listen: list[str], *, acl: dict[str, Any] | None = None, **roles: Any) -> dict[str, Any]:
    """Config paths for a Zenoh router with mTLS and access control: ``acl`` (an ``access_control``
    block, e.g. :func:`sewerdrone.fleet.fleet_access_control`) or the roles' :func:`access_control`."""
    ca, cert, key = _files(cert_dir, "router")
    return {
        "mode": "router",
        "scouting/multicast/enabled": False,
        "listen/endpoints": list(listen),
        "transport/link/tls": {"root_ca_certificate": ca, "listen_private_key": key, "listen_certificate": cert, "enable_mtls": True},
        "access_control": acl if acl is not None else access_control(**roles),
    }


def client_tls_config(cert_dir: str | Path, name: str) -> dict[str, Any]:
    """``LinkSettings.extra_config`` for a process using certificate ``name``: a client connecting to a
    router, or a peer that also listens (both sides of every link then prove their certificate)."""
    ca, cert, key = _files(cert_dir, name)
    return {"transport/link/tls": {"root_ca_certificate": ca, "connect_private_key": key, "connect_certificate": cert,
                                   "listen_private_key": key, "listen_certificate": cert, "enable_mtls": True}}


#: Certificates of a private loopback deployment (:func:`make_peer_certificates`).
PEER_NAMES = ("groundstation", "drone")


def make_peer_certificates(directory: str | Path) -> Path:
    """A private CA and ``groundstation``/``drone`` certificates for peers on this machine (loopback).

    Peer mode on one machine: with every process on ``tls/127.0.0.1:PORT`` endpoints and mutual TLS
    from these certificates (``SEWERDRONE_TLS_DIR``), a local process that has no certificate of this CA
    (another user's, which cannot read the 0600 keys) cannot join the session: it can neither command
    the drone nor publish into it, nor pose as the rendezvous peer (each side checks the other's
    certificate). The CA's key is not kept.
    """
    return make_dev_certificates(directory, names=PEER_NAMES, hosts=("localhost", "127.0.0.1", "::1"))


def check_authenticated_endpoints(extra_config: dict[str, Any], listen: tuple[str, ...] | list[str]) -> None:
    """With mutual TLS configured, every listening endpoint must be ``tls/``: a ``tcp/`` listener beside
    it would let anyone in unauthenticated. SettingsError naming the endpoint otherwise."""
    tls = extra_config.get("transport/link/tls") if isinstance(extra_config, dict) else None
    if not (isinstance(tls, dict) and tls.get("enable_mtls")):
        return
    for ep in listen:
        if not str(ep).startswith("tls/"):
            raise SettingsError("link.listen", f"{ep!r} would accept unauthenticated peers beside mutual TLS: use tls/HOST:PORT")


def open_secure_router(cert_dir: str | Path, listen: list[str], **acl: Any) -> Any:
    """Open a Zenoh router session with mTLS and access control (arguments of :func:`router_config`);
    close it to stop."""
    import json

    import zenoh

    cfg = zenoh.Config()
    for path, value in router_config(cert_dir, listen, **acl).items():
        cfg.insert_json5(path, json.dumps(value))
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        from sewerdrone.errors import LinkError

        raise LinkError(f"could not start the secure Zenoh router on {listen}: {exc}") from exc
