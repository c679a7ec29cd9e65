"""The record's feed (issue 12): what reaches ``farm recorder``, which writes the run's MCAP off the
coordinator's path. Both ends are here: the coordinator's (:class:`FeedOut`) and the recorder's.

Two streams reach the recorder (docs/recording.md, "The recorder role"):

- **The feed**, coordinator to recorder. The coordinator's :class:`~coordinator.listener.RecordListener`
  writes to a :class:`FeedOut`: each message it would write becomes a compact item, and items go out in
  numbered batches. The recorder pulls them with a query on ``{prefix}/runs/{run}/record/{recorder}``
  that says the next batch it wants and the batches it has flushed to its file; the coordinator
  forgets only those. Query and reply are sealed with the recorder's session (farm/auth.py): a
  stranger cannot ack batches away or read them, a relay cannot change them. One recorder holds the
  feed at a time; another is refused, counted and logged until the holder's token goes or it has
  been silent for HOLDER_SILENCE. A recorder that falls behind, or is gone, leaves the batches waiting; past
  ``[record] max_backlog`` items the coordinator hands out no new work until it catches up, so
  evaluation records are never dropped (back-pressure); only an item holding a value that cannot be
  packed (a bug) is, alone, logged and counted in the end's summary (``record_items_dropped``). A
  new recorder takes over from the first batch not flushed.
- **Trajectories**, worker to recorder. A worker asked to publish puts each trajectory's protobuf
  bytes (legfarm.Trajectory) on ``{prefix}/runs/{run}/trajectories/{worker}`` and sends only their
  SHA-256 with its result. The coordinator's evaluation item carries that digest, and the recorder
  writes a trajectory only when its bytes hash to the digest of an accepted evaluation: a stranger
  cannot add, replace or repeat one, and the coordinator's Python never touches the 23 KB. What does
  not arrive in time is counted missing, what arrives unclaimed is counted and dropped, both in the
  file's ``recording`` metadata.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh

from farm.auth import NO_SESSION, AuthError, Sessions, sealed_by
from farm.bus import MAX_MESSAGE_BYTES
from farm.wire import MAX_SAMPLES, WireError, encode_error, pack_message, unpack_message, walk_problem
from record.reader import Scan
from record.schemas import TOPICS, json_message
from record.trajectory import ALL_TRAJECTORY_FIELDS, DELTA_ORDER, QUANTA, TRAJECTORY_FIELDS, layout, unpack

log = logging.getLogger("farm.recorder")

JSON_TOPICS = tuple(t for t, (_, encoding) in TOPICS.items() if encoding == "json")
_TOPIC_CODE = {t: i for i, t in enumerate(JSON_TOPICS)}
_EVALUATION_CODE = _TOPIC_CODE["/evaluation"]
MAX_REPLY_BYTES = 4 << 20  # batches in one answer to the recorder's query
SEAL_ITEMS = 2000  # items in one batch at most
SEAL_BYTES = 1 << 20  # trajectory bytes in one batch at most (a batch must fit one Zenoh message)
MAX_TRAJECTORY_MESSAGE = 4 << 20  # a worker's put of trajectories (it puts the few of one work query)
HOLDER_SILENCE = 10.0  # s without a query after which the recorder holding the feed may be replaced


def digest(payload: bytes) -> bytes:
    return hashlib.sha256(payload).digest()


def _plain(value: object) -> object:
    """What msgpack cannot pack itself: a NumPy scalar in an item (an engine's integer, say) as the
    Python value it stands for. (A float32 would be widened, and written with more digits than orjson
    gives it: the record's values are all float64 or integers.)"""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"a record item holds a {type(value).__name__}, which the feed cannot carry")


# -- the coordinator's side -------------------------------------------------------------------------
@dataclass
class FeedStats:
    batches: int = 0
    items: int = 0
    acknowledged: int = 0  # batches the recorder has flushed to its file
    recorders_seen: set[str] = field(default_factory=set)  # recorders that held the feed
    recorders_alive: set[str] = field(default_factory=set)  # recorder tokens (a token alone proves nothing)
    refused_recorders: int = 0  # queries of a second recorder while one held the feed
    unauthenticated: int = 0  # record queries without a session, or that did not open
    unpackable: int = 0  # items dropped because a value in them cannot be packed (a bug, logged)


class FeedOut:
    """A :class:`~record.writer.RecordOut` that queues the record's messages for a recorder.

    Written from the coordinator's thread, read from Zenoh's (the recorder's queries): a lock guards
    the batches, and a query costs the coordinator's loop nothing."""

    def __init__(
        self,
        run_id: str,
        metadata: dict[str, dict[str, str]],
        suggested_path: str,
        compression: str,
        max_backlog: int,
    ) -> None:
        self.run_id = run_id
        self.max_backlog = max_backlog
        self.stats = FeedStats()
        # what a recorder needs before the first batch: sent to every recorder that starts afresh
        self.start: dict[str, Any] = {
            "metadata": metadata,
            "path": suggested_path,
            "compression": compression,
            "resume": None,
        }
        self._lock = threading.Lock()
        self._items: list[Any] = []  # the open batch
        self._batches: deque[tuple[int, bytes, int, int]] = deque()  # (seq, packed, items, evaluations)
        self._open_evaluations = 0  # /evaluation items in the open batch
        self._open_bytes = 0  # trajectory bytes in it
        self._next_seq = 0
        self._backlog = 0  # items in batches not acknowledged, plus the open batch
        self._acked = 0  # every batch below this is in a recorder's file
        self._ended = False
        self._declared: list[Any] = []
        self._sessions: Sessions | None = None
        self._holder: str | None = None  # the recorder the feed is served to
        self._holder_seen = 0.0  # when it last queried (time.monotonic)

    # RecordOut ------------------------------------------------------------------------------------
    def _add(self, item: list[Any], evaluations: int = 0, trajectory_bytes: int = 0) -> None:
        with self._lock:  # one lock taken an item: it is the coordinator's loop that waits for it
            self._items.append(item)
            self._backlog += 1
            self._open_evaluations += evaluations
            self._open_bytes += trajectory_bytes
            if len(self._items) >= SEAL_ITEMS or self._open_bytes >= SEAL_BYTES:
                self._seal()

    def json(self, topic: str, obj: dict[str, Any], t: float) -> None:
        code = _TOPIC_CODE[topic]
        # encoded here once; the recorder writes the bytes
        self._add(["j", code, json_message(obj), t], int(code == _EVALUATION_CODE))

    def message(self, topic: str, item: list[Any], t: float) -> None:
        # the recorder makes the message (record/messages.py): a list packs in C, a map's JSON did not
        code = _TOPIC_CODE[topic]
        self._add(["m", code, item, t], int(code == _EVALUATION_CODE))

    def trajectory(self, eval_id: int, payload: bytes, t: float, replay_fitness: float | None) -> None:
        # sent to the coordinator: passed on
        self._add(["tb", eval_id, payload, t, replay_fitness], 0, len(payload))

    def expect_trajectory(self, eval_id: int, digest: bytes, t: float, replay_fitness: float | None) -> None:
        self._add(["td", eval_id, digest, t, replay_fitness])

    def log(self, data: bytes, t: float) -> None:
        self._add(["l", data, t])

    def flush(self) -> None:
        with self._lock:
            self._items.append(["f"])
            self._backlog += 1
            self._seal()

    def checkpoint(self, body: bytes, t: float) -> int:
        with self._lock:
            self._items.append(["c", body, t])
            self._backlog += 1
            self._seal()
        return len(body)

    def resume_from(self, old: Scan | Path, messages: int) -> None:
        if not isinstance(old, Path):
            raise TypeError("a recorder on the bus reads the crashed record itself: give its path")
        with self._lock:
            self.start["resume"] = [str(old), messages]

    def close(self, summary: dict[str, str] | None) -> None:
        with self._lock:
            self._seal()  # first, so that the end can count what its packing dropped
            end = dict(summary or {})
            if self.stats.unpackable:
                end["record_items_dropped"] = str(self.stats.unpackable)
            self._items.append(["e", end])
            self._backlog += 1
            self._ended = True
            self._seal()

    def _seal(self) -> None:  # with the lock held
        if self._items:
            evaluations, dropped = self._open_evaluations, 0
            try:
                packed = msgpack.packb(self._items, use_bin_type=True, default=_plain)
            except (TypeError, ValueError, OverflowError):  # a bug's value: it, not the batch, is lost
                packed, dropped, dropped_evaluations = self._pack_each()
                evaluations -= dropped_evaluations
            self._batches.append((self._next_seq, packed, len(self._items), evaluations))
            self._open_evaluations = 0
            self._open_bytes = 0
            self.stats.batches += 1
            self.stats.items += len(self._items) - dropped
            self._next_seq += 1
            self._items = []

    def _pack_each(self) -> tuple[bytes, int, int]:  # with the lock held
        """The open batch packed item by item, without those that cannot be packed (logged, counted in
        the end's summary): its bytes, the items dropped, and how many of them were evaluations."""
        good: list[bytes] = []
        dropped_evaluations = 0
        for item in self._items:
            try:
                good.append(msgpack.packb(item, use_bin_type=True, default=_plain))
            except (TypeError, ValueError, OverflowError) as exc:
                self.stats.unpackable += 1
                dropped_evaluations += item[0] in ("m", "j") and item[1] == _EVALUATION_CODE
                log.error("a record item cannot be sent and is dropped (%s): %.200r", exc, item)
        packer = msgpack.Packer()
        packed = packer.pack_array_header(len(good)) + b"".join(good)
        return packed, len(self._items) - len(good), dropped_evaluations

    # the bus -------------------------------------------------------------------------------------
    def open(self, session: zenoh.Session, keys: Any, sessions: Sessions) -> None:
        """Serve the feed on the bus to recorders with a session among ``sessions`` (the coordinator's)."""
        self._sessions = sessions
        self._declared = [
            session.declare_queryable(keys.records(self.run_id), self._on_query, complete=True),
            session.liveliness().declare_subscriber(
                keys.recorders(self.run_id), self._on_recorder, history=True
            ),
        ]

    def undeclare(self) -> None:
        for d in reversed(self._declared):
            with contextlib.suppress(zenoh.ZError):
                d.undeclare()
        self._declared = []

    def _on_recorder(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.stats.recorders_alive.add(name)
                return
            self.stats.recorders_alive.discard(name)
            if name != self._holder:
                return
            self._holder = None  # the next recorder takes over from the first batch not flushed
            waiting = self._backlog
            done = self._ended and self._acked >= self._next_seq
        if done:
            log.info("recorder %s left with the whole record", name)
        else:
            log.warning("recorder %s left; %d record items wait for the next one", name, waiting)

    def _on_query(self, q: zenoh.Query) -> None:
        """A recorder's sealed query: answered, sealed, if it opens with a recorder's session and no
        other recorder holds the feed; a refusal, sealed, if one does; "hello first" without a session."""
        payload = q.payload.to_bytes() if q.payload is not None else b""
        member = str(q.key_expr).rsplit("/", 1)[-1]
        try:
            with q:
                try:
                    if self._sessions is None or sealed_by(payload, 1 << 16) != member:
                        raise AuthError("not sealed under the id of its key")
                    session, seq, body, _ = self._sessions.open(member, "record", payload, 1 << 16)
                    if session.role != "recorder":
                        raise AuthError(f"{member} is a {session.role}, not a recorder")
                except AuthError as exc:
                    with self._lock:
                        self.stats.unauthenticated += 1
                    log.debug("refused a record query under %s: %s", member, exc)
                    q.reply_err(encode_error(NO_SESSION))
                    return
                try:
                    reply = session.seal("record-reply", self.answer(body, member), seq)
                except WireError as exc:
                    reply = session.seal("record-error", encode_error(str(exc)), seq)
                q.reply(q.key_expr, reply)
        except zenoh.ZError as exc:
            log.debug("record reply failed: %s", exc)

    def _hold(self, recorder: str) -> None:
        """``recorder`` holds the feed, unless another does (WireError); with the lock held."""
        now = time.monotonic()
        holder = self._holder
        if holder is not None and holder != recorder and now - self._holder_seen < HOLDER_SILENCE:
            self.stats.refused_recorders += 1
            if self.stats.refused_recorders in (1, 10, 100) or self.stats.refused_recorders % 1000 == 0:
                log.warning(
                    "refused recorder %s: recorder %s holds the record of run %s (%d refused so far)",
                    recorder, holder, self.run_id, self.stats.refused_recorders,
                )  # fmt: skip
            raise WireError(f"run {self.run_id} is recorded by {holder}; one recorder at a time")
        if holder != recorder:
            log.info(
                "recorder %s holds the record of run %s (from batch %d)", recorder, self.run_id, self._acked
            )
        self._holder = recorder
        self._holder_seen = now
        self.stats.recorders_seen.add(recorder)

    def answer(self, request: bytes, recorder: str) -> bytes:
        """The reply to ``recorder``'s ``{"next": seq | None, "ack": seq}``: the batches from ``next``
        (from the first one not acknowledged for a recorder that starts afresh, with the start);
        WireError if another recorder holds the feed or the query is not one."""
        obj = unpack_message(request, "record query")
        nxt, ack = obj.get("next"), obj.get("ack")
        if nxt is not None and (isinstance(nxt, bool) or not isinstance(nxt, int) or nxt < 0):
            raise WireError(f"record query: next = {nxt!r} is not a batch number")
        if isinstance(ack, bool) or not isinstance(ack, int) or ack < 0:
            raise WireError(f"record query: ack = {ack!r} is not a batch number")
        with self._lock:
            self._hold(recorder)
            if ack > self._next_seq:
                raise WireError(f"record query: ack = {ack} is beyond the last batch ({self._next_seq})")
            while self._batches and self._batches[0][0] < ack:
                _, _, n, _ = self._batches.popleft()
                self._backlog -= n
            self._acked = max(self._acked, ack)
            self.stats.acknowledged = self._acked
            if not self._items or self._ended:
                pass
            else:
                self._seal()  # a query is the moment to send what has gathered
            first = self._acked if nxt is None else nxt
            out: list[list[Any]] = []
            size = 0
            for seq, packed, _, _ in self._batches:
                if seq < first:
                    continue
                if out and size + len(packed) > MAX_REPLY_BYTES:
                    break
                out.append([seq, packed])
                size += len(packed)
            reply: dict[str, Any] = {"run": self.run_id, "batches": out, "first": first}
            if nxt is None:
                reply["start"] = self.start
            reply["ended"] = self._ended
            reply["last"] = self._next_seq
        return pack_message(reply)

    # views ---------------------------------------------------------------------------------------
    def backlog(self) -> int:
        with self._lock:
            return self._backlog

    def has_recorder(self) -> bool:
        """A recorder has come for the record (it takes the batches from the first one on)."""
        with self._lock:
            return bool(self.stats.recorders_seen)

    def may_dispatch(self) -> bool:
        """New work may go out: a recorder has come, and the record waiting for it is not too long."""
        with self._lock:
            return bool(self.stats.recorders_seen) and self._backlog <= self.max_backlog

    def missing_evaluations(self) -> int:
        """Evaluations in no recorder's file yet: in batches not acknowledged, or not yet sealed."""
        with self._lock:
            return self._open_evaluations + sum(b[3] for b in self._batches if b[0] >= self._acked)

    def drained(self) -> bool:
        with self._lock:
            return self._ended and self._acked >= self._next_seq

    def wait_drained(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.drained():
                return True
            time.sleep(0.05)
        return self.drained()


# -- the recorder's side ----------------------------------------------------------------------------
@dataclass
class TrajectoryStats:
    expected: int = 0
    written: int = 0
    missing: int = 0  # claimed by an evaluation, never arrived in time
    unclaimed: int = 0  # arrived, no accepted evaluation has its digest (a stranger's, a duplicate's)
    dropped: int = 0  # arrived while the recorder held too many waiting ones
    bad: int = 0  # trajectory messages that could not be read


class TrajectoryMatcher:
    """Trajectories by digest, waiting for the evaluation that claims them (or the other way round)."""

    def __init__(
        self,
        write: Callable[[int, bytes, float, float | None], None],
        wait: float = 30.0,
        max_bytes: int = 256 << 20,
        clock: Callable[[], float] = time.monotonic,
        walk: bool | None = None,
    ) -> None:
        self.write = write
        self.walk = walk  # the run's layout once known: a walk's columns exactly when it is a walk
        self.wait = wait
        self.max_bytes = max_bytes
        self.clock = clock
        self.stats = TrajectoryStats()
        self._claimed: OrderedDict[bytes, tuple[int, float, float | None, float]] = OrderedDict()
        self._arrived: OrderedDict[bytes, tuple[bytes, float]] = OrderedDict()
        self._bytes = 0

    def expect(self, eval_id: int, dig: bytes, t: float, replay: float | None) -> None:
        self.stats.expected += 1
        got = self._arrived.pop(dig, None)
        if got is not None:
            self._bytes -= len(got[0])
            self._write(eval_id, got[0], t, replay)
        else:
            self._claimed[dig] = (eval_id, t, replay, self.clock())

    def arrive(self, payload: bytes) -> None:
        dig = digest(payload)
        claim = self._claimed.pop(dig, None)
        if claim is not None:
            self._write(claim[0], payload, claim[1], claim[2])
            return
        if dig in self._arrived:
            self.stats.unclaimed += 1  # the same bytes twice: one is kept
            return
        while self._arrived and self._bytes + len(payload) > self.max_bytes:
            _, (old, _) = self._arrived.popitem(last=False)
            self._bytes -= len(old)
            self.stats.dropped += 1
        self._arrived[dig] = (payload, self.clock())
        self._bytes += len(payload)

    def _write(self, eval_id: int, payload: bytes, t: float, replay: float | None) -> None:
        try:  # its digest matched, but the worker that made it may be buggy or lying
            check_trajectory(payload, eval_id, self.walk)
        except ValueError as exc:
            self.stats.bad += 1
            log.warning("dropped the trajectory of evaluation %d: %s", eval_id, exc)
            return
        self.write(eval_id, payload, t, replay)
        self.stats.written += 1

    def expire(self, everything: bool = False) -> None:
        """Give up on claims and arrivals older than ``wait`` (all of them at the end)."""
        limit = self.clock() - (0.0 if everything else self.wait)
        while self._claimed:
            dig, claim = next(iter(self._claimed.items()))
            if claim[3] > limit and not everything:
                break
            del self._claimed[dig]
            self.stats.missing += 1
        while self._arrived:
            dig, (payload, at) = next(iter(self._arrived.items()))
            if at > limit and not everything:
                break
            del self._arrived[dig]
            self._bytes -= len(payload)
            self.stats.unclaimed += 1

    @property
    def waiting(self) -> int:
        return len(self._claimed)


_LEG_QUANTA = tuple(QUANTA[c] for c in TRAJECTORY_FIELDS)


def check_trajectory(payload: bytes, eval_id: int, walk: bool | None = None) -> None:
    """ValueError unless ``payload`` is a legfarm.PackedTrajectory of ``eval_id``: 1 to MAX_SAMPLES
    samples of the leg's columns at their quanta, or of a walk's (unit body quaternions, contacts 0 or
    1), finite; with ``walk`` known, a walk's columns exactly when the run is a walk (what the viewer
    and the 3D replay read). A leg's is checked without decoding its values: at the leg's own quanta,
    any integers a varint holds decode to finite values."""
    try:
        lay = layout(payload)
    except (IndexError, ValueError, TypeError) as exc:
        raise ValueError(f"not a trajectory message ({exc})") from None
    if lay.eval_id != eval_id:
        raise ValueError(f"it is of evaluation {lay.eval_id}")
    has_walk = set(lay.columns) == set(ALL_TRAJECTORY_FIELDS) and len(lay.columns) == len(
        ALL_TRAJECTORY_FIELDS
    )
    if not has_walk and lay.columns != TRAJECTORY_FIELDS:
        raise ValueError("its columns are neither a leg's nor a walk's")
    if not 1 <= lay.samples <= MAX_SAMPLES:
        raise ValueError("its columns are empty or too long")
    if walk is not None and has_walk != walk:
        raise ValueError(
            "it is a walk's trajectory; this run is a leg's"
            if has_walk
            else "it is a leg's trajectory; this run is a walk"
        )
    if not has_walk:
        if lay.quanta != _LEG_QUANTA or lay.delta_order > DELTA_ORDER:
            raise ValueError("its quanta or differences are not a leg's")
        return
    _, cols = unpack(payload)
    if not all(np.isfinite(c).all() for c in cols.values()):
        raise ValueError("it holds a value that is not finite")
    problem = walk_problem(
        np.stack([cols[f"body_q{c}"] for c in "xyzw"], axis=1),
        np.stack([cols[f"contact{i}"] for i in range(6)], axis=1),
    )
    if problem:
        raise ValueError(problem)


def encode_trajectories(run: str, worker: str, payloads: list[bytes]) -> bytes:
    return pack_message({"run": run, "worker": worker, "items": payloads})


def decode_trajectories(data: bytes, max_items: int = 1024) -> tuple[str, list[bytes]]:
    what = "trajectory message"
    obj = unpack_message(data, what, MAX_TRAJECTORY_MESSAGE)
    run, items = obj.get("run"), obj.get("items")
    if not isinstance(run, str):
        raise WireError(f"{what}: 'run' must be a string")
    if not isinstance(items, list) or len(items) > max_items or not all(isinstance(i, bytes) for i in items):
        raise WireError(f"{what}: 'items' must be a list of at most {max_items} byte strings")
    return run, items


def encode_record_query(nxt: int | None, ack: int) -> bytes:
    return pack_message({"next": nxt, "ack": ack})


def decode_record_reply(data: bytes) -> dict[str, Any]:
    what = "record reply"
    obj = unpack_message(data, what, MAX_MESSAGE_BYTES)
    batches = obj.get("batches")
    if not isinstance(batches, list) or not all(
        isinstance(b, list) and len(b) == 2 and isinstance(b[0], int) and isinstance(b[1], bytes)
        for b in batches
    ):
        raise WireError(f"{what}: 'batches' must be a list of [number, bytes]")
    for key in ("first", "last"):
        if isinstance(obj.get(key), bool) or not isinstance(obj.get(key), int):
            raise WireError(f"{what}: '{key}' must be a batch number")
    return obj
