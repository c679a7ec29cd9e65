"""Who speaks on the bus (docs/protocol.md, "Authentication"): the run key, identities, sessions.

- **The run key**: 32 secret bytes every member of a run holds (its coordinator, workers, recorder,
  the other islands). ``farm secure init`` makes one, or a coordinator on its first start; its local
  workers and recorder get it from the coordinator. An ``--open`` run uses :data:`OPEN_KEY`, which
  everyone knows.
- **An identity**: an X25519 key pair; its id is a name and the fingerprint of the public key, so an
  id cannot be claimed without the private key.
- **A session**: joining a run, a member sends its public key and a nonce (:func:`hello`); the run's
  coordinator answers with its own (one key pair a run) and a nonce. Both derive the session key by
  HKDF from the X25519 secret, salted with the run key: only the holders of the two private keys, and
  only if both hold the run key, can make it. The coordinator's answer carries a proof made with that
  key, so a member follows only a coordinator that holds the run key; the member's first message
  proves the member the same way.
- **Every message after that** is sealed (:meth:`Session.seal`): its body, the sender's id, a sequence
  number and a MAC over them (keyed BLAKE2b, 16 bytes). A reply is sealed with the number of the
  request it answers. A message that does not open (:meth:`Session.open`) is a stranger's, a replay
  or damaged, and is dropped: nothing a sniffer sees buys it anything.

The functions are pure (no I/O): the roles call them around their own sessions on the bus.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import struct
import threading
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey, X25519PublicKey
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

KEY_BYTES = 32
NONCE_BYTES = 16
MAC_BYTES = 16
OPEN_KEY = bytes(KEY_BYTES)  # the run key of an --open run: known to everyone, so it proves nothing
RUN_KEY_ENV = "LEGFARM_RUN_KEY"  # the run key in hex, for a process started with it
RUN_KEY_FILE_ENV = "LEGFARM_RUN_KEY_FILE"  # a file that holds it (default: default_run_key_path())
# a local worker's identity, "id hex-private-key", as its coordinator made it: the coordinator knows
# the id before the worker speaks, and takes that worker's results unchecked (coordinator/checks.py)
WORKER_IDENTITY_ENV = "LEGFARM_WORKER_IDENTITY"
ROLES = ("worker", "recorder")
# the one answer the coordinator gives without a session (unsealed): the member must say hello first
NO_SESSION = "no session: say hello first (docs/protocol.md, Authentication)"
# a sealed message: b"S6", the member id's length (1 byte), the sequence number (8, little-endian)
_MAGIC = b"S6"
_HEADER = struct.Struct("<2sBQ")
# a handshake is a small map; its caps keep a hostile one from costing more than its bytes
_ENVELOPE_LIMITS = {"max_array_len": 0, "max_map_len": 8, "max_str_len": 256, "max_ext_len": 0}


class AuthError(ValueError):
    """A message or key that does not authenticate; the text says why (never a secret)."""


# -- the run key ---------------------------------------------------------------------------------------
def default_run_key_path(environ: Mapping[str, str] | None = None) -> Path:
    env = os.environ if environ is None else environ
    base = env.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "legfarm" / "run.key"


def read_run_key(path: Path) -> bytes:
    """The run key in ``path`` (64 hex digits); AuthError naming the file if it is not one."""
    try:
        text = path.read_text().strip()
    except OSError as exc:
        raise AuthError(f"run key {path}: {exc.strerror or exc}") from None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES:
        raise AuthError(f"run key {path}: expected {2 * KEY_BYTES} hex digits")
    return key


def write_run_key(path: Path) -> bytes:
    """A new run key, in a file only its owner may read."""
    key = secrets.token_bytes(KEY_BYTES)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    return key


def run_key_from_environment(environ: Mapping[str, str] | None = None) -> tuple[bytes, str] | None:
    """The run key a process was given (``LEGFARM_RUN_KEY``, else ``LEGFARM_RUN_KEY_FILE``, else the
    default file if it exists), with where it came from; None if none is there."""
    env = os.environ if environ is None else environ
    text = env.get(RUN_KEY_ENV)
    if text:
        try:
            key = bytes.fromhex(text.strip())
        except ValueError:
            key = b""
        if len(key) != KEY_BYTES:
            raise AuthError(f"{RUN_KEY_ENV}: expected {2 * KEY_BYTES} hex digits")
        return key, RUN_KEY_ENV
    path = Path(env[RUN_KEY_FILE_ENV]) if env.get(RUN_KEY_FILE_ENV) else default_run_key_path(env)
    if env.get(RUN_KEY_FILE_ENV) or path.exists():
        return read_run_key(path), str(path)
    return None


# -- identities ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Identity:
    """A member's key pair; its id ends with the fingerprint of the public key."""

    id: str
    private: X25519PrivateKey = field(repr=False)

    @property
    def public(self) -> bytes:
        return self.private.public_key().public_bytes_raw()


