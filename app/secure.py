"""``farm secure init DIR``: a ready TLS deployment (issue 11): a CA, certificates, Zenoh configs, an ACL.

What it stops (docs/protocol.md, "Threats"): without a certificate from this CA nobody connects (mutual
TLS on every link); with a worker's certificate a peer may only do what a worker does (ask for work and
task descriptions, declare its own liveliness token, watch for coordinators), so it cannot serve work
queries, pose as a coordinator or read other workers' traffic. The coordinator is the Zenoh router
workers connect to; its own session is not subject to the ACL, which filters what arrives on links.

Files (keep ``ca.key`` off the farm: it makes new certificates):

- ``ca.pem``, ``ca.key``: the certificate authority;
- ``router.pem``/``.key``: the coordinator's listening side (or a separate ``zenohd``), for the hosts given;
- ``coordinator.pem``/``.key``: a coordinator that connects to a separate router;
- ``worker.pem``/``.key``: every worker host;
- ``coordinator.json5``, ``worker.json5``, ``router.json5``: Zenoh configs using them, with the ACL.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

CA_NAME = "legfarm CA"
ROLES = ("router", "coordinator", "worker")
COMMON_NAMES = {"router": "legfarm-router", "coordinator": "legfarm-coordinator", "worker": "legfarm-worker"}
DEFAULT_PORT = 7447
WORKER_RULES = ("worker-asks", "worker-trajectories", "worker-token", "worker-watches", "worker-out")
ALL_MESSAGES = [
    "put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
    "liveliness_token", "liveliness_query", "declare_liveliness_subscriber",
]  # fmt: skip


class SecureError(ValueError):
    """A secure directory that cannot be used; the text says why."""


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
    )
    path.chmod(0o600)


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _certificate(
    subject: str,
    key: ec.EllipticCurvePrivateKey,
    issuer: x509.Name,
    issuer_key: ec.EllipticCurvePrivateKey,
    days: int,
    ca: bool = False,
    hosts: list[str] | None = None,
) -> x509.Certificate:
    now = datetime.datetime.now(datetime.UTC)
    b = (
        x509.CertificateBuilder()
        .subject_name(_name(subject))
        .issuer_name(issuer)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True)
    )
    if ca:
        b = b.add_extension(
            x509.KeyUsage(True, False, False, False, False, True, True, False, False), critical=True
        )
    else:
        usages = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
        b = b.add_extension(x509.ExtendedKeyUsage(usages), critical=False)
        names: list[x509.GeneralName] = []
        for host in hosts or [subject]:
            try:
                names.append(x509.IPAddress(ipaddress.ip_address(host)))
            except ValueError:
                names.append(x509.DNSName(host))
        b = b.add_extension(x509.SubjectAlternativeName(names), critical=False)
    return b.sign(issuer_key, hashes.SHA256())


def acl(prefix: str = "farm") -> dict[str, object]:
    """What a worker's link may carry, in and out; anything else is dropped (default deny)."""
    runs, workers = f"{prefix}/runs", f"{prefix}/workers"
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {  # from a worker: ask for work and task descriptions
                "id": "worker-asks",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["query"],
                "key_exprs": [f"{runs}/*/work", f"{runs}/*/task"],
            },
            {  # from a worker: its trajectories, for the recorder (record/feed.py)
                "id": "worker-trajectories",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["put"],
                "key_exprs": [f"{runs}/*/trajectories/*"],
            },
            {  # from a worker: its own liveliness token (never one under runs/: it is no coordinator)
                "id": "worker-token",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["liveliness_token"],
                "key_exprs": [f"{workers}/*"],
            },
            {  # from a worker: watch for coordinators
                "id": "worker-watches",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["declare_liveliness_subscriber", "liveliness_query"],
                "key_exprs": [f"{runs}/*/coordinator"],
            },
            {  # to a worker: the answers to its queries and the coordinators' tokens
                "id": "worker-out",
                "permission": "allow",
                "flows": ["egress"],
                "messages": ["reply", "liveliness_token", "liveliness_query"],
                "key_exprs": [f"{runs}/*/work", f"{runs}/*/task", f"{runs}/*/coordinator"],
            },
            {  # a coordinator connecting to a separate router: anything under the farm's prefix
                "id": "coordinator",
                "permission": "allow",
                "flows": ["ingress", "egress"],
                "messages": ALL_MESSAGES,
                "key_exprs": [f"{prefix}/**"],
            },
        ],
        "subjects": [
            {"id": "workers", "cert_common_names": [COMMON_NAMES["worker"]]},
            {"id": "coordinators", "cert_common_names": [COMMON_NAMES["coordinator"]]},
        ],
        "policies": [
            {"rules": [*WORKER_RULES], "subjects": ["workers"]},
            {"rules": ["coordinator"], "subjects": ["coordinators"]},
        ],
    }


