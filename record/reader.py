"""Reading a run's MCAP file: tolerant of files a killed coordinator left, loaders for notebooks.

>>> run = load_run("runs/demo.mcap")            # doctest: +SKIP
>>> run.evaluations["fitness"].min(), len(run)  # numpy arrays, one entry per evaluation
"""

from __future__ import annotations

import json
import struct
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import orjson
from mcap.exceptions import McapError
from mcap.reader import breakup_chunk, make_reader
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from zstandard import ZstdError

from record.schemas import CACHE_WORKER, decode_trajectory
from record.trajectory import FloatColumns, leading_eval_id


@dataclass
class Scan:
    """Everything readable in a file, in file order, with CRCs checked."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    # (messages before it, attachment): checkpoints are attachments (coordinator/checkpoint.py)
    attachments: list[tuple[int, Attachment]] = field(default_factory=list)
    complete: bool = False  # the file ended with its footer
    problem: str | None = None  # why reading stopped early


def scan(path: str | Path) -> Scan:
    """Read records in order until the end or the first damaged one; chunks are decoded whole or not
    at all (a half-written chunk of a killed writer is dropped)."""
    out = Scan()
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, emit_chunks=True, validate_crcs=True).records:
                records = breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk) else [record]
                for r in records:
                    if isinstance(r, Schema):
                        out.schemas[r.id] = r
                    elif isinstance(r, Channel):
                        out.channels[r.id] = r
                    elif isinstance(r, Message):
                        out.messages.append(r)
                    elif isinstance(r, Metadata):
                        out.metadata.append(r)
                    elif isinstance(r, Attachment):
                        out.attachments.append((len(out.messages), r))
                    elif isinstance(r, Footer | DataEnd):
                        out.complete = out.complete or isinstance(r, Footer)
        except (
            McapError,
            EOFError,
            ValueError,
            OSError,
            KeyError,
            ZstdError,
            RuntimeError,
            struct.error,
        ) as exc:
            # ZstdError, RuntimeError (lz4): a chunk whose bytes were not all there, read while its
            # writer was still writing it or cut by a crash in the middle of its data; struct.error:
            # a record's fixed-size field cut short (mcap reads an index's offsets with struct)
            out.problem = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return out


@dataclass
class RecoverReport:
    messages: int
    metadata: int
    was_complete: bool
    problem: str | None


def recover(broken: str | Path, fixed: str | Path) -> RecoverReport:
    """Write a complete, indexed copy of everything readable in ``broken``."""
    s = scan(broken)
    with open(fixed, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="legfarm", library="legfarm recover")
        schema_ids = {sid: w.register_schema(sc.name, sc.encoding, sc.data) for sid, sc in s.schemas.items()}
        channel_ids = {
            cid: w.register_channel(
                ch.topic, ch.message_encoding, schema_ids.get(ch.schema_id, 0), ch.metadata
            )
            for cid, ch in s.channels.items()
        }
        kept = 0
        for m in s.messages:
            if m.channel_id in channel_ids:
                w.add_message(channel_ids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
                kept += 1
        for md in s.metadata:
            w.add_metadata(md.name, md.metadata)
        w.finish()
    return RecoverReport(kept, len(s.metadata), s.complete, s.problem)


def iter_messages(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log_time, data) of every message (in file order), from a complete or a broken file."""
    wanted = set(topics) if topics is not None else None
    s = scan(path)
    for m in s.messages:
        ch = s.channels.get(m.channel_id)
        if ch is not None and (wanted is None or ch.topic in wanted):
            yield ch.topic, m.log_time, m.data


def full_run(record: dict[str, Any]) -> bool:
    """Whether an /evaluation record's run was asked to go to the end, past channel and bound (a
    best confirmed, a refresh): ``full_run``, called ``complete`` in records of formats 1 to 4."""
    return bool(record["full_run"] if "full_run" in record else record["complete"])


def metadata(path: str | Path) -> dict[str, dict[str, str]]:
    try:
        with open(path, "rb") as f:
            return {m.name: dict(m.metadata) for m in make_reader(f, validate_crcs=True).iter_metadata()}
    except McapError:
        return {m.name: dict(m.metadata) for m in scan(path).metadata}


# name -> (dtype, value in files of format 1, which lack the field)
EVAL_FIELDS: dict[str, tuple[Any, Any]] = {
    "eval_id": (np.int64, None),
    "individual": (np.int64, None),
    "attempt": (np.int64, None),
    "fitness": (np.float64, None),
    "error": (np.float64, np.nan),
    "full_run": (bool, None),
    "terminated": (bool, None),
    "cached": (bool, False),
    "steps": (np.int64, None),
    "channel_width": (np.float64, None),
    "bound": (np.float64, np.inf),
    "wall_time": (np.float64, None),
    "dispatched_at": (np.float64, None),
    "received_at": (np.float64, None),
    "genes": (np.int64, None),
}


