"""``farm coordinator``: a run over Zenoh, optionally with local worker processes."""

from __future__ import annotations

import logging
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import zenoh

from app.progress import Progress
from app.resume import Resumed, checkpoints, open_record, start_segment, target
from coordinator.coordinator import Coordinator
from coordinator.events import RunStalled
from coordinator.listener import RecordListener, record_log, run_summary
from coordinator.stats import CoordinatorSummary
from farm.bus import Keys, island_base, listening_endpoints, new_run_id, session_config
from farm.config import FarmConfig
from record.feed import FeedOut
from record.writer import run_metadata

log = logging.getLogger("farm.coordinator")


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


def start_local_workers(
    cfg: FarmConfig, n: int, endpoint: str, run_id: str, secure: Path | None = None
) -> list[LocalWorker]:
    cmd = [
        sys.executable, "-m", "app", "worker", "--connect", endpoint, "--run", run_id,
        "--prefix", cfg.farm.prefix, "--lease-ms", str(cfg.farm.worker_lease_ms), "--procs", "1",
        "--exit-after-run", "--quiet",
    ]  # fmt: skip
    if secure is not None:
        cmd += ["--secure", str(secure)]
    # Nothing of theirs goes to the terminal directly: raw lines there tear the coordinator's live
    # panel. What they print on stderr (warnings) is logged here, above the panel and into /log.
    procs = []
    for i in range(n):
        p = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            errors="replace",  # a stray byte must not end the reader and block the worker on a full pipe
        )
        reader = threading.Thread(target=_forward, args=(p, f"local worker {i}"), daemon=True)
        reader.start()
        procs.append(LocalWorker(p, reader))
    return procs


@dataclass
class LocalWorker:
    proc: subprocess.Popen[str]
    reader: threading.Thread  # logs the worker's stderr lines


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


def stop_workers(workers: list[LocalWorker]) -> None:
    stop_processes([w.proc for w in workers])
    for w in workers:  # their last lines, before the record closes
        w.reader.join(timeout=5)
        if w.proc.stderr is not None and not w.reader.is_alive():
            w.proc.stderr.close()


class RecorderMode(StrEnum):
    """Who writes the run's MCAP (docs/recording.md, "The recorder role")."""

    LOCAL = "local"  # a `farm recorder` process on this host, started and watched by the coordinator
    REMOTE = "remote"  # a `farm recorder` elsewhere on the bus; work waits until one comes
    INLINE = "inline"  # this process, as before the recorder role (trajectories pass through it)