def fingerprint(public: bytes) -> str:
    return hashlib.sha256(public).hexdigest()[:16]  # 64 bits: a second preimage is out of reach


def owns(member_id: str, public: bytes) -> bool:
    """Whether ``member_id`` is the id of the public key ``public``."""
    return member_id.endswith("-" + fingerprint(public))


_NOT_IN_IDS = "/*$?#"  # Zenoh's key-expression separators and wildcards, and its reserved characters


def new_identity(name: str) -> Identity:
    clean = "".join("_" if c in _NOT_IN_IDS else c for c in name)[:100] or "member"
    private = X25519PrivateKey.generate()
    return Identity(f"{clean}-{fingerprint(private.public_key().public_bytes_raw())}", private)


def write_identity(path: Path, name: str) -> Identity:
    """A new identity kept in ``path`` (its id and private key; only its owner may read it): a worker
    whose certificate the ACL binds to this one id (app/secure.py)."""
    identity = new_identity(name)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(identity_text(identity) + "\n")
    return identity


def identity_text(identity: Identity) -> str:
    """``identity`` as one line, its id and private key: what :func:`parse_identity` reads."""
    return f"{identity.id} {identity.private.private_bytes_raw().hex()}"


def parse_identity(text: str, source: str) -> Identity:
    """The identity :func:`identity_text` wrote; AuthError naming ``source`` if it is not one."""
    try:
        member, private_hex = text.split()
        private = X25519PrivateKey.from_private_bytes(bytes.fromhex(private_hex))
    except ValueError:
        raise AuthError(f"{source}: expected an id and {2 * KEY_BYTES} hex digits") from None
    if not owns(member, private.public_key().public_bytes_raw()):
        raise AuthError(f"{source}: id {member!r} is not the id of its key")
    if any(c in member for c in _NOT_IN_IDS):  # an id is part of key expressions (farm/bus.py)
        raise AuthError(f"{source}: id {member!r} holds one of {_NOT_IN_IDS!r}")
    return Identity(member, private)


def read_identity(path: Path) -> Identity:
    """The identity in ``path``; AuthError naming the file if it is not one."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise AuthError(f"identity {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise AuthError(f"identity {path}: not text") from None
    return parse_identity(text, f"identity {path}")


# -- sessions --------------------------------------------------------------------------------------
@dataclass
class Session:
    """The shared key of one member and the run's coordinator, and the numbers each side has used."""

    key: bytes = field(repr=False)
    member: str  # the member's id
    role: str
    sent: int = 0  # the last sequence number this side sealed
    received: int = 0  # the last one it opened: a replay (or an older message) does not open again

    def _mac(self, kind: bytes, seq: int, body: bytes) -> bytes:
        head = kind + b"\0" + self.member.encode() + b"\0" + seq.to_bytes(8, "little")
        h = hashlib.blake2b(head, key=self.key, digest_size=MAC_BYTES)
        h.update(body)  # not concatenated: a body of megabytes is not copied
        return h.digest()

    def seal(self, kind: str, body: bytes, seq: int | None = None) -> bytes:
        """An envelope of ``body``: a request gets the next number, a reply the request's (``seq``)."""
        if seq is None:
            self.sent += 1
            seq = self.sent
        member = self.member.encode()
        mac = self._mac(kind.encode(), seq, body)
        return b"".join((_HEADER.pack(_MAGIC, len(member), seq), member, mac, body))

    def open(
        self, kind: str, data: bytes, reply_to: int | None = None, max_body: int = 16 << 20
    ) -> tuple[int, bytes]:
        """(sequence number, body) of an envelope sealed by the other side; AuthError otherwise. A
        request must carry a number above every one opened before; a reply the one of its request.
        An envelope of more than ``max_body`` bytes is refused before it is decoded."""
        member, seq, body, mac = _envelope(data, max_body)
        if member != self.member:
            raise AuthError(f"sealed for {member!r}, not {self.member!r}")
        if not hmac.compare_digest(mac, self._mac(kind.encode(), seq, body)):
            raise AuthError("its MAC does not verify")
        if reply_to is not None:
            if seq != reply_to:
                raise AuthError(f"it answers request {seq}, not {reply_to}")
        elif seq <= self.received:
            raise AuthError(f"sequence number {seq} was used before (a replay?)")
        else:
            self.received = seq
        return seq, body