@dataclass
class RunLog:
    """A run as arrays. ``evaluations[name]`` has one entry per evaluation, in arrival order
    (``full_run``: asked to run to the end past channel and bound; ``complete`` is its old name)."""

    path: Path
    metadata: dict[str, dict[str, str]]
    evaluations: dict[str, npt.NDArray[Any]]
    workers: list[str]
    genomes: list[dict[str, Any]]
    tournaments: int
    population: list[dict[str, Any]]
    bests: list[dict[str, Any]]
    events: Counter[str]
    trajectories: dict[int, dict[str, npt.NDArray[np.float32]]]
    trajectory_count: int
    complete_file: bool
    problem: str | None
    first_time: float
    last_time: float

    def __len__(self) -> int:
        return len(self.evaluations["eval_id"])

    def task(self) -> dict[str, Any] | None:
        text = self.metadata.get("config", {}).get("task")
        return json.loads(text) if text else None

    @property
    def best(self) -> dict[str, Any] | None:
        return min(self.bests, key=lambda b: b["fitness"]) if self.bests else None


def message_json(data: bytes) -> Any:
    """A JSON message of the record, read by orjson (a report loads thousands of /evaluation messages
    of 9 KB, their error records: json.loads was half of `farm report`'s time); json reads what orjson
    refuses, the Infinity and NaN that records written by json.dumps hold."""
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)


def _take_trajectory(data: bytes, schema: str, wanted: set[int] | None, out: dict[int, FloatColumns]) -> None:
    """Into ``out``, the /trajectory message ``data`` if its evaluation is ``wanted`` (None: all).
    Only the wanted are decoded, where the id can be read first (it is, in our writers')."""
    if wanted is not None and ((peek := leading_eval_id(data)) is not None and peek not in wanted):
        return
    eval_id, cols = decode_trajectory(data, schema)
    if wanted is None or eval_id in wanted:
        out[eval_id] = cols


def _schema_names(s: Scan) -> dict[int, str]:
    """Each channel's schema name."""
    return {cid: s.schemas[ch.schema_id].name for cid, ch in s.channels.items() if ch.schema_id in s.schemas}


def load_trajectories(path: str | Path, eval_ids: Iterable[int]) -> dict[int, FloatColumns]:
    """The trajectories of ``eval_ids`` (float32 columns by eval id), without the rest of the run:
    a report of a loaded run wants its best's alone."""
    s = scan(path)
    wanted = set(eval_ids)
    out: dict[int, FloatColumns] = {}
    if wanted:
        schema_of = _schema_names(s)
        for m in s.messages:
            ch = s.channels.get(m.channel_id)
            if ch is not None and ch.topic == "/trajectory":
                _take_trajectory(m.data, schema_of.get(m.channel_id, ""), wanted, out)
    return out


def load_run(path: str | Path, trajectories: bool | Iterable[int] = False) -> RunLog:
    """Load a run: evaluation records as numpy arrays; ``trajectories`` True loads every trajectory,
    an iterable of eval ids loads those (a dict of float32 columns per evaluation)."""
    path = Path(path)
    s = scan(path)
    topic_of = {cid: ch.topic for cid, ch in s.channels.items()}
    schema_of = _schema_names(s)
    wanted = None if trajectories is True else (set(trajectories) if trajectories else set())
    rows: list[dict[str, Any]] = []
    population: list[dict[str, Any]] = []
    bests: list[dict[str, Any]] = []
    events: Counter[str] = Counter()
    retracted: set[int] = set()  # results a verification proved false: not bests any more
    trajs: dict[int, dict[str, npt.NDArray[np.float32]]] = {}
    tournaments = traj_count = 0
    times = [m.log_time for m in s.messages]
    for m in s.messages:
        topic = topic_of.get(m.channel_id)
        if topic == "/evaluation":
            rows.append(message_json(m.data))
        elif topic == "/trajectory":
            traj_count += 1
            if wanted is None or wanted:
                _take_trajectory(m.data, schema_of.get(m.channel_id, ""), wanted, trajs)
        elif topic == "/tournament":
            tournaments += 1
        elif topic == "/population":
            population.append(message_json(m.data))
        elif topic == "/best":
            bests.append(message_json(m.data))
        elif topic == "/farm/event":
            event = message_json(m.data)
            events[event["kind"]] += 1
            if event["kind"] == "retracted" and isinstance(event.get("eval_id"), int):
                retracted.add(event["eval_id"])
    for r in rows:  # formats 1 to 4 called a run asked to go to the end "complete"
        if "full_run" not in r:
            r["full_run"] = r["complete"]
    evaluations = {
        name: np.array([r[name] if missing is None else r.get(name, missing) for r in rows], dtype=dtype)
        for name, (dtype, missing) in EVAL_FIELDS.items()
    }
    evaluations["complete"] = evaluations["full_run"]  # the old name, for notebooks written before format 5
    evaluations["cut"] = np.array(
        [r.get("cut", "channel" if r["terminated"] else "complete") for r in rows], dtype=object
    )
    meta = {md.name: dict(md.metadata) for md in s.metadata}
    return RunLog(
        path=path,
        metadata=meta,
        evaluations=evaluations,
        workers=[r["worker"] for r in rows],
        genomes=[r["genome"] for r in rows],
        tournaments=tournaments,
        population=population,
        bests=[b for b in bests if b["eval_id"] not in retracted and b.get("source") not in retracted],
        events=events,
        trajectories=trajs,
        trajectory_count=traj_count,
        complete_file=s.complete,
        problem=s.problem,
        first_time=min(times) / 1e9 if times else 0.0,
        last_time=max(times) / 1e9 if times else 0.0,
    )


