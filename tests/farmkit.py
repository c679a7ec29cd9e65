"""Real Zenoh peers on loopback for the farm tests: a coordinator in a thread, workers as processes."""

from __future__ import annotations

import dataclasses
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from app.local_processes import local_endpoint
from coordinator.coordinator import Coordinator
from coordinator.stats import CoordinatorSummary
from farm.auth import RUN_KEY_ENV
from farm.bus import listening_endpoints, new_run_id, session_config
from farm.config import FarmConfig, load_config

ROOT = Path(__file__).parent.parent
# every test's run key, in the environment so that the processes tests start have it (conftest
# puts it there before anything is imported; benchmarks that use these peers get it here)
TEST_RUN_KEY = bytes(range(32))
os.environ[RUN_KEY_ENV] = TEST_RUN_KEY.hex()


def small_config(tournaments: int = 250, **farm: float) -> FarmConfig:
    cfg = load_config(ROOT / "configs" / "smoke.toml")
    return dataclasses.replace(
        cfg,
        engine=dataclasses.replace(cfg.engine, max_tournaments=tournaments),
        farm=dataclasses.replace(cfg.farm, **farm),
    )


def smoke_config_file(
    tmp_path: Path, tournaments: int, extra: str = "", seconds: float | None = None
) -> Path:
    """configs/smoke.toml with ``tournaments`` and ``extra`` TOML, written to ``tmp_path/run.toml``;
    with ``seconds``, the run lasts that long instead (from its recorder's coming), however fast the
    day's machine: for a test that needs a run going while it acts, not a number of tournaments."""
    cfg = tmp_path / "run.toml"
    text = (ROOT / "configs/smoke.toml").read_text()
    budget = f"max_tournaments = {tournaments}"
    if seconds is not None:
        budget = f"max_tournaments = 1000000000\nmax_wall_time = {seconds}"
    cfg.write_text(text.replace("max_tournaments = 1000", budget) + extra)
    return cfg


def start_farm(*args: str, log: Path) -> subprocess.Popen[bytes]:
    """``farm ARGS`` as a process, its output to ``log``."""
    with log.open("w") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "app", *args],
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
        )


def say_hello(peer: zenoh.Session, run: str, identity, role: str = "worker", run_key: bytes = TEST_RUN_KEY):
    """A session with ``run``'s coordinator, once the peer's routes have reached it (a hello sent at
    once after ``zenoh.open`` may find no queryable yet)."""
    from farm.auth import Session
    from farm.bus import Keys, handshake

    got: list[Session] = []

    def ready() -> bool:
        sealed, _ = handshake(peer, Keys(), run, role, identity, run_key, timeout=1.0)
        got.extend([sealed] if sealed is not None else [])
        return bool(got)

    wait_until(ready, timeout=20, what=f"the answer to a hello of {identity.id}")
    return got[0]


