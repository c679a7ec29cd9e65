"""``farm secure init DIR``: a ready TLS deployment (issue 11, 23): a CA, certificates, Zenoh configs,
an ACL, the run key.

What it stops (docs/protocol.md, "Threats"): without a certificate from this CA nobody connects (mutual
TLS on every link). Each worker has a certificate of its own, and the ACL binds it to one worker id
(the id of the identity made with it): with it a peer may only do what that one worker does (say
hello, ask for work and task descriptions under its own id, put its own trajectories, declare its own
liveliness token, watch for coordinators). It cannot serve queries, pose as a coordinator, speak as
another worker or read other workers' traffic; one stolen certificate is one worker, and two ids need
two certificates. The coordinator is the Zenoh router workers connect to; its own session is not
subject to the ACL, which filters what arrives on links.

Files (keep ``ca.key`` off the farm: it makes new certificates):

- ``ca.pem``, ``ca.key``: the certificate authority;
- ``run.key``: the run key (farm/auth.py), which every member needs besides its certificate;
- ``router.pem``/``.key``: the coordinator's listening side (or a separate ``zenohd``), for the hosts given;
- ``coordinator.pem``/``.key``: a coordinator (or recorder) that connects to a separate router;
- ``coordinator.json5``, ``router.json5``, ``coordinator-client.json5``: Zenoh configs, with the ACL;
- ``workers/wK/``: worker K's bundle, to copy to its host whole: ``ca.pem``, ``worker.pem``/``.key``
  (its certificate), ``identity`` (its worker id and key), ``run.key`` and ``worker.json5``.
  ``farm secure add-worker DIR`` makes one more (and rewrites the ACL: restart the router).
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import shutil
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from farm.auth import AuthError, Identity, read_identity, write_identity, write_run_key

CA_NAME = "legfarm CA"
ROLES = ("router", "coordinator")
COMMON_NAMES = {"router": "legfarm-router", "coordinator": "legfarm-coordinator"}
DEFAULT_PORT = 7447
DEFAULT_WORKERS = 2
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


def worker_common_name(k: int) -> str:
    return f"legfarm-worker-{k}"


def acl(prefix: str, workers: dict[int, str]) -> dict[str, object]:
    """What each worker's link may carry, in and out (``workers``: index -> worker id, each bound to
    its own certificate); anything else is dropped (default deny)."""
    runs = f"{prefix}/runs"
    rules: list[dict[str, object]] = [
        {  # from any worker: watch for coordinators
            "id": "worker-watches",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["declare_liveliness_subscriber", "liveliness_query"],
            "key_exprs": [f"{runs}/*/coordinator"],
        },
        {  # to any worker: the coordinators' tokens and task descriptions (content-addressed)
            "id": "worker-sees",
            "permission": "allow",
            "flows": ["egress"],
            "messages": ["reply", "liveliness_token", "liveliness_query"],
            "key_exprs": [f"{runs}/*/task", f"{runs}/*/coordinator"],
        },
        {  # a coordinator connecting to a separate router: anything under the farm's prefix
            "id": "coordinator",
            "permission": "allow",
            "flows": ["ingress", "egress"],
            "messages": ALL_MESSAGES,
            "key_exprs": [f"{prefix}/**"],
        },
    ]
    subjects: list[dict[str, object]] = [
        {"id": "coordinators", "cert_common_names": [COMMON_NAMES["coordinator"]]}
    ]
    policies: list[dict[str, object]] = [{"rules": ["coordinator"], "subjects": ["coordinators"]}]
    for k, member in sorted(workers.items()):
        own = [f"{runs}/*/hello/{member}", f"{runs}/*/work/{member}"]
        rules += [
            {  # its hello and work queries under its own id, and task descriptions
                "id": f"w{k}-asks",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["query"],
                "key_exprs": [*own, f"{runs}/*/task"],
            },
            {  # its own trajectories, for the recorder (record/feed.py)
                "id": f"w{k}-trajectories",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["put"],
                "key_exprs": [f"{runs}/*/trajectories/{member}"],
            },
            {  # its own liveliness token (never one under runs/: it is no coordinator)
                "id": f"w{k}-token",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["liveliness_token"],
                "key_exprs": [f"{prefix}/workers/{member}"],
            },
            {  # the answers to its own queries
                "id": f"w{k}-answers",
                "permission": "allow",
                "flows": ["egress"],
                "messages": ["reply"],
                "key_exprs": own,
            },
        ]
        subjects.append({"id": f"w{k}", "cert_common_names": [worker_common_name(k)]})
        policies.append(
            {
                "rules": [f"w{k}-asks", f"w{k}-trajectories", f"w{k}-token", f"w{k}-answers",
                          "worker-watches", "worker-sees"],
                "subjects": [f"w{k}"],
            }
        )  # fmt: skip
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _tls(d: Path, cert: str, side: str) -> dict[str, object]:
    return {
        "root_ca_certificate": str(d / "ca.pem"),
        "enable_mtls": True,
        f"{side}_certificate": str(d / f"{cert}.pem"),
        f"{side}_private_key": str(d / f"{cert}.key"),
    }


def zenoh_configs(
    directory: Path, hosts: list[str], port: int, prefix: str, workers: dict[int, str]
) -> dict[str, dict[str, object]]:
    d = directory.resolve()
    listening: dict[str, object] = {
        "mode": "router",
        "listen": {"endpoints": [f"tls/0.0.0.0:{port}"]},
        "transport": {"link": {"tls": _tls(d, "router", "listen")}},
        "access_control": acl(prefix, workers),
    }
    return {
        "coordinator": listening,  # the usual topology: the coordinator is the router workers reach
        "router": listening,  # a separate zenohd in between (zenohd -c router.json5)
        "coordinator-client": {  # a coordinator (or a recorder) that connects to the router
            "mode": "client",
            "connect": {"endpoints": [f"tls/{hosts[0]}:{port}"]},
            "transport": {"link": {"tls": _tls(d, "coordinator", "connect")}},
        },
    }


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _settings(directory: Path) -> dict[str, Any]:
    """What `init` was given (hosts, port, validity, prefix), kept beside the files for add-worker."""
    path = directory / "secure.json"
    try:
        return dict(json.loads(path.read_text()))
    except (OSError, ValueError) as exc:
        raise SecureError(f"{path}: {exc} (a directory `farm secure init` made has it)") from None


def _workers(directory: Path) -> dict[int, str]:
    """Index -> worker id of every bundle under ``directory/workers``."""
    found: dict[int, str] = {}
    for bundle in sorted((directory / "workers").glob("w*")):
        if bundle.name[1:].isdigit() and (bundle / "identity").is_file():
            try:
                found[int(bundle.name[1:])] = read_identity(bundle / "identity").id
            except AuthError as exc:
                raise SecureError(str(exc)) from None
    return found


def _write_configs(directory: Path) -> list[Path]:
    settings = _settings(directory)
    workers = _workers(directory)
    written = []
    configs = zenoh_configs(directory, settings["hosts"], settings["port"], settings["prefix"], workers)
    for role, config in configs.items():
        path = directory / f"{role}.json5"
        path.write_text(json.dumps(config, indent=2) + "\n")
        written.append(path)
    return written


def _ca(directory: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    try:
        ca = x509.load_pem_x509_certificate((directory / "ca.pem").read_bytes())
        key = serialization.load_pem_private_key((directory / "ca.key").read_bytes(), None)
    except (OSError, ValueError) as exc:
        raise SecureError(
            f"{directory}: its CA cannot be read ({exc}); a new worker needs ca.pem and ca.key"
        ) from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise SecureError(f"{directory / 'ca.key'} is not the CA's key")
    return ca, key


def _add_bundle(directory: Path, k: int, ca: x509.Certificate, ca_key: ec.EllipticCurvePrivateKey) -> Path:
    """Worker ``k``'s bundle: its certificate, its identity, the run key, its Zenoh config."""
    settings = _settings(directory)
    bundle = directory / "workers" / f"w{k}"
    bundle.mkdir(parents=True)
    key = _key()
    name = worker_common_name(k)
    _write_cert(bundle / "worker.pem", _certificate(name, key, ca.subject, ca_key, settings["days"]))
    _write_key(bundle / "worker.key", key)
    (bundle / "ca.pem").write_bytes((directory / "ca.pem").read_bytes())
    shutil.copy2(directory / "run.key", bundle / "run.key")
    write_identity(bundle / "identity", f"w{k}")
    config = {
        "mode": "client",
        "connect": {"endpoints": [f"tls/{settings['hosts'][0]}:{settings['port']}"]},
        "transport": {"link": {"tls": _tls(bundle.resolve(), "worker", "connect")}},
    }
    (bundle / "worker.json5").write_text(json.dumps(config, indent=2) + "\n")
    return bundle