def _physics(run: RunLog) -> str | None:
    """The engine the run's fitnesses come from, as its task says (a task without one is PyBullet's);
    None where the metadata is damaged."""
    try:
        task = run.task()
    except ValueError:
        return None
    sim = task.get("sim") if isinstance(task, dict) else None
    return str(sim.get("engine", "pybullet")) if isinstance(sim, dict) else None


def summary(run: RunLog) -> dict[str, Any]:
    """What ``farm inspect`` prints."""
    ev = run.evaluations
    estimates = ~ev["full_run"]
    simulated = ~ev["cached"]
    best = run.best
    meta_run = run.metadata.get("run", {})
    return {
        "file": str(run.path),
        "complete_file": run.complete_file,
        "problem": run.problem,
        "run_id": meta_run.get("run_id"),
        "name": meta_run.get("name"),
        "seed": meta_run.get("seed"),
        "genome_kind": meta_run.get("genome"),
        "physics": _physics(run),
        "config_source": meta_run.get("source"),
        "evaluations": int(simulated.sum()),
        "cache_hits": int(ev["cached"].sum()),
        "trajectories": run.trajectory_count,
        "tournaments": run.tournaments,
        "complete_reevaluations": int((ev["full_run"] & simulated).sum()),
        "best_fitness": best["fitness"] if best else None,
        "best_eval_id": best["eval_id"] if best else None,
        "best_genome": best["genome"] if best else None,
        # of the results of ordinary (not complete) requests, those the channel cut, as /population has it
        "terminated_fraction": float((run.evaluations["cut"][estimates] == "channel").mean())
        if estimates.any()
        else 0.0,
        "cut_by_channel": int(np.sum(run.evaluations["cut"] == "channel")),
        "cut_by_bound": int(np.sum(run.evaluations["cut"] == "bound")),
        "steps_per_evaluation": float(ev["steps"][simulated].mean()) if simulated.any() else 0.0,
        "workers": len(set(run.workers) - {CACHE_WORKER}),
        "evaluations_per_worker": dict(Counter(w for w in run.workers if w != CACHE_WORKER)),
        "lost": run.events["lost"],
        "replaced": run.events["replaced"],
        "redispatched": run.events["redispatched"],
        "duplicates": run.events["duplicate"],
        # the summary counts them all; events hold at most the first thousand
        "forged": int(run.metadata.get("summary", {}).get("forged", run.events["forged"])),
        "impostors": int(run.metadata.get("summary", {}).get("impostors", 0)),
        # the replays of best individuals sit on the timeline after the run: time it by its evaluations
        "duration": float(ev["received_at"].max() - ev["dispatched_at"].min()) if len(run) else 0.0,
        "stalled": run.metadata.get("summary", {}).get("stalled"),
    }


def run_summary_of(infos: list[dict[str, Any]]) -> dict[str, Any]:
    """The run as a whole, from the summaries of its islands' files (docs/algorithm.md, "Islands")."""
    from farm.bus import island_base

    bases = {island_base(str(i["run_id"])) for i in infos if i.get("run_id")}
    bests = [(i["best_fitness"], i["run_id"]) for i in infos if i.get("best_fitness") is not None]
    best = min(bests) if bests else (None, None)
    return {
        "run": ", ".join(sorted(bases)),
        "files": len(infos),
        "evaluations": sum(i["evaluations"] for i in infos),
        "cache_hits": sum(i["cache_hits"] for i in infos),
        "tournaments": sum(i["tournaments"] for i in infos),
        "best_fitness": best[0],
        "best_in": best[1],
        "workers": len(set().union(*(set(i["evaluations_per_worker"]) for i in infos))),
        "duration": max((i["duration"] for i in infos), default=0.0),
    }
