"""The farm's Zenoh key space and session configuration (docs/protocol.md).

Keys, under a configurable prefix (default ``farm``):

- ``{prefix}/runs/{run}/coordinator``: liveliness token of a run's coordinator (workers discover runs);
- ``{prefix}/runs/{run}/hello/{member}``: queryable; a member's handshake with the coordinator
  (farm/auth.py): the session every later message of theirs is sealed with;
- ``{prefix}/runs/{run}/work/{worker}``: queryable; a worker's query carries its finished results and
  asks for more tasks, the reply carries tasks (pull-based: faster workers ask more often);
- ``{prefix}/runs/{run}/task``: queryable; the run's task description, fetched once by content hash;
- ``{prefix}/runs/{run}/record/{recorder}``: queryable; the record's batches, pulled by a recorder
  (record/feed.py), whose liveliness token is ``{prefix}/runs/{run}/recorders/{name}``;
- ``{prefix}/runs/{run}/trajectories/{worker}``: puts; a worker's trajectories, for the recorder;
- ``{prefix}/runs/{run}/migrants``: puts; an island's emigrants, for the islands it sends to;
- ``{prefix}/workers/{worker}``: liveliness token of a worker (the coordinator notices it leave).
"""

from __future__ import annotations

import json
import re
import secrets
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import zenoh

from farm.auth import NO_SESSION, AuthError, Identity, Session, hello
from farm.wire import decode_error

DEFAULT_PREFIX = "farm"
MAX_MESSAGE_BYTES = 16 << 20


@dataclass(frozen=True)
class Keys:
    """The key space. The keys a member queries or puts on end with its id, so that a deployment's
    access control can bind a certificate to the one id it was made for (app/secure.py)."""

    prefix: str = DEFAULT_PREFIX

    def coordinator(self, run: str) -> str:
        return f"{self.prefix}/runs/{run}/coordinator"

    @property
    def coordinators(self) -> str:
        return f"{self.prefix}/runs/*/coordinator"

    def hello(self, run: str, member: str) -> str:
        return f"{self.prefix}/runs/{run}/hello/{member}"

    def hellos(self, run: str) -> str:
        return f"{self.prefix}/runs/{run}/hello/*"

    def work(self, run: str, worker: str) -> str:
        return f"{self.prefix}/runs/{run}/work/{worker}"

    def works(self, run: str) -> str:
        return f"{self.prefix}/runs/{run}/work/*"

    def task(self, run: str) -> str:
        return f"{self.prefix}/runs/{run}/task"

    def record(self, run: str, recorder: str) -> str:
        return f"{self.prefix}/runs/{run}/record/{recorder}"

    def records(self, run: str) -> str:
        return f"{self.prefix}/runs/{run}/record/*"

    def recorder(self, run: str, name: str) -> str:
        return f"{self.prefix}/runs/{run}/recorders/{name}"

    def recorders(self, run: str) -> str:
        return f"{self.prefix}/runs/{run}/recorders/*"

    def migrants(self, run: str) -> str:
        return f"{self.prefix}/runs/{run}/migrants"

    def trajectory(self, run: str, worker: str) -> str:
        return f"{self.prefix}/runs/{run}/trajectories/{worker}"

    def trajectories(self, run: str) -> str:
        return f"{self.prefix}/runs/{run}/trajectories/*"

    def worker(self, worker: str) -> str:
        return f"{self.prefix}/workers/{worker}"

    @property
    def workers(self) -> str:
        return f"{self.prefix}/workers/*"

    def run_of(self, key: str) -> str | None:
        parts = str(key).split("/")
        head = self.prefix.split("/")
        if len(parts) == len(head) + 3 and parts[: len(head)] == head and parts[len(head)] == "runs":
            return parts[len(head) + 1]
        return None

    def worker_of(self, key: str) -> str:
        return str(key).rsplit("/", 1)[-1]

    member_of = worker_of  # the last part of a key that ends with a member's id


def ask(
    session: zenoh.Session, key: str, payload: bytes, timeout: float
) -> Iterator[tuple[bytes | None, bytes | None]]:
    """The replies to a query, as they come: ``(payload, None)``, or ``(None, error payload)``. The
    query reaches every queryable on ``key`` and every reply comes back, a stranger's among them
    (docs/protocol.md, "Authentication"): the caller keeps only what opens with its session."""
    replies = session.get(
        key,
        payload=payload,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout,
    )
    for reply in replies:
        if reply.ok is not None:
            yield reply.ok.payload.to_bytes(), None
        elif reply.err is not None:
            yield None, reply.err.payload.to_bytes()


def handshake(
    session: zenoh.Session,
    keys: Keys,
    run: str,
    role: str,
    identity: Identity,
    run_key: bytes,
    timeout: float = 3.0,
) -> tuple[Session | None, int]:
    """Say hello to ``run``'s coordinator: the session, if an answer proved it holds ``run_key``
    (the first such answer is taken, whatever else holds the query), and how many answers did not."""
    h = hello(run, role, identity)
    strangers = 0
    for payload, _ in ask(session, keys.hello(run, identity.id), h.payload(), timeout):
        if payload is None:
            continue
        try:
            return h.finish(payload, run_key), strangers
        except AuthError:
            strangers += 1
    return None, strangers