def run(
    cfg: FarmConfig,
    listen: list[str],
    connect: list[str],
    zenoh_config: Path | None,
    local_workers: int,
    quiet: bool,
    echo: Callable[[str], None] = print,
    output: Path | None = None,
    overwrite: bool = False,
    resumed: Resumed | None = None,
    secure: Path | None = None,
    recorder_mode: RecorderMode = RecorderMode.LOCAL,
    run_id: str | None = None,
    island: int | None = None,
) -> CoordinatorSummary:
    """A run through the farm; with ``resumed`` (app/resume.py) the next segment of a crashed one;
    with ``island`` one island of a run of several (``run_id`` its island run id, run_islands)."""
    if (local_workers or recorder_mode is RecorderMode.LOCAL) and not listen and zenoh_config is None:
        listen = ["tcp/127.0.0.1:0"]
    cfg, run_id, path = target(cfg, output, resumed, run_id)
    if recorder_mode is RecorderMode.REMOTE and path is None:
        path = Path(f"runs/{cfg.run.name}-{run_id}.mcap")  # a suggestion: the recorder may write elsewhere
    exists = recorder_mode is not RecorderMode.REMOTE and path is not None and path.exists()
    if exists and not (overwrite or cfg.record.overwrite):
        raise FileExistsError(f"{path} exists; choose another --output or pass --overwrite")
    # the session first: if it cannot open (a port in use), no half-written file is left behind
    session = zenoh.open(session_config("router", listen, connect, zenoh_config))
    recorder = None
    feed: FeedOut | None = None
    local_recorder: LocalRecorder | None = None
    workers: list[LocalWorker] = []
    progress: Progress | None = None
    coordinator: Coordinator | None = None
    summary = None
    cpu_start = 0.0
    try:
        progress = Progress(quiet=quiet, echo=echo)
        endpoints = listening_endpoints(session)
        if path is not None and recorder_mode is RecorderMode.INLINE:
            recorder = open_record(cfg, path, run_id, overwrite, resumed)
        elif path is not None:
            recorder, feed = open_feed(cfg, path, run_id, resumed)
            feed.open(session, Keys(cfg.farm.prefix))
        e = cfg.engine
        echo(
            f"run {run_id}: population {e.population}, queue {e.queue_capacity}, up to {e.max_tournaments} "
            f"tournaments ({cfg.source}); listening on {', '.join(endpoints) or '(nothing)'}"
        )
        coordinator = Coordinator(
            cfg, session, run_id, resume=resumed.checkpoint if resumed is not None else None, island=island
        )
        ticks: list[Callable[[Coordinator], None]] = [progress]
        if recorder is not None:
            attach(recorder, coordinator, cfg)
            ticks.append(recorder.tick)
            ticks.append(checkpoints(recorder, coordinator.checkpoint, cfg.record.checkpoint_seconds))
        if feed is not None:
            assert path is not None
            coordinator.publish_trajectories = cfg.record.trajectories
            coordinator.dispatch_gate = feed.may_dispatch
            if recorder_mode is RecorderMode.LOCAL:
                local_recorder = LocalRecorder(cfg, local_endpoint(endpoints), run_id, path, secure)
                ticks.append(local_recorder.watch)
                echo(f"recording to {path} (a local recorder process)")
            else:
                echo(f"waiting for a recorder on the bus (`farm recorder --run {run_id}`); file {path}")
        elif recorder is not None:
            echo(f"recording to {path}")
        if local_workers:
            workers = start_local_workers(cfg, local_workers, local_endpoint(endpoints), run_id, secure)
            ticks.append(lambda c: _stall_without_workers(c, workers))
        cpu_start = time.process_time()  # the run's own CPU, not the imports' and the set-up's
        summary = coordinator.run(on_tick=_each(ticks))
    finally:
        if progress is not None:
            progress.stop()
        stop_workers(workers)
        try:
            if recorder is not None:
                logging.getLogger("farm").removeHandler(recorder.log_handler)
                metadata = None
                try:
                    if coordinator is not None:  # the state at exit: resumable, even after Ctrl-C
                        recorder.checkpoint(coordinator.checkpoint)
                    metadata = summary_metadata(summary) if summary is not None else None
                finally:  # the record is closed (and readable) even if the summary cannot be made
                    recorder.close(metadata)
            if feed is not None:
                _hand_over(feed, local_recorder)
        finally:
            if feed is not None:
                feed.undeclare()
            if local_recorder is not None:
                local_recorder.stop()
            session.close()
    st, fs = summary.engine.stats, summary.stats
    cpu = (time.process_time() - cpu_start) / max(1, st.evaluations + st.cache_hits) * 1e6
    echo(
        f"done: {st.evaluations} evaluations, {st.tournaments} tournaments in {summary.wall_time:.1f} s "
        f"({st.evaluations / max(summary.wall_time, 1e-9):.0f}/s) by {len(fs.workers_seen)} workers; "
        f"{st.cache_hits} answered from the cache; re-dispatched {fs.redispatched}, duplicates "
        f"{fs.duplicates}, lost {st.lost} (replaced), bad messages {fs.bad_messages}, "
        f"forged results {fs.forged}, impostors {fs.impostors}; verified {fs.verified} of {fs.checks} "
        f"checked results, convicted {fs.convictions}, platform differences {fs.platform_differences}"
        + (f"; migrants sent {fs.migrants_out}, taken {fs.migrants_in}" if island is not None else "")
        + f"; this process's CPU {cpu:.0f} µs per result"
    )
    echo(f"best fitness {st.best_fitness:.6f} (complete evaluation; {cfg.task.describe(st.best_fitness)})")
    if recorder is not None and feed is None:
        size = path.stat().st_size if path is not None else 0
        echo(f"recorded {recorder.evaluations} evaluations, {recorder.trajectories} trajectories to {path} "
             f"({size / 1e6:.1f} MB)")  # fmt: skip
    elif recorder is not None and local_recorder is not None:
        for line in local_recorder.reports:
            echo(line)
    if st.stalled is not None:
        raise RunStalled(st.stalled)
    return summary