def wait_until(predicate, timeout: float = 30.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def bounded_by_cma(seed: int, n: int, sigma0: float, popsize: int, randn=None):
    """A cma strategy bounding its asks itself (its "bounds" option), as CmaEs ran it before IntoBounds
    (coordinator/cmaes.py): the baseline its tests and benchmarks/tailshare.py compare with."""
    import numpy as np

    from coordinator.cmaes import _import_cma

    randn = randn or np.random.RandomState(seed % (2**32)).randn
    options = {"randn": randn, "bounds": [-1.0, 1.0], "verbose": -9, "popsize": popsize}
    return _import_cma().CMAEvolutionStrategy(np.zeros(n), sigma0, options)


def as_builds_before(es):
    """A fresh CmaEs as a checkpoint of the builds before IntoBounds unpickles: its cma bounds its own
    asks, and it has no genotypes of its own."""
    import pickle

    es.es = bounded_by_cma(0, len(es._scale), es.cfg.sigma0, int(es.es.popsize), es._random.randn)
    del es.__dict__["_genotypes"], es.__dict__["_into_bounds"]
    return pickle.loads(pickle.dumps(es))


class RunningCoordinator:
    def __init__(
        self, cfg: FarmConfig, listen: str = "tcp/127.0.0.1:0", zenoh_config: Path | None = None
    ) -> None:
        self.session = zenoh.open(session_config("router", [listen], config_file=zenoh_config))
        self.endpoint = local_endpoint(listening_endpoints(self.session))
        self.coordinator = Coordinator(cfg, self.session, new_run_id(), run_key=TEST_RUN_KEY)
        self.summary: CoordinatorSummary | None = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        try:
            self.summary = self.coordinator.run()
        except BaseException as exc:  # surfaced by finish()
            self.error = exc

    def start(self) -> RunningCoordinator:
        self.thread.start()
        return self

    def end_when(self, happened: Callable[[], bool], timeout: float = 60.0) -> RunningCoordinator:
        """The run ends at its budget only once ``happened()`` (or ``timeout`` s from now): what a test
        does mid-run must find the run still going, however fast the day's machine finishes it."""
        limit = time.monotonic() + timeout
        self.coordinator.end_gate = lambda: happened() or time.monotonic() > limit
        return self

    @property
    def evaluations(self) -> int:
        return self.coordinator.engine.stats.evaluations

    def finish(self, timeout: float = 120.0) -> CoordinatorSummary:
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "the run did not complete"
        if self.error is not None:
            raise self.error
        assert self.summary is not None
        return self.summary

    def close(self) -> None:
        self.session.close()


class WorkerProcess:
    def __init__(self, endpoint: str, log: Path, *extra: str) -> None:
        self.log = log
        with log.open("w") as stderr:  # the child keeps its own copy of the descriptor
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "app", "worker", "--connect", endpoint, "--procs", "1", *extra],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=stderr,
            )

    def signal(self, sig: int) -> None:
        os.kill(self.proc.pid, sig)

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.log.read_text()


class ScriptedWorker:
    """A worker written in the test: a plain Zenoh client that speaks the protocol and answers each
    task as ``answer(task)`` says: an error profile, a string to refuse it, or None to keep it and never
    answer. A peer that lies."""

    def __init__(
        self,
        endpoint: str,
        run_id: str | None,
        answer,
        name: str = "scripted",
        platform: str = "",
        run_key: bytes = TEST_RUN_KEY,
    ) -> None:
        from farm.auth import new_identity
        from farm.bus import Keys

        self.platform = platform
        self.session = zenoh.open(session_config("client", connect=[endpoint]))
        self.keys = Keys()
        while run_id is None:  # the newest run on the bus, as a real worker finds it
            live = self.session.liveliness().get(self.keys.coordinators, timeout=2.0)
            runs = [self.keys.run_of(str(r.ok.key_expr)) for r in live if r.ok is not None]
            run_id = max((r for r in runs if r), default=None)
        self.run_id = run_id
        self.answer = answer
        self.run_key = run_key
        self.identity = new_identity(name)
        self.name = self.identity.id
        self.token = self.session.liveliness().declare_token(self.keys.worker(self.name))
        self.tasks = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)

    def start(self) -> ScriptedWorker:
        self.thread.start()
        return self

    def _loop(self) -> None:
        from farm.bus import ask_sealed, handshake
        from farm.wire import MAX_REPLY_BYTES, WireResult, WorkRequest, decode_work_reply, encode_work_request

        results: list = []
        sealed = None
        while not self.stop.is_set():
            if sealed is None:
                sealed, _ = handshake(
                    self.session, self.keys, self.run_id, "worker", self.identity, self.run_key
                )
                if sealed is None:
                    time.sleep(0.1)
                    continue
            msg = WorkRequest(self.run_id, self.name, 8, 0, tuple(results), self.platform)
            results = []
            key = self.keys.work(self.run_id, self.name)
            got = ask_sealed(
                self.session, key, sealed, "work", encode_work_request(msg), 5.0, MAX_REPLY_BYTES
            )
            if got.body is None:
                sealed = None if got.no_session else sealed
                time.sleep(0.05)
                continue
            reply, _ = decode_work_reply(got.body)
            if reply.done:
                return
            for t in reply.tasks:
                self.tasks += 1
                out = self.answer(t)
                if out is None:  # a black hole: takes the task, never answers
                    continue
                if isinstance(out, str):
                    results.append(WireResult(t.eval_id, t.attempt, None, 0.0, out, token=t.token))
                else:
                    results.append(WireResult(t.eval_id, t.attempt, out, 0.001, token=t.token))

    def close(self) -> None:
        self.stop.set()
        self.thread.join(10)
        self.token.undeclare()
        self.session.close()


