"""Zenoh across machines, secured: mutual TLS on every link and access control at the router.

Roles are certificate common names: ``router``, ``groundstation`` and one per drone (``drone``).
The router denies by default; the ground station may do everything; a drone may publish, subscribe,
hold liveliness tokens and *answer* queries, but may not *send* queries — so only the ground station
can command a drone (commands and targets are Zenoh queries). Any other certificate signed by the CA
gets nothing. See docs/deployment.md.

:func:`make_dev_certificates` writes a private CA and the role certificates (for trials and tests;
in the field, issue them from your own CA).
"""

from __future__ import annotations

import datetime
import ipaddress
from pathlib import Path
from typing import Any

from sewerdrone.errors import SettingsError

ROLES = ("router", "groundstation", "drone")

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
        keyfile = out / f"{name}.key"
        keyfile.write_bytes(
            key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
        )
        keyfile.chmod(0o600)
    return out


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


def router_config(cert_dir: str | Path, listen: list[str], **acl: Any) -> dict[str, Any]:
    """Config paths for a Zenoh router with mTLS and access control."""
    ca, cert, key = _files(cert_dir, "router")
    return {
        "mode": "router",
        "scouting/multicast/enabled": False,
        "listen/endpoints": list(listen),
        "transport/link/tls": {"root_ca_certificate": ca, "listen_private_key": key, "listen_certificate": cert, "enable_mtls": True},
        "access_control": access_control(**acl),
    }


def client_tls_config(cert_dir: str | Path, name: str) -> dict[str, Any]:
    """``LinkSettings.extra_config`` for a client connecting with certificate ``name``."""
    ca, cert, key = _files(cert_dir, name)
    return {"transport/link/tls": {"root_ca_certificate": ca, "connect_private_key": key, "connect_certificate": cert, "enable_mtls": True}}


def open_secure_router(cert_dir: str | Path, listen: list[str], **acl: Any) -> Any:
    """Open a Zenoh router session with mTLS and access control; close it to stop."""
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
