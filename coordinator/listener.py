"""The record's listener: turns the engine's and the coordinator's events into the record's messages
(docs/recording.md). The algorithm never calls it; it subscribes (STYLE.md, "Logging is a listener").

Its messages go to a :class:`~record.writer.RecordOut`: the run's MCAP file in this process
(:class:`~record.writer.McapOut`), or the feed that a ``farm recorder`` process pulls
(:class:`~record.feed.FeedOut`). Either way it runs in the coordinator's thread and is flushed every
``flush_every`` evaluations or ``flush_seconds``, so a killed coordinator loses at most that. (A writer
thread was tried: on two cores shared with workers it lowered the throughput, 4.5k against 6.6k
evaluations a second with trajectories, as the GIL made the two threads take turns.)
"""

from __future__ import annotations

import logging
import math
import queue
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.events import (
    Abandoned,
    Asked,
    ChannelAdapted,
    Event,
    LostReplaced,
    NewBest,
    RatesAdapted,
    Retracted,
    SigmaAdapted,
    TournamentDone,
)
from coordinator.events import Evaluated as EngineEvaluated
from coordinator.optimizer import AskTell
from farm.codec import genome_to_json
from farm.config import FarmConfig
from farm.genome import Genome
from farm.termination import Cut, ErrorProfile
from farm.wire import WireResult
from record.messages import JOINTS_DTYPE, VALUES_DTYPE
from record.schemas import (
    CACHE_WORKER,
    ORDER_ABANDON,
    ORDER_ASK,
    ORDER_HANDED_OUT,
    ORDER_RETRACT,
    ORDER_TELL,
    encode_wire_trajectory,
)
from record.writer import McapOut, RecordOut, run_metadata

log = logging.getLogger("farm.recorder")
MAX_FORGED_EVENTS = 1000  # forged results recorded one by one; the rest only counted
PROGRESS_SECONDS = 10.0  # between two progress lines in the record's /log
_COMPLETE = Cut.COMPLETE


@dataclass
class _Dispatch:
    individual: int
    genome: Genome
    channel_width: float
    complete: bool
    sent: float
    bound: float