def record_farm_run(
    cfg: FarmConfig, path: Path, n_workers: int = 2, **recorder_options
) -> CoordinatorSummary:
    """A whole run through the farm, recorded to ``path``: coordinator, worker processes, recorder."""
    from coordinator.listener import RecordListener

    def listeners(run: RunningCoordinator) -> list[RecordListener]:
        return [RecordListener(path, cfg, run.coordinator.run_id, **recorder_options)]

    return farm_run_heard_by(cfg, listeners, path.parent / path.stem, n_workers)


def farm_run_heard_by(
    cfg: FarmConfig, listeners: Callable[[RunningCoordinator], list[Any]], logs: Path, n_workers: int = 2
) -> CoordinatorSummary:
    """A whole run through the farm (coordinator, ``n_workers`` worker processes logging to
    ``logs``-wN.log) with the record listeners ``listeners(run)`` makes attached; each is closed with
    the run's summary."""
    from app.run_bus import attach, summary_metadata

    run = RunningCoordinator(cfg)
    heard = listeners(run)
    for listener in heard:
        attach(listener, run.coordinator, cfg)
    run.start()
    workers = [WorkerProcess(run.endpoint, logs.parent / f"{logs.name}-w{i}.log") for i in range(n_workers)]
    summary = None
    try:
        summary = run.finish()
    finally:
        for w in workers:
            w.stop()
        run.close()
        for listener in heard:
            listener.close(summary_metadata(summary) if summary is not None else None)
    return summary


class Garbler:
    """A peer that sends malformed work requests in a loop (garbage bytes, wrong versions, wrong
    types, oversized batches) as fast as the coordinator answers them, up to ``rate`` a second."""

    def __init__(self, endpoint: str, run_id: str, rate: float = 200.0) -> None:
        import msgpack

        from farm.auth import new_identity
        from farm.bus import Keys

        self.session = zenoh.open(session_config("client", connect=[endpoint]))
        self.identity = new_identity("garbler")
        self.run_id = run_id
        self.key = Keys().work(run_id, self.identity.id)
        self.rate = rate
        self.sent = 0
        self.payloads = [
            b"\x00\xff garbage",
            msgpack.packb({"v": 1, "run": run_id}),
            msgpack.packb({"v": 4, "run": run_id, "worker": 7, "want": "all", "results": "x"}),
            msgpack.packb({"v": 4, "run": run_id, "worker": "w", "want": 1, "buffered": 0,
                           "results": [[1, 0, None, 0.1, "x", None, b"t"]] * 2000, "key": b"k" * 16,
                           "platform": ""}),
        ]  # fmt: skip
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)

    def start(self) -> Garbler:
        self.thread.start()
        return self

    def _loop(self) -> None:
        # half of what it sends is sealed with a session of its own: garbage from a member, not only
        # from a stranger, must cost the coordinator nothing but the message. The hello is made here,
        # not in __init__: a coordinator started after its Garbler answers only once it runs.
        sealed = say_hello(self.session, self.run_id, self.identity)
        while not self.stop.is_set():
            payload = self.payloads[self.sent % len(self.payloads)]
            if self.sent // len(self.payloads) % 2:
                payload = sealed.seal("work", payload)
            try:
                list(self.session.get(self.key, payload=payload, timeout=2.0))
            except zenoh.ZError:
                return
            self.sent += 1
            time.sleep(1.0 / self.rate)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(10)
        self.session.close()
