"""``farm recorder``: the process that writes a run's MCAP from the bus (record/feed.py).

It finds a run (``--run`` or the newest), announces itself, pulls the coordinator's feed batch by
batch, takes the workers' trajectories by digest, and writes everything with the same writer a
coordinator uses for a file of its own (record/writer.py, :class:`McapOut`). It acknowledges a
batch only once it is flushed to the file, so a recorder killed at any moment leaves a readable file
(``farm log recover``) and a new recorder takes over from the first batch not flushed.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from farm.auth import OPEN_KEY, Session, new_identity
from farm.bus import MAX_MESSAGE_BYTES, Keys, ask_sealed, handshake
from farm.collector import seldom_collected
from farm.config import ConfigError, config_of
from farm.ratelimit import RateLimitedLog
from farm.wire import DIGEST_BYTES, WireError
from record.feed import (
    JSON_TOPICS,
    TrajectoryMatcher,
    decode_record_reply,
    decode_trajectories,
    encode_record_query,
)
from record.messages import MESSAGE_OF_ITEM
from record.writer import McapOut

log = logging.getLogger("farm.recorder")
MAX_WAITING = 256 << 20  # bytes of trajectory messages waiting to be read
RUN_SILENT_LIMIT = 3.0  # s without an answer to the feed before asking whether the coordinator is there
# s between two pulls of the feed while it keeps up: each pull is a sealed query and answer on both
# sides, so fewer and larger batches cost the coordinator and the recorder less an evaluation (at
# the demo's rate a pull as soon as the last one was written took 54 batches a second)
PULL_INTERVAL = 0.2


class RecorderError(RuntimeError):
    """The recorder cannot do its job (no run, another recorder has it); the text says why."""


@dataclass
class RecordingSummary:
    run: str
    path: Path | None
    batches: int
    evaluations: int
    trajectories: dict[str, int]
    bad_items: int
    ended: bool  # the coordinator's end arrived (else it vanished, or we were stopped)


class Recorder:
    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        run: str | None = None,
        output: Path | None = None,
        overwrite: bool = False,
        poll: float = 0.05,
        pull_interval: float = PULL_INTERVAL,
        trajectory_wait: float = 30.0,
        find_timeout: float = 60.0,
        run_key: bytes = OPEN_KEY,
    ) -> None:
        self.session = session
        self.keys = keys
        self.run_filter = run
        self.output = output
        self.overwrite = overwrite
        self.poll = poll  # s to wait after a pull that brought nothing
        self.pull_interval = pull_interval
        self._behind = False  # the last answer left sealed batches for the next pull
        self.find_timeout = find_timeout
        self.identity = new_identity(f"recorder-{socket.gethostname().split('.')[0]}-{os.getpid()}")
        self.name = self.identity.id
        self.run_key = run_key  # the feed is taken only from a coordinator that proves it holds it
        self.sealed: Session | None = None  # the session with the run's coordinator
        self.strangers = 0  # coordinator tokens and replies that did not prove the run key
        self.bad = RateLimitedLog(log)
        self.out: McapOut | None = None
        self.path: Path | None = None
        self.matcher = TrajectoryMatcher(self._write_trajectory, wait=trajectory_wait)
        self._arrivals: deque[bytes] = deque()  # trajectory messages, from Zenoh's thread
        self._arrival_lock = threading.Lock()
        self._arrival_bytes = 0  # what waits in _arrivals: past MAX_WAITING new messages are dropped
        self._next: int | None = None  # the next batch wanted (None: start afresh)
        self._durable = 0  # every batch below this is flushed to the file
        self._first = 0
        self.batches = 0
        self.pulls = 0  # answers to the feed query that brought batches
        self._first_pull: float | None = None  # when the first of them came (time.monotonic)
        self.evaluations = 0
        self.bad_items = 0
        self._ended = False

    # -- finding the run ------------------------------------------------------------------------------
    def find_run(self, stop: threading.Event) -> str:
        """The newest run whose coordinator proves it holds the run key (a stranger's token, or a
        run of another key, is passed over and counted); its session is kept in ``sealed``."""
        deadline = time.monotonic() + self.find_timeout
        while not stop.is_set() and time.monotonic() < deadline:
            runs = set()
            for reply in self.session.liveliness().get(self.keys.coordinators, timeout=2.0):
                if reply.ok is not None:
                    run = self.keys.run_of(str(reply.ok.key_expr))
                    if run is not None and (self.run_filter is None or run == self.run_filter):
                        runs.add(run)
            for run in sorted(runs, reverse=True):  # run ids sort by start time: the newest first
                if self._hello(run):
                    return run
                self.strangers += 1
                log.warning("run %s: its coordinator did not prove it holds the run key; passed over", run)
            stop.wait(0.5)
        what = f"run {self.run_filter}" if self.run_filter else "any run"
        raise RecorderError(
            f"no coordinator of {what} that holds this run key answered within {self.find_timeout:.0f} s"
        )

    def _hello(self, run: str) -> bool:
        self.sealed, strangers = handshake(
            self.session, self.keys, run, "recorder", self.identity, self.run_key
        )
        self.strangers += strangers
        return self.sealed is not None

    def _coordinator_there(self, run: str) -> bool:
        """Whether the run's coordinator token still answers a liveliness query."""
        try:
            return any(
                r.ok is not None
                for r in self.session.liveliness().get(self.keys.coordinator(run), timeout=1.0)
            )
        except zenoh.ZError:
            return False

    # -- serving --------------------------------------------------------------------------------------
    def serve(self, stop: threading.Event) -> RecordingSummary:
        run = self.find_run(stop)  # a second recorder is refused by the coordinator (one at a time)
        sub = self.session.declare_subscriber(
            self.keys.trajectories(run), lambda s: self._arrive(s.payload.to_bytes())
        )
        token = self.session.liveliness().declare_token(self.keys.recorder(run, self.name))
        gone = threading.Event()  # the coordinator's token went away: killed, or its host lost
        watch = self.session.liveliness().declare_subscriber(
            self.keys.coordinator(run),
            lambda s: gone.set() if s.kind == zenoh.SampleKind.DELETE else None,
        )
        log.info("recorder %s records run %s", self.name, run)
        silent_since: float | None = None
        try:
            with seldom_collected():  # as the coordinator (farm/collector.py)
                while not stop.is_set() and not self._ended:
                    began = time.monotonic()
                    got = self._pull(run)
                    self._take_arrivals(run)
                    self.matcher.expire()
                    if gone.is_set() and got is None:  # its token and its feed both gone
                        log.error("the coordinator of run %s is gone; closing the record with what came", run)
                        break
                    if got is None:
                        silent_since = silent_since or time.monotonic()
                        silent = time.monotonic() - silent_since
                        # a router that died with its coordinator may never deliver the token's deletion
                        if silent > RUN_SILENT_LIMIT and not self._coordinator_there(run):
                            log.error("run %s is silent and its coordinator gone; closing the record", run)
                            break
                        if silent > 30.0:
                            log.error("run %s has not answered for 30 s; closing the record", run)
                            break
                    else:
                        silent_since = None
                    if not got:
                        stop.wait(self.poll)
                    elif not self._behind:  # caught up: let the next batch grow
                        stop.wait(max(0.0, self.pull_interval - (time.monotonic() - began)))
                if self._ended:  # the trajectories of the last evaluations may still be on their way
                    deadline = time.monotonic() + min(5.0, self.matcher.wait)
                    while self.matcher.waiting and time.monotonic() < deadline:
                        self._take_arrivals(run)
                        time.sleep(0.02)
        finally:
            self._take_arrivals(run)
            self._close(run)
            if self._ended:
                self._acknowledge(run)
            watch.undeclare()
            sub.undeclare()
            token.undeclare()
        return RecordingSummary(
            run, self.path, self.batches, self.evaluations, self.matcher.stats.__dict__.copy(),
            self.bad_items, self._ended,
        )  # fmt: skip

    def _ask(self, run: str) -> bytes | None:
        """The coordinator's sealed answer to the record query (next batch, acknowledged batches):
        the one reply that opens with the session, None if none came; RecorderError if it refused."""
        if self.sealed is None and not self._hello(run):
            return None
        assert self.sealed is not None
        got = ask_sealed(
            self.session, self.keys.record(run, self.name), self.sealed, "record",
            encode_record_query(self._next, self._durable), 5.0, MAX_MESSAGE_BYTES,
        )  # fmt: skip
        self.strangers += got.strangers
        if got.strangers:
            self.bad.warning(
                "stranger", "dropped %d record replies that did not open (a relay?)", got.strangers
            )
        if got.error is not None:  # another recorder holds the feed, or our query was not one
            raise RecorderError(f"run {run} refused this recorder: {got.error}")
        if got.body is None and got.no_session:
            self.sealed = None  # the coordinator no longer has our session: hello again next time
        return got.body

    def _pull(self, run: str) -> int | None:
        """Ask for the next batches and write them; the number taken, None if nobody answered."""
        body = self._ask(run)
        if body is None:
            return None
        try:
            obj = decode_record_reply(body)
        except WireError as exc:
            self.bad_items += 1
            self.bad.warning("bad-feed", "dropped a bad record reply: %s", exc)
            return 0
        if self.out is None:
            self._open(run, obj)
        batches = obj["batches"]
        if obj["last"] > self._next and (not batches or batches[0][0] > self._next):
            raise RecorderError(  # acknowledged by another recorder: this file would end silently short
                f"run {run} no longer holds record batch {self._next} (batches up to {obj['last']} "
                "were acknowledged by another recorder); closing this file"
            )
        taken = 0
        for seq, packed in batches:
            if seq != self._next:
                continue  # a batch already written
            self._apply_batch(seq, packed)
            taken += 1
        self._behind = obj["last"] > self._next  # "last": the next batch to be sealed; more wait
        if taken:
            self.pulls += 1
            self._first_pull = self._first_pull or time.monotonic()
        return taken

    def _acknowledge(self, run: str) -> None:
        """Tell the coordinator that the last batch is in the file: it may close now."""
        try:
            self._ask(run)
        except RecorderError as exc:
            log.warning("the last acknowledgement was refused: %s", exc)

    def _open(self, run: str, obj: dict[str, Any]) -> None:
        start = obj.get("start")
        if not isinstance(start, dict) or not isinstance(start.get("metadata"), dict):
            raise RecorderError(f"run {run}'s first record reply carries no start (an older build?)")
        metadata = start["metadata"]
        try:
            cfg = config_of(metadata)
        except ConfigError as exc:
            raise RecorderError(f"run {run}: {exc}") from None
        self.matcher.walk = cfg.task.signed_fitness  # a walk's trajectories have a walk's columns
        first = int(obj["first"])
        path = self.output if self.output is not None else Path(str(start.get("path") or f"runs/{run}.mcap"))
        if first > 0 and self.output is None:  # an earlier recorder wrote the batches before
            path = path.with_name(f"{path.stem}-from{first}.mcap")
        run_meta = dict(metadata["run"])
        run_meta["recorder"] = self.name
        if first > 0:
            run_meta["continues_at_batch"] = str(first)
        self.out = McapOut(
            path, cfg, {"run": run_meta, "config": metadata["config"]}, self.overwrite,
            str(start.get("compression", "zstd")),
        )  # fmt: skip
        self.path = path
        self._first = self._next = first
        self._durable = first
        resume = start.get("resume")
        if resume and first == 0:  # a resumed segment starts with what its checkpoint covers
            self.out.resume_from(Path(resume[0]), int(resume[1]))
        log.info("recording run %s to %s (from batch %d)", run, path, first)

    def _apply_batch(self, seq: int, packed: bytes) -> None:
        assert self.out is not None
        try:
            items = msgpack.unpackb(packed, raw=False, strict_map_key=False)
        except Exception as exc:  # a batch that cannot be read: skipped, counted
            items = []
            self.bad_items += 1
            self.bad.warning("bad-batch", "record batch %d cannot be read: %r", seq, exc)
        for item in items if isinstance(items, list) else []:
            try:
                self._apply(item)
            except Exception as exc:  # an item that cannot be applied costs itself only
                self.bad_items += 1
                self.bad.warning("bad-item", "dropped a record item of batch %d: %r", seq, exc)
        self.batches += 1
        self._next = seq + 1

    def _apply(self, item: list[Any]) -> None:
        out = self.out
        assert out is not None
        kind = item[0]
        if kind == "j":  # a JSON message's bytes, encoded by the coordinator (protocol 7)
            topic, data = JSON_TOPICS[item[1]], item[2]
            if not isinstance(data, bytes):
                raise ValueError(f"a {topic} message must be JSON bytes, not {type(data).__name__}")
            out.write(topic, data, float(item[3]))
            if topic == "/evaluation":
                self.evaluations += 1
        elif kind == "m":  # a message to make from its compact item (record/messages.py; protocol 8)
            topic = JSON_TOPICS[item[1]]
            if topic not in MESSAGE_OF_ITEM or not isinstance(item[2], list):
                raise ValueError(f"a {topic} message does not come as an item")
            out.message(topic, item[2], float(item[3]))
            if topic == "/evaluation":
                self.evaluations += 1
        elif kind == "td":
            eval_id, dig, t, replay = item[1:5]
            if not isinstance(dig, bytes) or len(dig) != DIGEST_BYTES:
                raise ValueError("a trajectory digest must be 32 bytes")
            self.matcher.expect(int(eval_id), dig, float(t), None if replay is None else float(replay))
        elif kind == "tb":
            self.matcher.stats.expected += 1
            self._write_trajectory(int(item[1]), bytes(item[2]), float(item[3]), item[4])
            self.matcher.stats.written += 1
        elif kind == "l":
            out.log(bytes(item[1]), float(item[2]))
        elif kind == "f":
            out.flush()
            self._durable = self._next + 1 if self._next is not None else 0
        elif kind == "c":
            out.checkpoint(bytes(item[1]), float(item[2]))
            self._durable = self._next + 1 if self._next is not None else 0
        elif kind == "e":
            self._summary = item[1] if isinstance(item[1], dict) else {}
            self._ended = True
            self._durable = self._next + 1 if self._next is not None else 0
        else:
            raise ValueError(f"unknown record item {kind!r}")

    def _write_trajectory(self, eval_id: int, payload: bytes, t: float, replay: float | None) -> None:
        assert self.out is not None
        self.out.trajectory(eval_id, payload, t, replay)

    def _arrive(self, data: bytes) -> None:
        """From Zenoh's thread: queue a trajectory message, unless too much waits already (a recorder
        that falls behind, or a peer flooding the key): then it is dropped and counted."""
        with self._arrival_lock:
            if self._arrival_bytes + len(data) > MAX_WAITING:
                self.matcher.stats.dropped += 1
                return
            self._arrival_bytes += len(data)
        self._arrivals.append(data)

    def _take_arrivals(self, run: str) -> None:
        while self._arrivals:
            data = self._arrivals.popleft()
            with self._arrival_lock:
                self._arrival_bytes -= len(data)
            try:
                got_run, items = decode_trajectories(data)
                if got_run != run:
                    raise WireError(f"trajectory message for run {got_run!r}, recording {run!r}")
            except WireError as exc:
                self.matcher.stats.bad += 1
                self.bad.warning("bad-trajectory", "dropped a trajectory message: %s", exc)
                continue
            if self.out is None:  # not started: no evaluation can claim them yet
                self.matcher.stats.unclaimed += len(items)
                continue
            for payload in items:
                try:
                    self.matcher.arrive(payload)
                except Exception as exc:  # a trajectory that cannot be written costs itself only
                    self.matcher.stats.bad += 1
                    self.bad.warning("bad-trajectory", "dropped a trajectory: %r", exc)

    def _close(self, run: str) -> None:
        if self.out is None:
            return
        self.matcher.expire(everything=True)
        ts = self.matcher.stats
        recording = {
            "recorder": self.name,
            "batches": str(self.batches),
            "first_batch": str(self._first),
            "evaluations": str(self.evaluations),
            "ended": str(self._ended).lower(),
            "bad_items": str(self.bad_items),
            "pulls": str(self.pulls),  # and the seconds from the first to the close: about 1/PULL_INTERVAL
            "pulling_seconds": f"{time.monotonic() - (self._first_pull or time.monotonic()):.3f}",
            **{f"trajectories_{k}": str(v) for k, v in ts.__dict__.items()},
        }
        self.out.writer.add_metadata("recording", recording)
        summary = getattr(self, "_summary", None)
        self.out.close(summary or None)
        if ts.missing or ts.dropped or not self._ended:
            log.warning(
                "recorded run %s to %s: %d evaluations, trajectories %d written, %d missing, %d dropped, "
                "%d unclaimed%s", run, self.path, self.evaluations, ts.written, ts.missing, ts.dropped,
                ts.unclaimed, "" if self._ended else "; the run did not end while recording",
            )  # fmt: skip
        else:
            log.info(  # unclaimed: verification re-evaluations' trajectories, and strangers'
                "recorded run %s to %s: %d evaluations, %d trajectories (%d unclaimed, not written)",
                run, self.path, self.evaluations, ts.written, ts.unclaimed,
            )  # fmt: skip