def open_feed(
    cfg: FarmConfig, path: Path, run_id: str, resumed: Resumed | None
) -> tuple[RecordListener, FeedOut]:
    """The run's recorder writing to the bus: a recorder process takes the feed (record/feed.py)."""
    lineage = resumed.lineage if resumed is not None else None
    rec = cfg.record
    feed = FeedOut(run_id, run_metadata(cfg, run_id, lineage), str(path), rec.compression, rec.max_backlog)
    recorder = RecordListener(
        None,
        cfg,
        run_id,
        flush_every=rec.flush_every,
        flush_seconds=rec.flush_seconds,
        lineage=lineage,
        out=feed,
    )
    if resumed is not None:
        start_segment(recorder, resumed)
    return recorder, feed


def _hand_over(feed: FeedOut, local: LocalRecorder | None) -> None:
    """Wait until the recorder has everything in its file (the coordinator's end included)."""
    backlog = feed.backlog()
    if feed.wait_drained(timeout=120.0 if local is None else 60.0):
        if local is not None:
            local.wait_exit()
        return
    log.error(
        "the recorder did not take the end of the record: %d record items were not written (of %d waiting "
        "at the end); the file ends before them", feed.backlog(), backlog,
    )  # fmt: skip


class LocalRecorder:
    """A `farm recorder` process beside the coordinator, started again into a new file if it dies."""

    def __init__(self, cfg: FarmConfig, endpoint: str, run_id: str, path: Path, secure: Path | None) -> None:
        self.cmd = [
            sys.executable, "-m", "app", "recorder", "--connect", endpoint, "--run", run_id,
            "--prefix", cfg.farm.prefix, "--quiet", "--overwrite",
        ]  # fmt: skip
        if secure is not None:
            self.cmd += ["--secure", str(secure)]
        self.path = path
        self.parts = 0
        self.reports: list[str] = []
        self.proc: subprocess.Popen[str] | None = None
        self.reader: threading.Thread | None = None
        self._start(path)

    def _start(self, path: Path) -> None:
        self.parts += 1
        self.proc = subprocess.Popen(
            [*self.cmd, "--output", str(path)],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            errors="replace",
        )  # fmt: skip
        self.reader = threading.Thread(target=_forward, args=(self.proc, "local recorder"), daemon=True)
        self.reader.start()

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


def attach(recorder: RecordListener, coordinator: Coordinator, cfg: FarmConfig) -> None:
    coordinator.engine.subscribe(coordinator.guard(recorder.on_engine))
    coordinator.subscribe(recorder.on_farm)
    coordinator.want_trajectories = cfg.record.trajectories
    record_log(recorder)


def _each(ticks: list[Callable[[Coordinator], None]]) -> Callable[[Coordinator], None]:
    """One tick calling every one, each guarded on its own: a panel failure must not stop the record."""

    def tick(c: Coordinator) -> None:
        for t in ticks:
            c.call_guarded(t, "tick")

    return tick


def _stall_without_workers(c: Coordinator, workers: list[LocalWorker]) -> None:
    """A run on local workers alone cannot go on once they have all exited (an import error, say):
    no evaluation goes out, so none is lost, and the run would wait for ever."""
    if (
        c.engine.stats.stalled is None
        and not c.stats.workers_alive
        and all(w.proc.poll() is not None for w in workers)
    ):
        codes = ", ".join(str(w.proc.returncode) for w in workers)
        c.engine.stats.stalled = (
            f"every local worker exited (exit codes {codes}; their last lines are in the log)"
        )