def init(
    directory: Path,
    hosts: list[str],
    port: int = DEFAULT_PORT,
    days: int = 825,
    prefix: str = "farm",
    workers: int = DEFAULT_WORKERS,
) -> list[Path]:
    """Write the CA, the certificates, the run key, ``workers`` worker bundles and the configs into
    ``directory`` (refusing to overwrite)."""
    if not hosts:
        raise SecureError("give at least one --host: the name or address workers reach the coordinator at")
    directory.mkdir(parents=True, exist_ok=True)
    if (directory / "ca.pem").exists():
        raise SecureError(f"{directory} already holds a CA (ca.pem); use another directory")
    ca_key = _key()
    ca = _certificate(CA_NAME, ca_key, _name(CA_NAME), ca_key, days, ca=True)
    written = [directory / "ca.pem", directory / "ca.key", directory / "run.key", directory / "secure.json"]
    _write_cert(written[0], ca)
    _write_key(written[1], ca_key)
    write_run_key(written[2])
    settings = {"hosts": hosts, "port": port, "days": days, "prefix": prefix}
    written[3].write_text(json.dumps(settings, indent=2) + "\n")
    for role in ROLES:
        key = _key()
        names = [*hosts, "localhost", "127.0.0.1"] if role == "router" else [COMMON_NAMES[role]]
        _write_cert(
            directory / f"{role}.pem",
            _certificate(COMMON_NAMES[role], key, ca.subject, ca_key, days, hosts=names),
        )
        _write_key(directory / f"{role}.key", key)
        written += [directory / f"{role}.pem", directory / f"{role}.key"]
    for k in range(workers):
        written.append(_add_bundle(directory, k, ca, ca_key))
    return written + _write_configs(directory)