class RecordListener:
    """Turns the engine's and the farm's events into the record's messages, for an :class:`RecordOut`.
    ``RecordListener(path, cfg, run_id)`` writes the file itself; with ``out`` it writes there."""

    def __init__(
        self,
        path: Path | None,
        cfg: FarmConfig,
        run_id: str,
        overwrite: bool = False,
        flush_every: int = 200,
        flush_seconds: float = 2.0,
        clock: Any = time.time,
        compression: str = "zstd",
        lineage: dict[str, str] | None = None,
        out: RecordOut | None = None,
    ) -> None:
        self.cfg = cfg
        self._penalty = cfg.task.channel.penalty  # read for every evaluation (cfg is frozen)
        self._dt = cfg.task.sim.dt
        self.run_id = run_id
        self.flush_every = flush_every
        self.flush_seconds = flush_seconds
        self.clock = clock
        self.lineage = lineage or {}  # a resumed run: the segment before it (app/resume.py)
        self.metadata = run_metadata(cfg, run_id, lineage, clock)
        if out is None:
            if path is None:
                raise ValueError("a recorder needs a path or an out")
            out = McapOut(path, cfg, self.metadata, overwrite, compression, clock)
        self.path = path
        self.out: RecordOut = out
        self._dispatched: dict[int, _Dispatch] = {}
        self._replay_wanted: set[int] = set()
        self._since_flush = 0  # evaluations since the last flush
        self._unflushed = 0  # messages of any kind since the last flush
        self._last_flush = clock()
        self._last_stats = 0.0
        self._order: list[tuple[int, int]] = []  # (op, value) of engine calls not written yet
        self._order_written = 0
        self.evaluations = 0
        self.forged = 0  # forged results seen (farm/protocol: dispatch tokens)
        self._verified: dict[int, tuple[str, str]] = {}  # eval id -> (why checked, who agreed)
        self.trajectories = 0
        self.checkpoints = 0
        self.log_handler = _McapLogHandler(self)
        self._last_progress: float | None = None  # when the last progress line was written
        self._progress_mark = (0.0, 0)  # (time, evaluations) then

    # -- checkpoints (coordinator/checkpoint.py) -------------------------------------------------------
    COUNTERS = ("evaluations", "trajectories", "forged", "_order_written", "checkpoints")

    def counters(self) -> dict[str, int]:
        return {name: getattr(self, name) for name in self.COUNTERS}

    def checkpoint(self, make: Callable[[dict[str, int]], bytes]) -> int:
        """Flush, then attach ``make(counters)``: the state as of every message so far. Returns the
        checkpoint's size in bytes."""
        self.flush()
        self.checkpoints += 1
        return self.out.checkpoint(make(self.counters()), self.clock())

    def resume_counters(self, counters: dict[str, int]) -> None:
        for name in self.COUNTERS:
            setattr(self, name, int(counters.get(name, 0)))

    def close(self, summary: dict[str, str] | None = None) -> None:
        self.log_handler.drain()
        self._write_order()
        if summary:
            self._say(self._end_line(summary))
        self.out.close(summary)

    def _say(self, text: str, level: int = logging.INFO) -> None:
        """A line in the record's /log only: the console has its own panel and status line."""
        self.out.log(log_message(level, text, "farm.record", self.clock()), self.clock())
        self._unflushed += 1

    def _end_line(self, summary: dict[str, str]) -> str:
        got = summary.get
        best = float(got("best_fitness", "inf"))
        line = (
            f"run ended: {got('evaluations', '?')} evaluations in {float(got('wall_time', 'nan')):.1f} s by "
            f"{got('workers', '?')} workers; best fitness "
            f"{best:.6g} ({self.cfg.task.describe(best)}); lost {got('lost', '0')}, re-dispatched "
            f"{got('redispatched', '0')}, bad messages {got('bad_messages', '0')}"
        )
        return line + (f"; stalled: {summary['stalled']}" if "stalled" in summary else "")

    def _progress(self, c: Any, now: float) -> None:
        """Every ``PROGRESS_SECONDS``, a line of where the run stands."""
        if self._last_progress is None:
            self._last_progress, self._progress_mark = now, (now, c.engine.stats.evaluations)
            return
        if now - self._last_progress < PROGRESS_SECONDS:
            return
        st = c.engine.stats
        t0, n0 = self._progress_mark
        rate = (st.evaluations - n0) / max(now - t0, 1e-9)
        self._last_progress, self._progress_mark = now, (now, st.evaluations)
        best = st.best_fitness
        self._say(
            f"progress: {st.evaluations} evaluations ({rate:.0f}/s), {st.tournaments} tournaments, best "
            f"{best:.6g} ({self.cfg.task.describe(best)}); {len(c.stats.workers_alive)} workers"
        )  # one line of the layouts' log panel, which draws a wrapped line over the next

    def _json(self, topic: str, obj: dict[str, Any], log_time: float) -> None:
        self.out.json(topic, obj, log_time)
        self._unflushed += 1

    def _message(self, topic: str, item: list[Any], log_time: float) -> None:
        """A message the writer makes from its compact item (record/messages.py)."""
        self.out.message(topic, item, log_time)
        self._unflushed += 1

    def _maybe_flush(self) -> None:
        self._since_flush += 1
        now = self.clock()
        if self._since_flush >= self.flush_every or now - self._last_flush >= self.flush_seconds:
            self.flush()

    def flush(self) -> None:
        self.log_handler.drain()
        self._write_order()
        self.out.flush()
        self._since_flush = 0
        self._unflushed = 0
        self._last_flush = self.clock()

    # -- listeners -----------------------------------------------------------------------------------
    def on_engine(self, event: Event) -> None:
        if type(event) is EngineEvaluated:  # one a result, the commonest: no clock, no other test
            if event.cached_from is None:
                self._order.append((ORDER_TELL, event.request.eval_id))
            else:
                self._cached_evaluation(event, self.clock())
            return
        now = self.clock()
        if isinstance(event, TournamentDone):
            tournament = [event.number, event.participants, event.parents, event.replaced, event.offspring]
            self._message("/tournament", tournament, now)
        elif isinstance(event, NewBest):
            self._json(
                "/best",
                {
                    "eval_id": event.eval_id,
                    "individual": event.individual,
                    "fitness": event.fitness,
                    "evaluations": event.evaluations,
                    "genome": genome_to_json(event.genome),
                }
                | ({} if event.source is None else {"source": event.source}),
                now,
            )
            self._replay_wanted.add(event.eval_id)
        elif isinstance(event, Asked):
            self._order += [(ORDER_ASK, event.wanted), *((ORDER_HANDED_OUT, i) for i in event.eval_ids)]
        elif isinstance(event, EngineEvaluated) and event.cached_from is not None:
            self._cached_evaluation(event, now)
        elif isinstance(event, EngineEvaluated):
            self._order.append((ORDER_TELL, event.request.eval_id))
        elif isinstance(event, Abandoned):
            self._order.append((ORDER_ABANDON, event.eval_id))
        elif isinstance(event, Retracted):
            self._order.append((ORDER_RETRACT, event.eval_id))
            members = ", ".join(map(str, event.individuals)) or "none still in the queue"
            reason = f"a verification proved it wrong; re-evaluating {members}"
            if event.best is not None:
                reason += f"; it was the run's best, which goes back to {event.best.fitness:.6g}"
                if math.isfinite(event.best.fitness):  # the best again: inspect and report read it
                    b = event.best
                    best: dict[str, Any] = {"eval_id": b.eval_id, "individual": b.individual}
                    best |= {"fitness": b.fitness, "evaluations": self.evaluations}
                    best |= {"genome": genome_to_json(b.genome), "restored": True}
                    self._json("/best", best, now)
            self._event("retracted", event.eval_id, "", reason, now)
        elif isinstance(event, LostReplaced):
            parents = ", ".join(map(str, event.parents)) or "none: a random genome"
            reason = f"individual {event.lost} replaced by {event.replacement} (parents {parents})"
            self._event("replaced", None, "", reason, now)
        elif isinstance(event, ChannelAdapted | RatesAdapted | SigmaAdapted):
            pass  # in /population

    def on_farm(self, kind: str, payload: Any) -> None:
        now = self.clock()
        if kind == "dispatched":
            worker, req, _attempt, _ = payload
            if req.eval_id not in self._dispatched:  # keep the first dispatch time
                self._dispatched[req.eval_id] = _Dispatch(
                    req.individual, req.genome, req.channel_width, req.complete, now, req.bound
                )
        elif kind == "result":
            worker, r, told, _ = payload
            if told.value == "accepted":
                self._evaluation(worker, r, now)
            else:
                reason = "a second result" if told.value == "duplicate" else "an evaluation nobody asked for"
                self._event(told.value, r.eval_id, worker, reason, now)
        elif kind == "refused":
            eval_id, worker, reason = payload
            self._event("refused", eval_id, worker, reason, now)
        elif kind == "redispatched":
            eval_id, worker, reason = payload
            self._event("redispatched", eval_id, worker, reason, now)
        elif kind == "lost":
            eval_id, worker, reason = payload
            self._event("lost", eval_id, worker, reason, now)
            self._dispatched.pop(eval_id, None)
        elif kind == "forged":  # a stranger may send these by the million: the summary has the count
            eval_id, worker = payload
            self.forged += 1
            if self.forged <= MAX_FORGED_EVENTS:
                self._event("forged", eval_id, worker, "not dispatched to this sender with this token", now)
        elif kind == "quarantined":
            worker, length, why = payload
            self._event("quarantined", None, worker, f"{why}: {length:.0f} s", now)
        elif kind == "verified":
            eval_id, _worker, checkers, reason, agreed = payload
            self._verified[eval_id] = (reason, ", ".join(checkers) if agreed else "")
        elif kind == "mismatch":
            eval_id, worker, why = payload
            self._event("mismatch", eval_id, worker, why, now)
        elif kind == "late_checked":  # a best accepted unverified, checked once a checker came
            eval_id, worker, why = payload
            self._event("late_check", eval_id, worker, why, now)
        elif kind == "check_dropped":  # a late check or audit of a told result: its checker's dispatch
            self._dispatched.pop(payload, None)
        elif kind == "worker":
            worker, joined = payload
            self._event("worker_joined" if joined else "worker_left", None, worker, "", now)
        elif kind == "migrants":  # islands: the island named sent (or this one took) n genomes
            island, n, sent = payload
            self._event("emigrated" if sent else "immigrated", None, island, f"{n} genomes", now)

    def _write_order(self) -> None:
        """The engine's calls since the last flush, in their order (``farm rerun`` drives them again)."""
        if not self._order:
            return
        op, value = zip(*self._order, strict=True)
        self._json(
            "/engine/order",
            {"first": self._order_written, "op": list(op), "value": list(value)},
            self.clock(),
        )
        self._order_written += len(self._order)
        self._order.clear()

    def _event(self, kind: str, eval_id: int | None, worker: str, reason: str, now: float) -> None:
        event: dict[str, Any] = {"kind": kind, "worker": worker, "reason": reason}
        if eval_id is not None:
            event["eval_id"] = eval_id
        self._json("/farm/event", event, now)

    def _evaluation_item(
        self,
        eval_id: int,
        d: _Dispatch,
        worker: str,
        attempt: int,
        profile: ErrorProfile,
        wall: float,
        now: float,
        cached_from: int | None = None,
        platform: str = "",
        verified: tuple[str, str] | None = None,
    ) -> list[Any]:
        """The /evaluation message as its compact item (record/messages.py, EVALUATION_FIELDS)."""
        cut = profile.cut
        genome = d.genome
        values = genome.values
        # finite: check_profile let only finite errors and records through
        return [
            eval_id,
            d.individual,
            attempt,
            worker,
            profile.score(profile.width, self._penalty),
            profile.error,
            d.complete,
            cut._value_,  # the enum's value without its descriptor (a tenth of a µs a read)
            profile.steps,
            d.channel_width,
            wall,
            d.sent,
            now,
            cached_from,
            genome.kind._value_,
            genome.joints.astype(JOINTS_DTYPE, copy=False).tobytes(),
            values.shape[1],
            values.astype(VALUES_DTYPE, copy=False).tobytes(),
            d.bound if math.isfinite(d.bound) else None,
            None if cut is _COMPLETE else profile.steps * self._dt,
            profile.record_steps,
            profile.record_d2,
            profile.record_error,
            platform,
            None if verified is None else verified[0],
            "" if verified is None else verified[1],
        ]

    def _evaluation(self, worker: str, r: WireResult, now: float) -> None:
        d = self._dispatched.pop(r.eval_id, None)
        if d is None or r.profile is None:
            return
        # verified: held until other workers evaluated it again (coordinator/verify.py)
        verified = self._verified.pop(r.eval_id, None)
        item = self._evaluation_item(
            r.eval_id, d, worker, r.attempt, r.profile, r.wall_time, now, None, r.platform, verified
        )
        self._message("/evaluation", item, now)
        self.evaluations += 1
        replay = None
        if r.eval_id in self._replay_wanted and (r.trajectory is not None or r.trajectory_digest):
            self._replay_wanted.discard(r.eval_id)
            replay = r.fitness(self._penalty)
        tr = r.trajectory
        if tr is not None:
            try:
                payload = encode_wire_trajectory(r.eval_id, tr)
            except ValueError as exc:  # checked finite on arrival, so only a value beyond fixed point
                log.warning("the trajectory of evaluation %d is not recorded: %s", r.eval_id, exc)
            else:
                self.out.trajectory(r.eval_id, payload, now, replay)
                self.trajectories += 1
        elif r.trajectory_digest:  # published straight to a recorder (record/feed.py)
            self.out.expect_trajectory(r.eval_id, r.trajectory_digest, now, replay)
            self.trajectories += 1
        self._maybe_flush()

    def _cached_evaluation(self, event: EngineEvaluated, now: float) -> None:
        """A result the engine reused: recorded once under its own id, marked, with its source."""
        req = event.request
        d = _Dispatch(req.individual, req.genome, req.channel_width, req.complete, now, req.bound)
        item = self._evaluation_item(
            req.eval_id, d, CACHE_WORKER, 0, event.profile, 0.0, now, event.cached_from
        )
        self._message("/evaluation", item, now)
        self.evaluations += 1
        self._maybe_flush()

    def tick(self, c: Any) -> None:
        """Periodic population statistics (``c`` is the Coordinator); at most once a second. Also
        flushes on time when no evaluation arrives (a stall is when events and logs matter)."""
        now = self.clock()
        if not self.log_handler.waiting.empty():
            self._unflushed += 1  # log lines waiting count as news: written with the next flush
        if self._unflushed and now - self._last_flush >= self.flush_seconds:
            self.flush()
        self._progress(c, now)
        if now - self._last_stats < 1.0:
            return
        self._last_stats = now
        eng = c.engine
        fits = eng.queue_scores()
        lengths = eng.genome_lengths()
        st = eng.stats
        told = max(1, st.results - st.reevaluations)
        makeup = eng.queue_makeup()
        population: dict[str, Any] = {
            "evaluations": st.evaluations,
            "cache_hits": st.cache_hits,
            "tournaments": st.tournaments,
            "length_mean": float(np.mean(lengths)) if lengths else 0.0,
            "length_min": min(lengths, default=0),
            "length_max": max(lengths, default=0),
            "terminated_fraction": st.terminated / told,
            "bound_cut_fraction": st.bound_cuts / told,
            "queue_cut_fraction": makeup[0],
            "queue_steps_mean": makeup[1],
            "rates": dict(eng.rates),
            "workers": len(c.stats.workers_alive),
            "in_flight": c.in_flight,
        }
        # what is not known yet is left out: a placeholder such as 1.8e308 wrecks a plot's axis
        known = {
            "best": st.best_fitness,
            "best_estimate": float(fits.min()) if len(fits) else math.inf,
            "median": float(np.median(fits)) if len(fits) else math.inf,
            "worst": float(fits.max()) if len(fits) else math.inf,
            "channel_width": eng.channel_width if self.cfg.task.channel.enabled else math.inf,
            "rank_width": eng.rank_width if self.cfg.task.channel.enabled else math.inf,
            "bound_level": eng.bound_level(),
            "mutation_sigma": step() if (step := getattr(eng, "mutation_step", None)) else math.inf,
            "steps_per_evaluation": st.steps / st.evaluations if st.evaluations else math.inf,
        }
        population.update({k: v for k, v in known.items() if math.isfinite(v)})
        for name in ("best", "median"):  # plots read these: the viewers have no log scale
            if 0 < known[name] < math.inf:
                population[f"log10_{name}"] = math.log10(known[name])
        self._json("/population", population, now)