def summary_metadata(summary: CoordinatorSummary) -> dict[str, str]:
    fs = summary.stats
    return run_summary(
        summary.engine,
        summary.wall_time,
        len(fs.workers_seen),
        fs.redispatched,
        fs.duplicates,
        fs.bad_messages,
        fs.forged,
        fs.impostors,
        {
            "checks": fs.checks,
            "verified": fs.verified,
            "unverified": fs.unverified,
            "failed_checks": fs.failed_checks,
            "convictions": fs.convictions,
            "platform_differences": fs.platform_differences,
            "quarantines": fs.quarantines,
            "migrants_out": fs.migrants_out,
            "migrants_in": fs.migrants_in,
        },
    )


def run_islands(
    cfg: FarmConfig,
    listen: list[str],
    connect: list[str],
    zenoh_config: Path | None,
    local_workers: int,
    quiet: bool,
    echo: Callable[[str], None] = print,
    output: Path | None = None,
    overwrite: bool = False,
    secure: Path | None = None,
    recorder_mode: RecorderMode = RecorderMode.LOCAL,
) -> int:
    """``[islands] count`` > 1: this process is the run's router (and starts its local workers); each
    island is a `farm coordinator --island I` process of its own, with its own population, seed
    (the run's plus I), recorder and file. Returns how many islands did not end cleanly: the others
    go on without them (docs/algorithm.md, "Islands")."""
    if cfg.source.startswith("<"):
        raise ValueError("a run of several islands needs its configuration in a file (--config)")
    if not listen and zenoh_config is None:
        listen = ["tcp/127.0.0.1:0"]
    base = new_run_id()
    session = zenoh.open(session_config("router", listen, connect, zenoh_config))
    islands: list[subprocess.Popen[str]] = []
    readers: list[threading.Thread] = []
    workers: list[LocalWorker] = []
    failed = 0
    try:
        endpoint = local_endpoint(listening_endpoints(session))
        isl = cfg.islands
        echo(
            f"run {base}: {isl.count} islands of population {cfg.engine.population} (migrants: "
            f"{isl.migrants} every {isl.migration_interval} tournaments, {isl.topology}); "
            f"router on {endpoint}"
        )
        for k in range(isl.count):
            cmd = [
                sys.executable, "-m", "app", "coordinator", "--config", cfg.source, "--island", str(k),
                "--run-base", base, "--seed", str(cfg.run.seed + k), "--connect", endpoint,
                "--listen", "tcp/127.0.0.1:0", "--recorder", recorder_mode.value,
            ]  # fmt: skip
            if output is not None:
                cmd += ["--output", str(output.with_name(f"{output.stem}-i{k}{output.suffix}"))]
            if overwrite:
                cmd.append("--overwrite")
            if quiet:
                cmd.append("--quiet")
            if secure is not None:
                cmd += ["--secure", str(secure)]
            p = subprocess.Popen(
                cmd, stdin=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, errors="replace"
            )
            reader = threading.Thread(target=_forward, args=(p, f"island {k}"), daemon=True)
            reader.start()
            islands.append(p)
            readers.append(reader)
        if local_workers:
            workers = start_local_workers(cfg, local_workers, endpoint, base, secure)
        running = dict(enumerate(islands))
        while running:  # said as each ends, in the order they end
            for k, p in list(running.items()):
                code = p.poll()
                if code is None:
                    continue
                del running[k]
                if code != 0:
                    failed += 1
                    log.error(
                        "island %d ended with exit code %d; the run went on without it (resume it with "
                        "`farm coordinator --resume ITS-FILE.mcap --connect %s`)", k, code, endpoint,
                    )  # fmt: skip
            time.sleep(0.2)
        # an island resumed by hand joins through this router and these workers: keep them for it
        while _islands_alive(session, Keys(cfg.farm.prefix), base):
            time.sleep(0.5)
    finally:
        stop_processes(islands)
        stop_workers(workers)
        for r in readers:
            r.join(timeout=5)
        for p in islands:
            if p.stderr is not None:
                p.stderr.close()
        session.close()
    echo(f"run {base}: {len(islands) - failed} of {len(islands)} islands ended cleanly")
    return failed


def _islands_alive(session: zenoh.Session, keys: Keys, base: str) -> bool:
    for reply in session.liveliness().get(keys.coordinators, timeout=2.0):
        run = keys.run_of(str(reply.ok.key_expr)) if reply.ok is not None else None
        if run is not None and run != base and island_base(run) == base:
            return True
    return False
