"""The processes a run starts on this host (workers, a recorder, islands' coordinators): how they are
started, how their stderr reaches this process's log, and how they are stopped."""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

from coordinator.coordinator import Coordinator
from farm.auth import WORKER_IDENTITY_ENV, Identity, identity_text, new_identity
from farm.config import FarmConfig

log = logging.getLogger("farm.coordinator")
# Local workers share the cores with the coordinator and its recorder, which serve every worker: a
# worker that waits for the coordinator's reply idles its core, so the workers yield to them.
LOCAL_WORKER_NICE = 5
# The local recorder's work can wait (a trajectory waits 30 s for its evaluation, the feed holds its
# batches until acknowledged, and past [record] max_backlog the coordinator stops dispatching), a
# worker's cannot: the recorder runs in the gaps the workers leave, at a generation's end and while
# they wait for replies, instead of taking their cores. make demo: 2.5-4 % more evaluations a second
# (benchmarks/demo.py --recorder-nice 0,19; docs/benchmarks.md). LEGFARM_RECORDER_NICE sets another
# (0 to 19): on a machine whose other work must not starve the record, say.
LOCAL_RECORDER_NICE = 19
RECORDER_NICE_ENV = "LEGFARM_RECORDER_NICE"


def local_recorder_nice() -> int:
    """The local recorder's nice value: LOCAL_RECORDER_NICE, or the environment's if it is one."""
    given = os.environ.get(RECORDER_NICE_ENV)
    if given is None:
        return LOCAL_RECORDER_NICE
    if not given.strip().isdigit() or not 0 <= int(given) <= 19:
        log.warning(
            "%s=%r is no nice value from 0 to 19; the local recorder runs at %d",
            RECORDER_NICE_ENV, given, LOCAL_RECORDER_NICE,
        )  # fmt: skip
        return LOCAL_RECORDER_NICE
    return int(given)


def local_endpoint(endpoints: list[str]) -> str:
    """The endpoint a worker on this host should connect to: plain tcp, or TLS to ``localhost`` (the
    name the router's certificate carries, app/secure.py)."""
    tcp = [e for e in endpoints if e.startswith("tcp/")]
    for e in tcp:
        if "127.0.0.1" in e:
            return e
    if tcp:
        return tcp[0]
    tls = [e for e in endpoints if e.startswith("tls/")]
    if tls:
        return f"tls/localhost:{tls[0].rsplit(':', 1)[1]}"
    raise RuntimeError(f"the coordinator listens on no tcp or tls endpoint ({endpoints}); give --listen")


