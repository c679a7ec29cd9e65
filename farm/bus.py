"""The farm's Zenoh key space and session configuration (docs/protocol.md).

Keys, under a configurable prefix (default ``farm``):

- ``{prefix}/runs/{run}/coordinator``: liveliness token of a run's coordinator (workers discover runs);
- ``{prefix}/runs/{run}/work``: queryable; a worker's query carries its finished results and asks
  for more tasks, the reply carries tasks (pull-based: faster workers ask more often);
- ``{prefix}/runs/{run}/task``: queryable; the run's task description, fetched once by content hash;
- ``{prefix}/runs/{run}/record``: queryable; the record's batches, pulled by a recorder
  (record/feed.py), whose liveliness token is ``{prefix}/runs/{run}/recorders/{name}``;
- ``{prefix}/runs/{run}/trajectories/{worker}``: puts; a worker's trajectories, for the recorder;
- ``{prefix}/runs/{run}/migrants``: puts; an island's emigrants, for the islands it sends to;
- ``{prefix}/workers/{worker}``: liveliness token of a worker (the coordinator notices it leave).
"""

from __future__ import annotations

import hashlib
import json
import re
import secrets
import socket
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

DEFAULT_PREFIX = "farm"


@dataclass(frozen=True)
class Keys:
    prefix: str = DEFAULT_PREFIX

    def coordinator(self, run: str) -> str:
        return f"{self.prefix}/runs/{run}/coordinator"

    @property
    def coordinators(self) -> str:
        return f"{self.prefix}/runs/*/coordinator"

    def work(self, run: str) -> str:
        return f"{self.prefix}/runs/{run}/work"

    def task(self, run: str) -> str:
        return f"{self.prefix}/runs/{run}/task"

    def record(self, run: str) -> str:
        return f"{self.prefix}/runs/{run}/record"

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


@dataclass(frozen=True)
class WorkerIdentity:
    """A worker id that proves itself: it ends with the fingerprint of a secret key that travels with
    every work request, so no other peer can speak under it (docs/protocol.md, "Threats")."""

    id: str
    key: bytes


def key_fingerprint(key: bytes) -> str:
    return hashlib.sha256(key).hexdigest()[:16]  # 64 bits: a second preimage is out of reach


def owns(worker_id: str, key: bytes) -> bool:
    return worker_id.endswith("-" + key_fingerprint(key))


def new_worker_id(name: str | None = None) -> WorkerIdentity:
    if name is None:
        name = socket.gethostname().split(".")[0].replace("/", "_").replace("*", "_") or "host"
    key = secrets.token_bytes(16)
    return WorkerIdentity(f"{name}-{key_fingerprint(key)}", key)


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
    return cfg


def listening_endpoints(session: zenoh.Session) -> list[str]:
    """The locators this session actually listens on (resolves ``tcp/127.0.0.1:0`` to its port)."""
    for role in ("router", "peer", "client"):
        for reply in session.get(f"@/{session.zid()}/{role}", timeout=2.0):
            if reply.ok is not None:
                return list(json.loads(reply.ok.payload.to_string()).get("locators", []))
    return []