def _envelope(data: bytes, max_body: int = 16 << 20) -> tuple[str, int, bytes, bytes]:
    """(member, sequence number, body, MAC) of a sealed message: a fixed header (magic, the
    member id's length, the number), the id, the MAC, the body; read by slicing, nothing unpacked."""
    if len(data) > max_body + 512:
        raise AuthError(f"{len(data)} bytes, more than a message of this kind may have")
    if len(data) < _HEADER.size or data[:2] != _MAGIC:
        raise AuthError("not a sealed message")
    _, n, seq = _HEADER.unpack_from(data)
    start = _HEADER.size
    if len(data) < start + n + MAC_BYTES:
        raise AuthError("not a sealed message")
    try:
        member = data[start : start + n].decode()
    except UnicodeDecodeError:
        raise AuthError("not a sealed message") from None
    if not 0 < seq < 2**63:
        raise AuthError("its sequence number is not one")
    mac = data[start + n : start + n + MAC_BYTES]
    return member, seq, data[start + n + MAC_BYTES :], mac


def sealed_by(data: bytes, max_body: int = 16 << 20) -> str | None:
    """The member id an envelope names (not yet checked: look its session up with it), or None."""
    try:
        return _envelope(data, max_body)[0]
    except AuthError:
        return None


# -- the handshake ---------------------------------------------------------------------------------
def _transcript(
    run: str, role: str, member: str, m_pub: bytes, m_nonce: bytes, c_pub: bytes, c_nonce: bytes
) -> bytes:
    return hashlib.sha256(
        b"\0".join([run.encode(), role.encode(), member.encode(), m_pub, m_nonce, c_pub, c_nonce])
    ).digest()


def _session_key(shared: bytes, run_key: bytes, transcript: bytes) -> bytes:
    return HKDF(hashes.SHA256(), KEY_BYTES, salt=run_key, info=b"legfarm session v6" + transcript).derive(
        shared
    )


def _proof(key: bytes, transcript: bytes) -> bytes:
    return hashlib.blake2b(b"coordinator\0" + transcript, key=key, digest_size=MAC_BYTES).digest()


@dataclass(frozen=True)
class Hello:
    """A member's half of a handshake: what it sent, to check the coordinator's answer against."""

    run: str
    role: str
    identity: Identity = field(repr=False)
    nonce: bytes

    def payload(self) -> bytes:
        return msgpack.packb(
            {
                "run": self.run,
                "role": self.role,
                "id": self.identity.id,
                "pub": self.identity.public,
                "nonce": self.nonce,
            },
            use_bin_type=True,
        )

    def finish(self, answer: bytes, run_key: bytes) -> Session:
        """The session, if ``answer`` is the run's coordinator's (it proves it holds the run key);
        AuthError otherwise."""
        obj = _small_map(answer, "hello answer")
        c_pub, c_nonce, proof = obj.get("pub"), obj.get("nonce"), obj.get("proof")
        if not (isinstance(c_pub, bytes) and len(c_pub) == KEY_BYTES and isinstance(c_nonce, bytes)):
            raise AuthError("hello answer: no public key and nonce")
        if obj.get("run") != self.run or not isinstance(proof, bytes):
            raise AuthError("hello answer: another run's, or without a proof")
        shared = _exchange(self.identity.private, c_pub)
        t = _transcript(
            self.run, self.role, self.identity.id, self.identity.public, self.nonce, c_pub, c_nonce
        )
        key = _session_key(shared, run_key, t)
        if not hmac.compare_digest(proof, _proof(key, t)):
            raise AuthError("hello answer: its proof does not verify (a stranger, or another run key)")
        return Session(key, self.identity.id, self.role)


def _exchange(own: X25519PrivateKey, public: bytes) -> bytes:
    try:
        return own.exchange(X25519PublicKey.from_public_bytes(public))
    except ValueError:  # a low-order point (all zeros): the shared secret would be known to all
        raise AuthError("a public key that is no X25519 key of a peer") from None


def hello(run: str, role: str, identity: Identity) -> Hello:
    return Hello(run, role, identity, secrets.token_bytes(NONCE_BYTES))