def free_loopback_endpoint() -> str:
    """A tcp endpoint on loopback whose port was free a moment ago: for the local recorder's
    trajectory path, which its workers must be told before it starts. Taken meanwhile, the recorder
    cannot listen, and the workers' trajectories take the router's path (worker/worker.py)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def farm_command(*args: str, secure: Path | None = None) -> list[str]:
    """The command line of a `farm` process run by this Python; with ``secure``, it runs secured."""
    return [sys.executable, "-m", "app", *args, *(["--secure", str(secure)] if secure is not None else [])]


@dataclass
class LocalProcess:
    proc: subprocess.Popen[str]
    reader: threading.Thread  # logs the process's stderr lines
    worker_id: str | None = None  # a local worker's id, made here (its results go unchecked)


def start_local_process(
    cmd: list[str],
    name: str,
    stdout: int | None = subprocess.DEVNULL,
    nice: int = 0,
    env: dict[str, str] | None = None,
) -> LocalProcess:
    """Start ``cmd`` (``nice``: that much lower in the scheduler's eyes; ``env``: added to this
    process's environment); its stderr lines are logged here as ``name``'s (``stdout``: as Popen takes
    it)."""
    proc = subprocess.Popen(
        cmd,
        stdin=subprocess.DEVNULL,
        stdout=stdout,
        stderr=subprocess.PIPE,
        text=True,
        errors="replace",  # a stray byte must not end the reader and block the process on a full pipe
        preexec_fn=(lambda: os.nice(nice)) if nice else None,
        env=None if env is None else os.environ | env,
    )
    reader = threading.Thread(target=_forward, args=(proc, name), daemon=True)
    reader.start()
    return LocalProcess(proc, reader)


def local_worker_identities(n: int, secure: Path | None) -> list[Identity | None]:
    """The identities of ``n`` local workers, made here; none for a secured run's (their bundles')."""
    host = socket.gethostname().split(".")[0]
    return [None if secure is not None else new_identity(host) for _ in range(n)]


def start_local_workers(
    cfg: FarmConfig,
    n: int,
    endpoint: str,
    run_id: str,
    secure: Path | None = None,
    recorder_endpoint: str | None = None,
    identities: list[Identity | None] | None = None,
) -> list[LocalProcess]:
    """``n`` worker processes for ``run_id``; secured, each with a worker bundle of its own (one
    certificate is one worker: app/secure.py). ValueError if there are fewer bundles than ``n``.
    With ``recorder_endpoint`` (the local recorder's), their trajectories go there directly.

    Unsecured, each one's identity is made here (or given: ``identities``, from
    :func:`local_worker_identities`), so the coordinator knows its id before it speaks: its
    :attr:`LocalProcess.worker_id`, whose results go unchecked. The identity goes to it in its
    environment, which only this user's processes can read, as they can read the run key's file. A
    secured one's is its bundle's, which may have been copied to other hosts too: not trusted."""
    bundles: list[Path | None] = [None] * n
    if secure is not None:
        from app.secure import worker_bundles

        found = worker_bundles(secure)
        if len(found) < n:
            raise ValueError(
                f"--local-workers {n} needs {n} worker bundles in {secure}/workers, it has {len(found)}: "
                f"add them with `farm secure add-worker {secure}`"
            )
        bundles = list(found[:n])
    if identities is None:
        identities = local_worker_identities(n, secure)
    processes = []
    # Nothing of theirs goes to the terminal directly: raw lines there tear the coordinator's live
    # panel. What they print on stderr (warnings) is logged here, above the panel and into /log.
    for i, (bundle, identity) in enumerate(zip(bundles, identities, strict=True)):
        env = None if identity is None else {WORKER_IDENTITY_ENV: identity_text(identity)}
        process = start_local_process(
            farm_command(
                "worker",
                "--connect",
                endpoint,
                "--run",
                run_id,
                "--prefix",
                cfg.farm.prefix,
                "--lease-ms",
                str(cfg.farm.worker_lease_ms),
                "--procs",
                "1",
                "--exit-after-run",
                "--quiet",
                *(["--recorder-connect", recorder_endpoint] if recorder_endpoint else []),
                secure=bundle,
            ),
            f"local worker {i}",
            nice=LOCAL_WORKER_NICE,
            env=env,
        )
        process.worker_id = None if identity is None else identity.id
        processes.append(process)
    return processes


def _forward(proc: subprocess.Popen[str], name: str) -> None:
    worker_log = logging.getLogger("farm.worker.local")
    assert proc.stderr is not None
    for line in proc.stderr:
        line = line.rstrip()
        if not line or line.startswith("pybullet build time"):  # PyBullet's banner at exit
            continue
        # the worker's own format is "time name LEVEL message": keep its level
        level = next(
            (lv for lv in (logging.ERROR, logging.CRITICAL) if f" {logging.getLevelName(lv)} " in line),
            logging.WARNING,
        )
        worker_log.log(level, "%s: %s", name, line)


def stop_processes(procs: list[subprocess.Popen[str]] | list[subprocess.Popen[bytes]]) -> None:
    """SIGTERM (a worker's clean stop), then SIGKILL for any that has not ended after 10 s."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def stop_local(processes: list[LocalProcess]) -> None:
    """Stop them (stop_processes) and log their last lines; a stderr still being read stays open."""
    stop_processes([p.proc for p in processes])
    for p in processes:  # their last lines, before the record closes
        p.reader.join(timeout=5)
        if p.proc.stderr is not None and not p.reader.is_alive():
            p.proc.stderr.close()


class LocalRecorder:
    """A `farm recorder` process beside the coordinator, started again into a new file if it dies.

    With ``listen`` it also listens there for the local workers' trajectory sessions, so that their
    trajectories never cross the coordinator's process (docs/recording.md). One started again does
    not: its port may not be free yet, and the workers' trajectories take the router's path then."""

    def __init__(
        self,
        cfg: FarmConfig,
        endpoint: str,
        run_id: str,
        path: Path,
        secure: Path | None,
        listen: str | None = None,
    ) -> None:
        self.cmd = farm_command(
            "recorder", "--connect", endpoint, "--run", run_id, "--prefix", cfg.farm.prefix, "--quiet",
            "--overwrite", secure=secure,
        )  # fmt: skip
        self.listen = listen
        self.path = path
        self.parts = 0
        self.reports: list[str] = []
        self.proc: subprocess.Popen[str] | None = None
        self.reader: threading.Thread | None = None
        self._start(path)

    def _start(self, path: Path) -> None:
        self.parts += 1
        listen = ["--listen", self.listen] if self.listen and self.parts == 1 else []
        started = start_local_process(
            [*self.cmd, *listen, "--output", str(path)], "local recorder", subprocess.PIPE,
            nice=local_recorder_nice(),
        )  # fmt: skip
        self.proc, self.reader = started.proc, started.reader

    def watch(self, c: Coordinator) -> None:
        """A tick: a recorder that died is started again, into the next part of the file."""
        if self.proc is None or self.proc.poll() is None:
            return
        part = self.path.with_name(f"{self.path.stem}-part{self.parts + 1}{self.path.suffix}")
        log.error(
            "the local recorder exited (code %s); starting another into %s (the record goes on from "
            "the first batch not in the earlier part)", self.proc.returncode, part,
        )  # fmt: skip
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self._start(part)

    def wait_exit(self, timeout: float = 30.0) -> None:
        if self.proc is None:
            return
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            log.error("the local recorder did not exit after the end of the record")
            return
        if self.proc.stdout is not None:  # its closing lines (a few): what it wrote, where
            self.reports = [line for line in self.proc.stdout.read().splitlines() if line.strip()]

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            stop_processes([self.proc])
        if self.reader is not None:
            self.reader.join(timeout=5)
        if self.proc is not None:
            reader_done = self.reader is None or not self.reader.is_alive()
            for stream in (self.proc.stdout, self.proc.stderr if reader_done else None):
                if stream is not None:
                    stream.close()