@dataclass
class SealedAnswer:
    """What a sealed query got back: the body of the one reply that opened (``error`` if the
    coordinator sealed a refusal), or nothing; ``no_session`` if an unsealed "hello first" came."""

    body: bytes | None = None
    error: str | None = None
    no_session: bool = False
    strangers: int = 0  # replies that did not open: another peer's, a relay's, a replay


def ask_sealed(
    session: zenoh.Session, key: str, sealed: Session, kind: str, body: bytes, timeout: float, max_body: int
) -> SealedAnswer:
    """Query ``key`` with ``body`` sealed as ``kind``; the first reply that opens as ``kind-reply``
    (or ``kind-error``) for this very request is the answer, every other one is dropped."""
    payload = sealed.seal(kind, body)
    seq = sealed.sent
    out = SealedAnswer()
    for data, err in ask(session, key, payload, timeout):
        if data is None:
            out.no_session |= err is not None and decode_error(err) == NO_SESSION
            continue
        for suffix in ("reply", "error"):
            try:
                _, got = sealed.open(f"{kind}-{suffix}", data, reply_to=seq, max_body=max_body)
            except AuthError:
                continue
            if suffix == "reply":
                out.body = got
            else:
                out.error = decode_error(got) or "an unreadable refusal"
            return out
        out.strangers += 1
    return out


_ISLAND = re.compile(r"^(.*)-i(\d+)(-r\d+)?$")


def island_run_id(base: str, island: int) -> str:
    """The run id of one island of a run of several (docs/algorithm.md, "Islands")."""
    return f"{base}-i{island}"


def island_base(run: str) -> str:
    """The run an island (or a resumed segment of one) belongs to; a run of one island is its own."""
    m = _ISLAND.match(run)
    return m.group(1) if m else run


def island_index(run: str) -> int | None:
    """Which island a run id is (of a run of several), or None."""
    m = _ISLAND.match(run)
    return int(m.group(2)) if m else None


def new_run_id() -> str:
    """Sortable by start time, unique across restarts: a restarted coordinator is a new run."""
    return time.strftime("%Y%m%dT%H%M%S", time.gmtime()) + "-" + secrets.token_hex(3)


def session_config(
    mode: str,
    listen: list[str] | tuple[str, ...] = (),
    connect: list[str] | tuple[str, ...] = (),
    config_file: Path | None = None,
    lease_ms: int | None = None,
) -> zenoh.Config:
    """A Zenoh config: the file if given (it may set anything: TLS, routers, ACL), then our keys.

    Explicit endpoints turn multicast scouting off (an explicit topology, as in tests); without them
    Zenoh's scouting finds peers on the LAN. Shared memory is off unless a config file turns it on: a
    receiver descheduled on a CPU-saturated worker can lose SHM queries (Zenoh issue 2628).
    """
    cfg = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen or connect:
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("scouting/delay", "0")
    if config_file is None:
        cfg.insert_json5("transport/shared_memory/enabled", "false")
    if lease_ms is not None:
        cfg.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    cfg.insert_json5("adminspace/enabled", "true")
    # no message of the protocol is larger (a record reply is at most 4 MiB): a peer's bigger ones are
    # refused by Zenoh before they cost the process anything
    cfg.insert_json5("transport/link/rx/max_message_size", str(MAX_MESSAGE_BYTES))
    return cfg


def locator_problem(locator: str) -> str | None:
    """Why ``locator`` is no Zenoh endpoint (Zenoh's own words, without its source paths), or None."""
    try:
        zenoh.Config().insert_json5("connect/endpoints", json.dumps([locator]))
    except zenoh.ZError as exc:
        words = str(exc).split(" at /", 1)[0]  # Zenoh appends its source file's path
        return words.split('msg: "', 1)[-1].rstrip('"')
    return None


DIRECT_LINK_OPEN_TIMEOUT_MS = 2000  # a link's handshake across a LAN or a host takes milliseconds


def direct_link_config(
    listen: list[str] | tuple[str, ...], connect: list[str] | tuple[str, ...]
) -> zenoh.Config:
    """A peer session that links only where it is told: the trajectories' own path from a worker to
    a recorder (docs/recording.md, "Trajectories past the coordinator"). Gossip off: told of the
    run's router by its peer, it would link there too, and the path would cross the coordinator."""
    cfg = session_config("peer", listen, connect)
    cfg.insert_json5("scouting/gossip/enabled", "false")
    # a handshake with whatever holds the port, given up after this long (Zenoh's default, 10 s): a
    # squatter that accepts TCP and never answers held the session's close, and so a worker's exit,
    # for all of it (Zenoh's close gave up at 10 s with "close operation timed out")
    cfg.insert_json5("transport/unicast/open_timeout", str(DIRECT_LINK_OPEN_TIMEOUT_MS))
    return cfg


def listening_endpoints(session: zenoh.Session) -> list[str]:
    """The locators this session actually listens on (resolves ``tcp/127.0.0.1:0`` to its port)."""
    for role in ("router", "peer", "client"):
        for reply in session.get(f"@/{session.zid()}/{role}", timeout=2.0):
            if reply.ok is not None:
                return list(json.loads(reply.ok.payload.to_string()).get("locators", []))
    return []