def answer_hello(run: str, request: bytes, own: X25519PrivateKey, run_key: bytes) -> tuple[Session, bytes]:
    """The coordinator's half: the member's session and the answer to send; AuthError for a hello
    that is not one (another run's, an id that is not its key's, a role nobody has)."""
    obj = _small_map(request, "hello")
    member, role, m_pub, m_nonce = obj.get("id"), obj.get("role"), obj.get("pub"), obj.get("nonce")
    if obj.get("run") != run:
        raise AuthError(f"hello for run {obj.get('run')!r}; this is {run!r}")
    if role not in ROLES:
        raise AuthError(f"hello: role {role!r} is none of {', '.join(ROLES)}")
    if not (isinstance(m_pub, bytes) and len(m_pub) == KEY_BYTES and isinstance(m_nonce, bytes)):
        raise AuthError("hello: no public key and nonce")
    if len(m_nonce) != NONCE_BYTES:
        raise AuthError(f"hello: a nonce of {len(m_nonce)} bytes, not {NONCE_BYTES}")
    if not isinstance(member, str) or len(member.encode()) > 200 or not owns(member, m_pub):
        raise AuthError(f"hello: id {str(member)[:60]!r} is not the id of its public key")
    c_nonce = secrets.token_bytes(NONCE_BYTES)
    c_pub = own.public_key().public_bytes_raw()
    shared = _exchange(own, m_pub)
    t = _transcript(run, role, member, m_pub, m_nonce, c_pub, c_nonce)
    key = _session_key(shared, run_key, t)
    answer = msgpack.packb(
        {"run": run, "pub": c_pub, "nonce": c_nonce, "proof": _proof(key, t)}, use_bin_type=True
    )
    return Session(key, member, role), answer


def _small_map(data: bytes, what: str) -> dict[str, Any]:
    if len(data) > 1024:
        raise AuthError(f"{what}: {len(data)} bytes, more than a handshake has")
    try:
        obj = msgpack.unpackb(data, raw=False, max_bin_len=256, **_ENVELOPE_LIMITS)
    except Exception:
        raise AuthError(f"{what}: not valid msgpack") from None
    if not isinstance(obj, dict):
        raise AuthError(f"{what}: not a map")
    return obj


# -- what islands share ----------------------------------------------------------------------------
def island_key(run_key: bytes, base_run: str) -> bytes:
    """The key a run's islands seal their migrants with (each holds the run key)."""
    return HKDF(
        hashes.SHA256(), KEY_BYTES, salt=run_key, info=b"legfarm migrants v6 " + base_run.encode()
    ).derive(b"migrants")


PENDING_PER_MEMBER = 4  # hellos of one id waiting for their first message (a flood pushes out its own)


@dataclass
class _Member:
    established: Session | None = None  # the session its messages have opened with
    pending: list[Session] = field(default_factory=list)  # newest last: said hello, not yet proven


class Sessions:
    """The coordinator's sessions, by member id: the ``limit`` used most recently kept (a stranger's
    flood of hellos costs at most that much memory and pushes out its own sessions first, never those
    of members that keep using theirs), safe to read from Zenoh's threads.

    A hello proves nothing (its id and public key are public: anyone may send one for any member),
    so its session waits, pending, until a message opens with it; only then does it replace the
    member's session. A stranger's hellos in a member's name cannot unseat the member."""

    def __init__(self, limit: int = 10_000) -> None:
        self.limit = limit
        self._by_member: OrderedDict[str, _Member] = OrderedDict()
        self._lock = threading.Lock()

    def add(self, session: Session) -> None:
        """A session from a hello: pending until :meth:`open` opens a message with it."""
        with self._lock:
            entry = self._by_member.pop(session.member, None) or _Member()
            entry.pending = [*entry.pending, session][-PENDING_PER_MEMBER:]
            self._by_member[session.member] = entry
            while len(self._by_member) > self.limit:
                del self._by_member[next(iter(self._by_member))]

    def knows(self, member: str) -> bool:
        with self._lock:
            return member in self._by_member

    def get(self, member: str) -> Session | None:
        """The member's proven session (a message has opened with it), or None."""
        with self._lock:
            entry = self._by_member.get(member)
            if entry is None:
                return None
            self._by_member.move_to_end(member)
            return entry.established

    def open(self, member: str, kind: str, data: bytes, max_body: int) -> tuple[Session, int, bytes, bool]:
        """(session, sequence number, body, whether this message proved a new session) of a message
        sealed by ``member``; AuthError if it opens with none of its sessions (or it has none)."""
        with self._lock:
            entry = self._by_member.get(member)
            if entry is not None:
                self._by_member.move_to_end(member)
            candidates = [] if entry is None else [entry.established, *reversed(entry.pending)]
        error = AuthError(f"no session of {member!r}")
        for session in candidates:
            if session is None:
                continue
            try:
                seq, body = session.open(kind, data, max_body=max_body)
            except AuthError as exc:
                error = exc
                continue
            proved = session is not candidates[0]
            if proved:
                with self._lock:
                    current = self._by_member.get(member)
                    if current is not None:
                        current.established, current.pending = session, []
            return session, seq, body, proved
        raise error

    def drop(self, member: str) -> None:
        with self._lock:
            self._by_member.pop(member, None)

    def __len__(self) -> int:
        with self._lock:
            return len(self._by_member)