def add_worker(directory: Path) -> Path:
    """One more worker bundle in a directory `init` made, and the ACL rewritten to admit it (a
    router that is running reads it when it starts again)."""
    ca, ca_key = _ca(directory)
    k = max(_workers(directory), default=-1) + 1
    bundle = _add_bundle(directory, k, ca, ca_key)
    _write_configs(directory)
    return bundle


def worker_bundles(directory: Path) -> list[Path]:
    """The worker bundles of a directory `init` made, in order (local workers take one each)."""
    return [directory / "workers" / f"w{k}" for k in sorted(_workers(directory))]


def worker_identity(bundle: Path) -> Identity:
    """The identity a worker bundle was made with (the one its certificate's ACL rules name)."""
    try:
        return read_identity(bundle / "identity")
    except AuthError as exc:
        raise SecureError(f"{bundle} is no worker bundle ({exc}); give --secure DIR/workers/wK") from None


def config_file(directory: Path, role: str) -> Path:
    """The Zenoh config of ``role`` ("coordinator", "worker", "router") in a directory made by
    :func:`init`, checked to be whole, its certificate paths pointed at the files beside it (the
    directory may have been copied to another host or path)."""
    path = directory / f"{role}.json5"
    if not path.is_file() and role == "worker" and (directory / "workers").is_dir():
        raise SecureError(
            f"{directory} is the coordinator's directory: "
            f"give a worker its own bundle, {directory}/workers/wK"
        )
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