def run_summary(
    engine: AskTell,
    wall_time: float,
    workers: int,
    redispatched: int = 0,
    duplicates: int = 0,
    bad_messages: int = 0,
    forged: int = 0,
    impostors: int = 0,
    verification: dict[str, int] | None = None,
) -> dict[str, str]:
    """The ``summary`` metadata record written at a normal end."""
    st = engine.stats
    summary = {
        "digest": engine.digest(),
        "evaluations": str(st.evaluations),
        "cache_hits": str(st.cache_hits),
        "steps": str(st.steps),
        "bound_cuts": str(st.bound_cuts),
        "replaced": str(st.replaced),
        "reevaluations": str(st.reevaluations),
        "refreshes": str(st.refreshes),
        "tournaments": str(st.tournaments),
        "best_fitness": repr(st.best_fitness),
        "wall_time": repr(wall_time),
        "workers": str(workers),
        "redispatched": str(redispatched),
        "duplicates": str(duplicates),
        "lost": str(st.lost),
        "bad_messages": str(bad_messages),
        "forged": str(forged),
        "impostors": str(impostors),
        "retracted": str(st.retracted),
    }
    for key, value in (verification or {}).items():
        summary[key] = str(value)
    if st.stalled is not None:
        summary["stalled"] = st.stalled
    return summary


