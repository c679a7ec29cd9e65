"""``farm coordinator``: a run over Zenoh, optionally with local worker processes."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from app.bus_options import BusRunOptions, RecorderMode, RecordIncomplete, router_session
from app.local_processes import (
    LocalProcess,
    LocalRecorder,
    free_loopback_endpoint,
    local_endpoint,
    start_local_workers,
    stop_local,
)
from app.progress import Progress
from app.resume import Resumed, checkpoints, open_record, start_segment, target
from coordinator.coordinator import Coordinator
from coordinator.events import RunStalled
from coordinator.listener import RecordListener, record_log, run_summary
from coordinator.stats import CoordinatorSummary
from farm.auth import RUN_KEY_ENV, AuthError, run_key_from_environment
from farm.bus import Keys, listening_endpoints
from farm.config import FarmConfig
from record.feed import FeedOut
from record.writer import run_metadata

log = logging.getLogger("farm.coordinator")

Tick = Callable[[Coordinator], None]


def run(
    cfg: FarmConfig,
    opts: BusRunOptions,
    resumed: Resumed | None = None,
    run_id: str | None = None,
    island: int | None = None,
) -> CoordinatorSummary:
    """A run through the farm; with ``resumed`` (app/resume.py) the next segment of a crashed one;
    with ``island`` one island of a run of several (``run_id`` its island run id, run_islands).
    FileExistsError if its record would replace a file without ``overwrite``; RunStalled, after the
    record is closed and the summary printed, if the run stalled."""
    cfg, run_id, path = target(cfg, opts.output, resumed, run_id)
    path = _record_path(cfg, opts, run_id, path)
    local_processes = bool(opts.local_workers) or opts.recorder_mode is RecorderMode.LOCAL
    # the session first: if it cannot open (a port in use), no half-written file is left behind
    farm_run = _FarmRun(cfg, opts, run_id, path, router_session(opts, local_processes))
    try:
        summary = farm_run.run(resumed, island)
    finally:
        farm_run.close()
    farm_run.report(summary, island)
    if summary.engine.stats.stalled is not None:
        raise RunStalled(summary.engine.stats.stalled)
    if farm_run.missing is not None:
        raise RecordIncomplete(
            f"{farm_run.missing} evaluations of run {run_id} are in no recorder's file, nor is its end "
            "(the summary and last checkpoint): the recorder did not take them; its log says why"
        )
    return summary


def run_key_of(opts: BusRunOptions) -> bytes:
    """The options' run key, else the environment's (the CLI puts the one it resolved there)."""
    if opts.run_key is not None:
        return opts.run_key
    found = run_key_from_environment()
    if found is None:
        raise AuthError(f"no run key: set {RUN_KEY_ENV} or give BusRunOptions.run_key")
    return found[0]


def _record_path(cfg: FarmConfig, opts: BusRunOptions, run_id: str, path: Path | None) -> Path | None:
    """The file the run records to; FileExistsError if it is this process's to write and would
    replace one without leave to."""
    if opts.recorder_mode is RecorderMode.REMOTE and path is None:
        path = Path(f"runs/{cfg.run.name}-{run_id}.mcap")  # a suggestion: the recorder may write elsewhere
    exists = opts.recorder_mode is not RecorderMode.REMOTE and path is not None and path.exists()
    if exists and not (opts.overwrite or cfg.record.overwrite):
        raise FileExistsError(f"{path} exists; choose another --output or pass --overwrite")
    return path


@dataclass
class _FarmRun:
    """One coordinator's run and what it starts beside it (the record, a recorder process, local
    workers), kept so that :meth:`close` stops whatever was started, however far the start got."""

    cfg: FarmConfig
    opts: BusRunOptions
    run_id: str
    path: Path | None
    session: zenoh.Session
    progress: Progress | None = None
    listener: RecordListener | None = None
    feed: FeedOut | None = None  # the record goes to a recorder process over the bus
    local_recorder: LocalRecorder | None = None
    trajectory_endpoint: str | None = None  # where the local recorder hears the local workers' trajectories
    workers: list[LocalProcess] = field(default_factory=list)
    coordinator: Coordinator | None = None
    summary: CoordinatorSummary | None = None
    cpu_start: float = 0.0
    missing: int | None = None  # evaluations that reached no recorder's file; None: the record is whole

    def run(self, resumed: Resumed | None, island: int | None) -> CoordinatorSummary:
        """Start the record, the coordinator and the local processes, then run to the end."""
        cfg, opts, run_id = self.cfg, self.opts, self.run_id
        self.progress = Progress(quiet=opts.quiet, echo=opts.echo)
        endpoints = listening_endpoints(self.session)
        self._open_record(resumed)
        e = cfg.engine
        opts.echo(
            f"run {run_id}: population {e.population}, queue {e.queue_capacity}, up to {e.max_tournaments} "
            f"tournaments ({cfg.source}); listening on {', '.join(endpoints) or '(nothing)'}"
        )
        self.coordinator = Coordinator(
            cfg,
            self.session,
            run_id,
            resume=resumed.checkpoint if resumed is not None else None,
            island=island,
            run_key=run_key_of(opts),
        )
        ticks: list[Tick] = [self.progress, *self._record_ticks(self.coordinator, endpoints)]
        if opts.local_workers:
            workers = start_local_workers(
                cfg, opts.local_workers, local_endpoint(endpoints), run_id, opts.secure,
                recorder_endpoint=self.trajectory_endpoint,
            )  # fmt: skip
            self.workers = workers
            ticks.append(lambda c: _stall_without_workers(c, workers))
        if not cfg.farm.verify_local_workers:  # its own workers, and an island's its run's: unchecked
            own = [w.worker_id for w in self.workers if w.worker_id is not None]
            self.coordinator.trust([*own, *opts.trusted_workers])  # (Checks.trusted)
        self.cpu_start = time.process_time()  # the run's own CPU, not the imports' and the set-up's
        self.summary = self.coordinator.run(on_tick=_each(ticks))
        return self.summary

    def _open_record(self, resumed: Resumed | None) -> None:
        if self.path is not None and self.opts.recorder_mode is RecorderMode.INLINE:
            self.listener = open_record(self.cfg, self.path, self.run_id, self.opts.overwrite, resumed)
        elif self.path is not None:  # served on the bus once the coordinator (its sessions) exists
            self.listener, self.feed = open_feed(self.cfg, self.path, self.run_id, resumed)

    def _record_ticks(self, coordinator: Coordinator, endpoints: list[str]) -> list[Tick]:
        """Connect the record to the coordinator (and start its recorder process); its ticks."""
        cfg, echo, path, listener = self.cfg, self.opts.echo, self.path, self.listener
        ticks: list[Tick] = []
        if listener is not None:
            attach(listener, coordinator, cfg)
            ticks.append(listener.tick)
            ticks.append(checkpoints(listener, coordinator.checkpoint, cfg.record.checkpoint_seconds))
        if self.feed is not None:
            assert path is not None
            self.feed.open(self.session, Keys(cfg.farm.prefix), coordinator.sessions)
            coordinator.publish_trajectories = cfg.record.trajectories
            coordinator.dispatch_gate = self.feed.may_dispatch
            coordinator.end_gate = self.feed.has_recorder
            coordinator.start_gate = self.feed.has_recorder
            if self.opts.recorder_mode is RecorderMode.LOCAL:
                endpoint = local_endpoint(endpoints)
                # the local workers' trajectories straight to it, past this process's router (plain
                # tcp on loopback: a secured or configured bus keeps the router's path)
                if self.opts.local_workers and self.opts.secure is None and self.opts.zenoh_config is None:
                    self.trajectory_endpoint = free_loopback_endpoint()
                self.local_recorder = LocalRecorder(
                    cfg, endpoint, self.run_id, path, self.opts.secure, listen=self.trajectory_endpoint
                )
                ticks.append(self.local_recorder.watch)
                echo(f"recording to {path} (a local recorder process)")
            else:
                echo(f"waiting for a recorder on the bus (`farm recorder --run {self.run_id}`); file {path}")
        elif listener is not None:
            echo(f"recording to {path}")
        return ticks

    def close(self) -> None:
        """Stop what was started; the session closes last, whatever failed before."""
        if self.progress is not None:
            self.progress.stop()
        stop_local(self.workers)
        try:
            if self.listener is not None:
                self._close_record(self.listener)
            if self.feed is not None:
                self.missing = _hand_over(self.feed, self.local_recorder, self.opts.handover_seconds)
        finally:
            if self.feed is not None:
                self.feed.undeclare()
            if self.local_recorder is not None:
                self.local_recorder.stop()
            self.session.close()

    def _close_record(self, listener: RecordListener) -> None:
        logging.getLogger("farm").removeHandler(listener.log_handler)
        metadata = None
        try:
            if self.coordinator is not None:  # the state at exit: resumable, even after Ctrl-C
                listener.checkpoint(self.coordinator.checkpoint)
            metadata = summary_metadata(self.summary) if self.summary is not None else None
        finally:  # the record is closed (and readable) even if the summary cannot be made
            listener.close(metadata)

    def report(self, summary: CoordinatorSummary, island: int | None) -> None:
        """The lines that end a run: its counts, its best and where its record went."""
        echo, st, path, listener = self.opts.echo, summary.engine.stats, self.path, self.listener
        cpu = (time.process_time() - self.cpu_start) / max(1, st.evaluations + st.cache_hits) * 1e6
        echo(_done_line(summary, cpu, island))
        best = st.best_fitness
        echo(f"best fitness {best:.6f} (complete evaluation; {self.cfg.task.describe(best)})")
        if listener is not None and self.feed is None:
            size = path.stat().st_size if path is not None else 0
            echo(f"recorded {listener.evaluations} evaluations, {listener.trajectories} trajectories to "
                 f"{path} ({size / 1e6:.1f} MB)")  # fmt: skip
        elif listener is not None and self.local_recorder is not None:
            for line in self.local_recorder.reports:
                echo(line)


def _done_line(summary: CoordinatorSummary, cpu_per_result: float, island: int | None) -> str:
    """The run's counts; ``cpu_per_result``: this process's CPU per result, µs."""
    st, fs = summary.engine.stats, summary.stats
    return (
        f"done: {st.evaluations} evaluations, {st.tournaments} tournaments in {summary.wall_time:.1f} s "
        f"({st.evaluations / max(summary.wall_time, 1e-9):.0f}/s) by {len(fs.workers_seen)} workers; "
        f"{st.cache_hits} answered from the cache; re-dispatched {fs.redispatched}, duplicates "
        f"{fs.duplicates}, lost {st.lost} (replaced), bad messages {fs.bad_messages}, "
        f"forged results {fs.forged}, impostors {fs.impostors}, unauthenticated messages "
        f"{fs.unauthenticated}; verified {fs.verified} of {fs.checks} checked results"
        + (f" ({fs.audits} audited after use)" if fs.audits else "")
        + (f", {fs.trusted} results of its own local workers not checked" if fs.trusted else "")
        + f", convicted {fs.convictions}, platform differences {fs.platform_differences}"
        + (f"; migrants sent {fs.migrants_out}, taken {fs.migrants_in}" if island is not None else "")
        + f"; this process's CPU {cpu_per_result:.0f} µs per result"
    )


def open_feed(
    cfg: FarmConfig, path: Path, run_id: str, resumed: Resumed | None
) -> tuple[RecordListener, FeedOut]:
    """The run's recorder writing to the bus: a recorder process takes the feed (record/feed.py)."""
    lineage = resumed.lineage if resumed is not None else None
    rec = cfg.record
    feed = FeedOut(run_id, run_metadata(cfg, run_id, lineage), str(path), rec.compression, rec.max_backlog)
    listener = RecordListener(
        None,
        cfg,
        run_id,
        flush_every=rec.flush_every,
        flush_seconds=rec.flush_seconds,
        lineage=lineage,
        out=feed,
    )
    if resumed is not None:
        start_segment(listener, resumed)
    return listener, feed