def zenoh_configs(directory: Path, hosts: list[str], port: int, prefix: str) -> dict[str, dict[str, object]]:
    d = directory.resolve()

    def tls(role: str, side: str) -> dict[str, object]:
        return {
            "root_ca_certificate": str(d / "ca.pem"),
            "enable_mtls": True,
            f"{side}_certificate": str(d / f"{role}.pem"),
            f"{side}_private_key": str(d / f"{role}.key"),
        }

    listening: dict[str, object] = {
        "mode": "router",
        "listen": {"endpoints": [f"tls/0.0.0.0:{port}"]},
        "transport": {"link": {"tls": tls("router", "listen")}},
        "access_control": acl(prefix),
    }
    return {
        "coordinator": listening,  # the usual topology: the coordinator is the router workers reach
        "router": listening,  # a separate zenohd in between (zenohd -c router.json5)
        "worker": {
            "mode": "client",
            "connect": {"endpoints": [f"tls/{hosts[0]}:{port}"]},
            "transport": {"link": {"tls": tls("worker", "connect")}},
        },
        "coordinator-client": {  # a coordinator that connects to the separate router
            "mode": "client",
            "connect": {"endpoints": [f"tls/{hosts[0]}:{port}"]},
            "transport": {"link": {"tls": tls("coordinator", "connect")}},
        },
    }


def init(
    directory: Path, hosts: list[str], port: int = DEFAULT_PORT, days: int = 825, prefix: str = "farm"
) -> list[Path]:
    """Write the CA, the certificates and the configs into ``directory`` (refusing to overwrite)."""
    if not hosts:
        raise SecureError("give at least one --host: the name or address workers reach the coordinator at")
    directory.mkdir(parents=True, exist_ok=True)
    if (directory / "ca.pem").exists():
        raise SecureError(f"{directory} already holds a CA (ca.pem); use another directory")
    ca_key = _key()
    ca = _certificate(CA_NAME, ca_key, _name(CA_NAME), ca_key, days, ca=True)
    written = [directory / "ca.pem", directory / "ca.key"]
    written[0].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    _write_key(written[1], ca_key)
    for role in ROLES:
        key = _key()
        names = [*hosts, "localhost", "127.0.0.1"] if role == "router" else [COMMON_NAMES[role]]
        cert = _certificate(COMMON_NAMES[role], key, ca.subject, ca_key, days, hosts=names)
        (directory / f"{role}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_key(directory / f"{role}.key", key)
        written += [directory / f"{role}.pem", directory / f"{role}.key"]
    for role, config in zenoh_configs(directory, hosts, port, prefix).items():
        path = directory / f"{role}.json5"
        path.write_text(json.dumps(config, indent=2) + "\n")
        written.append(path)
    return written


def config_file(directory: Path, role: str) -> Path:
    """The Zenoh config of ``role`` ("coordinator", "worker", "router") in a directory made by
    :func:`init`, checked to be whole, its certificate paths pointed at the files beside it (the
    directory may have been copied to another host or path)."""
    path = directory / f"{role}.json5"
    if not path.is_file():
        raise SecureError(f"{path} does not exist: make the directory with `farm secure init {directory}`")
    try:
        config = json.loads(path.read_text())
        tls = config["transport"]["link"]["tls"]
    except (ValueError, KeyError, TypeError) as exc:
        raise SecureError(f"{path} is not a config `farm secure init` wrote ({exc!r})") from None
    d = directory.resolve()
    for key, value in list(tls.items()):
        if key.endswith(("_certificate", "_private_key")):
            local = d / Path(str(value)).name
            if not local.is_file():
                raise SecureError(f"{local} is missing: copy it with {path.name}")
            tls[key] = str(local)
    text = json.dumps(config, indent=2) + "\n"
    if text != path.read_text():
        path.write_text(text)
    return path