def record_log(recorder: RecordListener) -> None:
    """INFO and up of the farm's loggers into the record, whatever the console shows."""
    farm_log = logging.getLogger("farm")
    if farm_log.getEffectiveLevel() > logging.INFO:
        farm_log.setLevel(logging.INFO)
    farm_log.addHandler(recorder.log_handler)


def output_path(cfg: FarmConfig, output: Path | None, run_id: str) -> Path | None:
    """The run's file: ``--output`` or ``[record] output``, with {name} and {run} filled in."""
    template = str(output) if output is not None else cfg.record.output
    return Path(template.format(name=cfg.run.name, run=run_id)) if template else None


def record_to_file(
    cfg: FarmConfig, path: Path, run_id: str, overwrite: bool = False, lineage: dict[str, str] | None = None
) -> RecordListener:
    rec = cfg.record
    return RecordListener(
        path,
        cfg,
        run_id,
        overwrite or rec.overwrite,
        rec.flush_every,
        rec.flush_seconds,
        compression=rec.compression,
        lineage=lineage,
    )


_LOG_LEVELS = {logging.DEBUG: 1, logging.INFO: 2, logging.WARNING: 3, logging.ERROR: 4, logging.CRITICAL: 5}


def log_message(level: int, text: str, name: str, t: float, file: str = "", line: int = 0) -> bytes:
    """A foxglove.Log message (the viewer's Log panel) of ``text`` at Python logging ``level``."""
    from foxglove_schemas_protobuf.Log_pb2 import Log

    msg = Log(level=_LOG_LEVELS.get(level, 0), message=text, name=name, file=file, line=line)  # type: ignore[arg-type]
    msg.timestamp.FromNanoseconds(int(t * 1e9))
    return msg.SerializeToString()


class _McapLogHandler(logging.Handler):
    """Log records to ``/log`` as foxglove.Log, so the viewer's Log panel shows them."""

    def __init__(self, recorder: RecordListener) -> None:
        super().__init__(logging.INFO)
        self.recorder = recorder
        # Records come from any thread (the local workers' stderr readers, Zenoh's); the MCAP writer
        # has no lock, so they wait here for the recorder's own thread (drain, at each write or tick).
        self.waiting: queue.SimpleQueue[tuple[bytes, float]] = queue.SimpleQueue()

    def emit(self, record: logging.LogRecord) -> None:
        try:
            data = log_message(
                record.levelno,
                record.getMessage(),
                record.name,
                record.created,
                record.pathname,
                record.lineno,
            )
            self.waiting.put((data, record.created))
        except Exception:  # logging must never take the run down
            self.handleError(record)

    def drain(self) -> None:
        while True:
            try:
                data, created = self.waiting.get_nowait()
            except queue.Empty:
                return
            self.recorder.out.log(data, created)
            self.recorder._unflushed += 1