def _hand_over(feed: FeedOut, local: LocalRecorder | None, timeout: float | None) -> int | None:
    """Wait until the recorder has everything in its file (the coordinator's end included); None if
    it has, else the number of evaluations that reached no file (0: only the end is missing)."""
    backlog = feed.backlog()
    if timeout is None:
        timeout = 120.0 if local is None else 60.0
    if feed.wait_drained(timeout=timeout):
        if local is not None:
            local.wait_exit()
        return None
    missing = feed.missing_evaluations()
    log.error(
        "the recorder did not take the end of the record: %d record items, %d of them evaluations, were "
        "not written (of %d waiting at the end); the file ends before them",
        feed.backlog(), missing, backlog,
    )  # fmt: skip
    return missing


def attach(listener: RecordListener, coordinator: Coordinator, cfg: FarmConfig) -> None:
    coordinator.engine.subscribe(coordinator.guard(listener.on_engine))
    coordinator.subscribe(listener.on_farm)
    coordinator.want_trajectories = cfg.record.trajectories
    record_log(listener)


def _each(ticks: list[Tick]) -> Tick:
    """One tick calling every one, each guarded on its own: a panel failure must not stop the record."""

    def tick(c: Coordinator) -> None:
        for t in ticks:
            c.call_guarded(t, "tick")

    return tick


def _stall_without_workers(c: Coordinator, workers: list[LocalProcess]) -> None:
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
            "trusted": fs.trusted,
            "failed_checks": fs.failed_checks,
            "convictions": fs.convictions,
            "platform_differences": fs.platform_differences,
            "quarantines": fs.quarantines,
            "migrants_out": fs.migrants_out,
            "migrants_in": fs.migrants_in,
            "migrants_dropped": fs.migrants_dropped,
            "sessions": fs.sessions,
            "unauthenticated": fs.unauthenticated,
            "hellos_dropped": fs.hellos_dropped,
            "queries": fs.queries,  # work requests answered or held: results / queries is the batching
        },
    )
