"""Messages of the farm protocol (docs/protocol.md): msgpack, versioned, validated on decode.

Every decoder raises :class:`WireError` with a message that names what is wrong; nothing that arrives
from the bus reaches the engine or the simulator without passing through here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import msgpack

from farm.codec import genome_from_dict, genome_to_dict
from farm.genome import GeneBounds, Genome, GenomeError

PROTOCOL_VERSION = 1
MAX_BATCH = 1024  # tasks or results in one message


class WireError(ValueError):
    """A message that cannot be used; the text says why."""


@dataclass(frozen=True)
class WireTask:
    eval_id: int
    attempt: int
    channel_width: float
    complete: bool
    seed: int
    genome: Genome


@dataclass(frozen=True)
class WireResult:
    eval_id: int
    attempt: int
    fitness: float
    terminated: bool
    steps: int
    wall_time: float
    error: str | None = None  # the worker refused the task (e.g. its genome failed validation)


@dataclass(frozen=True)
class WorkRequest:
    run: str
    worker: str
    want: int  # how many tasks the worker can take now
    buffered: int  # tasks it still holds; 0 means it is idle and may be kept waiting (long poll)
    results: tuple[WireResult, ...]


@dataclass(frozen=True)
class WorkReply:
    run: str
    task_hash: str
    tasks: tuple[WireTask, ...]
    done: bool  # the run is over: drop anything buffered


def _pack(obj: dict[str, Any]) -> bytes:
    obj["v"] = PROTOCOL_VERSION
    return msgpack.packb(obj, use_bin_type=True)


def _unpack(data: bytes, what: str) -> dict[str, Any]:
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as exc:
        raise WireError(f"{what}: not valid msgpack ({exc})") from None
    if not isinstance(obj, dict):
        raise WireError(f"{what}: expected a map, got {type(obj).__name__}")
    if obj.get("v") != PROTOCOL_VERSION:
        raise WireError(f"{what}: protocol version {obj.get('v')!r}, this build speaks {PROTOCOL_VERSION}")
    return obj


def _field(obj: dict[str, Any], key: str, kind: type | tuple[type, ...], what: str) -> Any:
    value = obj.get(key)
    if isinstance(value, bool) and kind is int:
        raise WireError(f"{what}: '{key}' must be an integer, got a boolean")
    if not isinstance(value, kind):
        raise WireError(f"{what}: '{key}' has type {type(value).__name__}")
    return value


def _int(value: Any, name: str, what: str, lo: int = 0, hi: int = 2**63 - 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise WireError(f"{what}: {name} = {value!r} is not an integer in [{lo}, {hi}]")
    return value


def _real(value: Any, name: str, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or math.isnan(value):
        raise WireError(f"{what}: {name} = {value!r} is not a number")
    return float(value)


def _batch(obj: dict[str, Any], key: str, what: str) -> list[Any]:
    items = _field(obj, key, list, what)
    if len(items) > MAX_BATCH:
        raise WireError(f"{what}: {len(items)} {key}, more than {MAX_BATCH}")
    return items


# -- results and work requests (worker -> coordinator) ----------------------------------------------
def result_to_list(r: WireResult) -> list[Any]:
    return [r.eval_id, r.attempt, r.fitness, r.terminated, r.steps, r.wall_time, r.error]


def result_from_list(item: Any, what: str = "result") -> WireResult:
    if not isinstance(item, list) or len(item) != 7:
        raise WireError(f"{what}: expected a list of 7 fields")
    eval_id, attempt, fitness, terminated, steps, wall, error = item
    if not isinstance(terminated, bool):
        raise WireError(f"{what}: terminated = {terminated!r} is not a boolean")
    if error is not None and not isinstance(error, str):
        raise WireError(f"{what}: error = {error!r} is not a string")
    return WireResult(
        _int(eval_id, "eval id", what),
        _int(attempt, "attempt", what, 0, 1_000_000),
        _real(fitness, "fitness", what),
        terminated,
        _int(steps, "steps", what),
        _real(wall, "wall time", what),
        error[:500] if error else None,
    )


def encode_work_request(req: WorkRequest) -> bytes:
    return _pack(
        {
            "run": req.run,
            "worker": req.worker,
            "want": req.want,
            "buffered": req.buffered,
            "results": [result_to_list(r) for r in req.results],
        }
    )


def decode_work_request(data: bytes) -> WorkRequest:
    what = "work request"
    obj = _unpack(data, what)
    results = tuple(
        result_from_list(r, f"{what} result {i}") for i, r in enumerate(_batch(obj, "results", what))
    )
    return WorkRequest(
        run=_field(obj, "run", str, what),
        worker=_field(obj, "worker", str, what)[:200],
        want=_int(obj.get("want"), "want", what, 0, MAX_BATCH),
        buffered=_int(obj.get("buffered"), "buffered", what, 0, MAX_BATCH),
        results=results,
    )


# -- tasks and work replies (coordinator -> worker) -------------------------------------------------
def encode_work_reply(reply: WorkReply) -> bytes:
    return _pack(
        {
            "run": reply.run,
            "task": reply.task_hash,
            "done": reply.done,
            "tasks": [
                [t.eval_id, t.attempt, t.channel_width, t.complete, t.seed, genome_to_dict(t.genome)]
                for t in reply.tasks
            ],
        }
    )


def decode_work_reply(
    data: bytes, bounds: GeneBounds | None = None
) -> tuple[WorkReply, list[tuple[int, int, str]]]:
    """The reply, and the tasks that were refused as ``(eval_id, attempt, reason)``: a task whose genome
    fails validation is dropped on its own, the others in the batch still run."""
    what = "work reply"
    obj = _unpack(data, what)
    run = _field(obj, "run", str, what)
    task_hash = _field(obj, "task", str, what)
    done = _field(obj, "done", bool, what)
    tasks: list[WireTask] = []
    refused: list[tuple[int, int, str]] = []
    for i, item in enumerate(_batch(obj, "tasks", what)):
        where = f"{what} task {i}"
        if not isinstance(item, list) or len(item) != 6:
            raise WireError(f"{where}: expected a list of 6 fields")
        eval_id = _int(item[0], "eval id", where)
        attempt = _int(item[1], "attempt", where, 0, 1_000_000)
        width = _real(item[2], "channel width", where)
        if not width > 0:
            raise WireError(f"{where}: channel width = {width!r} must be positive")
        if not isinstance(item[3], bool):
            raise WireError(f"{where}: complete = {item[3]!r} is not a boolean")
        seed = _int(item[4], "seed", where)
        try:
            genome = genome_from_dict(item[5], bounds)
        except GenomeError as exc:
            refused.append((eval_id, attempt, f"genome: {exc}"))
            continue
        tasks.append(WireTask(eval_id, attempt, width, item[3], seed, genome))
    return WorkReply(run, task_hash, tuple(tasks), done), refused


# -- the task description, fetched once per run by content hash ------------------------------------
def encode_task_reply(run: str, task_hash: str, task: dict[str, Any]) -> bytes:
    return _pack({"run": run, "hash": task_hash, "task": task})


def decode_task_reply(data: bytes) -> tuple[str, str, dict[str, Any]]:
    what = "task reply"
    obj = _unpack(data, what)
    return _field(obj, "run", str, what), _field(obj, "hash", str, what), _field(obj, "task", dict, what)


def encode_error(message: str) -> bytes:
    return _pack({"error": message})


def decode_error(data: bytes) -> str | None:
    """The farm's error text, or None if the error did not come from a farm peer (Zenoh's own
    errors, such as a query timeout, are plain text)."""
    try:
        obj = _unpack(data, "error reply")
    except WireError:
        return None
    return str(obj.get("error"))
