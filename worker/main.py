"""``farm worker``: open a session (retrying until a coordinator's router answers) and serve."""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import os
import signal
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from farm.auth import OPEN_KEY, Identity, new_identity
from farm.bus import Keys, direct_link_config, session_config
from worker.worker import Worker, fixed_time, simulate

log = logging.getLogger("farm.worker")

# A worker for one run (--run with --exit-after-run: the coordinator's local workers) that cannot reach
# a router for this long gives up: its coordinator died before it connected (once seen under load), and
# retrying for ever left it running with nothing to serve. A worker for any run waits for one for ever.
CONNECT_LIMIT = 30.0  # s


@dataclass(frozen=True)
class WorkerOptions:
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    zenoh_config: Path | None = None
    prefix: str = "farm"
    procs: int = 1
    slots: int = 1  # evaluation threads per process: only for --fake-eval-time (the GIL serialises physics)
    run: str | None = None
    fake_eval_time: float | None = None
    lease_ms: int = 3000
    exit_after_run: bool = False
    run_key: bytes = OPEN_KEY  # runs whose coordinator proves it holds this key are served (farm/auth.py)
    identity: Identity | None = None  # this worker's own (secure mode: the one its certificate is for)
    connect_limit: float = CONNECT_LIMIT  # s, for a worker of one run (see CONNECT_LIMIT)
    # a recorder's endpoint: trajectories go there on a session of their own, not through the router
    recorder_connect: tuple[str, ...] = ()


def open_session(opts: WorkerOptions, stop: threading.Event) -> zenoh.Session | None:
    """A client session; a client cannot open before a router answers, so retry until one does (a
    worker of one run: for ``connect_limit`` at most, then None)."""
    waited = False
    give_up = time.monotonic() + opts.connect_limit if opts.run and opts.exit_after_run else math.inf
    while not stop.is_set():
        if time.monotonic() > give_up:
            log.error(
                "no router reachable for %.0f s: the coordinator of run %s is gone; leaving",
                opts.connect_limit,
                opts.run,
            )
            return None
        cfg = session_config("client", opts.listen, opts.connect, opts.zenoh_config, opts.lease_ms)
        try:
            return zenoh.open(cfg)
        except zenoh.ZError as exc:
            if not waited:
                log.warning("no coordinator reachable yet (%s); retrying every second", exc)
                waited = True
            stop.wait(1.0)
    return None


def _recorder_session(connect: tuple[str, ...]) -> zenoh.Session | None:
    """The trajectories' own session to a recorder; None (the router's path) if Zenoh refuses it."""
    try:
        return zenoh.open(direct_link_config([], connect))
    except zenoh.ZError as exc:
        log.warning("no session to the recorder at %s (%s): trajectories go through the router", connect, exc)
        return None


def serve(opts: WorkerOptions, stop: threading.Event) -> None:
    """Serve in this process until ``stop`` is set: ``opts.slots`` workers on one session."""
    session = open_session(opts, stop)
    if session is None:
        return
    # a peer session opens at once and links when the recorder listens; until then (or if it never
    # does) trajectories take the router's path (Worker._publish)
    direct = _recorder_session(opts.recorder_connect) if opts.recorder_connect else None
    try:
        evaluator = fixed_time(opts.fake_eval_time) if opts.fake_eval_time is not None else simulate
        keys = Keys(opts.prefix)
        host = socket.gethostname().split(".")[0]
        identities = [opts.identity] if opts.identity is not None else []
        identities += [new_identity(host) for _ in range(opts.slots - len(identities))]
        workers = [
            Worker(
                session,
                keys,
                identity,
                opts.run_key,
                opts.run,
                evaluator,
                exit_after_run=opts.exit_after_run,
                recorder_session=direct,
            )
            for identity in identities
        ]
        threads = [threading.Thread(target=w.serve, args=(stop,), daemon=True) for w in workers[1:]]
        for t in threads:
            t.start()
        log.info("worker %s ready (%d slot(s))", workers[0].worker_id, opts.slots)
        workers[0].serve(stop)
        for t in threads:
            t.join(timeout=5)
        done = sum(w.stats.evaluations for w in workers)
        bad = sum(w.stats.bad_messages for w in workers)
        refused = sum(w.stats.refused for w in workers)
        strangers = sum(w.stats.strangers for w in workers)
        unverified = sum(w.stats.unverified for w in workers)
        direct_put = sum(w.stats.trajectories_direct for w in workers)
        routed_put = sum(w.stats.trajectories_routed for w in workers)
        waited = sum(w.stats.waited for w in workers)
        log.info(
            "worker stopping: %d evaluations, %d bad messages dropped, %d tasks refused, "
            "%d coordinator tokens of strangers ignored, %d unverified replies dropped; trajectories "
            "published: %d straight to the recorder, %d through the router; %.1f s waited for work",
            done, bad, refused, strangers, unverified, direct_put, routed_put, waited,
        )  # fmt: skip
    finally:
        if direct is not None:
            direct.close()
        session.close()


def _child(opts: WorkerOptions, parent: int) -> None:
    stop = _stop_on_signals()
    # a worker whose parent died (SIGKILL of `farm worker --procs N`) must not live on
    threading.Thread(target=_watch_parent, args=(parent, stop), daemon=True).start()
    serve(opts, stop)


def _watch_parent(parent: int, stop: threading.Event) -> None:
    while not stop.is_set():
        if os.getppid() != parent:
            stop.set()
        time.sleep(0.5)


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()

    def handler(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def run(opts: WorkerOptions) -> None:
    if opts.procs <= 1:
        serve(opts, _stop_on_signals())
        return
    # spawn, never fork: a process forked after a Zenoh session exists hangs in zenoh.open
    ctx = mp.get_context("spawn")
    single = WorkerOptions(**{**opts.__dict__, "procs": 1})
    children = [
        ctx.Process(target=_child, args=(single, os.getpid()), daemon=False) for _ in range(opts.procs)
    ]
    for c in children:
        c.start()
    stop = _stop_on_signals()
    try:
        while not stop.is_set() and any(c.is_alive() for c in children):
            stop.wait(0.5)
    finally:
        for c in children:
            if c.is_alive():
                c.terminate()
        for c in children:
            c.join(timeout=10)
            if c.is_alive():
                c.kill()
