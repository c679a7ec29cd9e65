"""Messages of the farm protocol (docs/protocol.md): msgpack, versioned, validated on decode.

Every decoder raises :class:`WireError` with a message that names what is wrong; nothing that arrives
from the bus reaches the engine or the simulator without passing through here.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
import numpy.typing as npt

from farm.codec import genome_from_dict, genome_to_dict
from farm.compiled import twin
from farm.frozen import direct_init
from farm.genome import GeneBounds, Genome, GenomeError
from farm.task import Task, Trajectory
from farm.termination import Cut, ErrorProfile, ExitPenalty, ProfileError, check_profile

PROTOCOL_VERSION = 8  # 3: dispatch tokens, worker keys (docs/protocol.md, "Threats"); 4: platform;
# 5: trajectories published to a recorder, their digest in the result; 6: sessions and sealed messages
# (farm/auth.py): no key travels, and member ids are in the keys; 7: the record feed's JSON messages
# as their bytes (record/feed.py); 8: /evaluation and /tournament as compact items the recorder makes
# its messages of (record/messages.py)
MAX_BATCH = 1024  # tasks or results in one message
MAX_REQUEST_RESULTS = 64  # results a worker sends in one work request (the rest go with the next)
# The most a message of each kind may be, checked before it is decoded: what the protocol itself
# needs, so that no peer can make a decoder hold more than a few times that (docs/protocol.md)
MAX_REQUEST_BYTES = 4 << 20  # 64 results, their profiles and (asked for) their float32 trajectories
MAX_REPLY_BYTES = 8 << 20  # tasks and their genomes (a coordinator sends fewer when they would not fit)
MAX_SMALL_BYTES = 64 << 10  # an error, a task description, migrants
MAX_BATCH_HINT = 64  # tasks a coordinator may ask a worker to take at a time
MAX_SAMPLES = 1_000_000  # samples in one trajectory
MAX_PLATFORM = 200  # characters of a worker's platform description
# a refusal that starts so says the worker lacks the task's physics engine (sim/engines.py): it is
# left out of checks for the rest of the run, since it will not ask for work again
ENGINE_REFUSAL = "this worker cannot run the task's engine: "
TOKEN_BYTES = 16  # a dispatch token, and a worker's key: unguessable, from secrets.token_bytes
DIGEST_BYTES = 32  # SHA-256 of a trajectory published to the recorder (record/feed.py)


class WireError(ValueError):
    """A message that cannot be used; the text says why."""


@direct_init
@dataclass(frozen=True)
class WireTask:
    eval_id: int
    attempt: int
    channel_width: float
    complete: bool
    seed: int
    genome: Genome
    bound: float = math.inf  # stop once the error sum passes this (farm/termination.py)
    token: bytes = b""  # the result must echo it: only the peer this task was given to can answer it


@dataclass(frozen=True, eq=False)
class WireTrajectory:
    """A recorded trajectory as float32 columns: time (n,), TCP (n, 3), joint angles and torques
    (n, n_joints). float32 halves the bytes; the fitness itself is computed in float64."""

    t: npt.NDArray[np.float32]
    tcp: npt.NDArray[np.float32]
    joint_angles: npt.NDArray[np.float32]
    torques: npt.NDArray[np.float32]
    body_orientation: npt.NDArray[np.float32] | None = None  # (n, 4), walks only
    contacts: npt.NDArray[np.float32] | None = None  # (n, 6), walks only

    @classmethod
    def of(cls, tr: Trajectory) -> WireTrajectory:
        f4 = np.float32
        return cls(
            tr.t.astype(f4),
            tr.tcp.astype(f4),
            tr.joint_angles.astype(f4),
            tr.torques.astype(f4),
            tr.body_orientation.astype(f4) if tr.body_orientation is not None else None,
            tr.contacts.astype(f4) if tr.contacts is not None else None,
        )

    def columns(self) -> tuple[npt.NDArray[np.float32], ...]:
        extra = tuple(c for c in (self.body_orientation, self.contacts) if c is not None)
        return (self.t, self.tcp, self.joint_angles, self.torques, *extra)

    def __len__(self) -> int:
        return int(self.t.shape[0])


@direct_init
@dataclass(frozen=True)
class WireResult:
    """A worker's answer to one task: the run's error profile, or why it refused the task."""

    eval_id: int
    attempt: int
    profile: ErrorProfile | None  # None when refused
    wall_time: float
    error: str | None = None  # the worker refused the task (its genome failed validation, say)
    trajectory: WireTrajectory | None = None
    token: bytes = b""  # the token of the task this answers
    platform: str = ""  # the answering worker's platform (from its request; not sent per result)
    trajectory_digest: bytes = b""  # SHA-256 of the trajectory it published to the recorder instead

    def fitness(self, penalty: ExitPenalty) -> float:
        """What the run itself scored: under its own channel (inf for a refused task)."""
        return self.profile.score(self.profile.width, penalty) if self.profile is not None else math.inf


@direct_init
@dataclass(frozen=True)
class WorkRequest:
    run: str
    worker: str
    want: int  # how many tasks the worker can take now
    buffered: int  # tasks it still holds; 0 means it is idle and may be kept waiting (long poll)
    results: tuple[WireResult, ...]
    platform: str = ""  # OS, CPU, Python and library versions: what a deterministic result depends on


RefusedTask = tuple[int, int, str, bytes]  # a task whose genome failed: (eval_id, attempt, reason, token)


@direct_init
@dataclass(frozen=True)
class WorkReply:
    run: str
    task_hash: str
    tasks: tuple[WireTask, ...]
    done: bool  # the run is over: drop anything buffered
    trajectories: bool = False  # send each evaluation's trajectory back with its result
    held: bool = False  # the coordinator kept the query waiting (long poll): not a round trip
    publish: bool = False  # put trajectories on the bus for the recorder; the result has their digest
    batch: int = 1  # tasks to ask for at a time: a busy coordinator wants fewer, larger requests
    # nothing more to give until the results out are in (a CMA-ES generation's end): ask again once
    # the buffer is simulated, with all its results, not after each task (docs/protocol.md)
    gather: bool = False


def pack_message(obj: dict[str, Any]) -> bytes:
    """A message of the farm protocol: msgpack, with the version every decoder checks."""
    obj["v"] = PROTOCOL_VERSION
    return msgpack.packb(obj, use_bin_type=True)


MAX_OBJECTS = 64 * MAX_BATCH  # arrays, maps and their elements in one message (a real one has a few thousand)


# Each object is at least one byte, and the budget counts it at most twice (as an element of its
# container and as a container itself), so a message of this many bytes or fewer cannot exceed it.
UNCOUNTED_BYTES = MAX_OBJECTS // 2


class _TooManyObjects(Exception):
    pass


def _object_budget(limit: int) -> tuple[Callable[[list[Any]], list[Any]], Callable[[dict[Any, Any]], Any]]:
    """msgpack hooks that count every array and map as it is made, with its elements, and stop the
    decoding past ``limit``: bytes alone do not bound a decoder (an array of N empty arrays is N bytes
    and N lists, about 70 times its size in memory, and 1.3 s for 5 MB), this does."""
    left = [limit]

    def on_list(items: list[Any]) -> list[Any]:
        left[0] -= 1 + len(items)
        if left[0] < 0:
            raise _TooManyObjects
        return items

    def on_map(pairs: dict[Any, Any]) -> Any:
        left[0] -= 1 + len(pairs)
        if left[0] < 0:
            raise _TooManyObjects
        return pairs

    return on_list, on_map


def unpack_message(data: bytes, what: str, max_bytes: int = MAX_SMALL_BYTES) -> dict[str, Any]:
    """A message's map, bounded before and while it is decoded: at most ``max_bytes``, no array or
    map longer than a batch, at most MAX_OBJECTS arrays, maps and elements in all."""
    if len(data) > max_bytes:
        raise WireError(f"{what}: {len(data):,} bytes, more than the {max_bytes:,} it may have")
    # the budget's hooks are Python calls per array and map; a message too short to exceed it needs none
    hooks: dict[str, Any] = {}
    if len(data) > UNCOUNTED_BYTES:
        hooks["list_hook"], hooks["object_hook"] = _object_budget(MAX_OBJECTS)
    try:
        obj = msgpack.unpackb(
            data, raw=False, strict_map_key=True, max_array_len=MAX_BATCH, max_map_len=64,
            max_str_len=max_bytes, max_bin_len=max_bytes, **hooks,
        )  # fmt: skip
    except _TooManyObjects:
        raise WireError(f"{what}: more than {MAX_OBJECTS:,} arrays, maps and elements") from None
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


def _real(value: Any, name: str, what: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    """A number in [lo, hi]; NaN never passes, infinities only where the range includes them."""
    if isinstance(value, bool) or not isinstance(value, int | float) or math.isnan(value):
        raise WireError(f"{what}: {name} = {value!r} is not a number")
    if not lo <= value <= hi:
        raise WireError(f"{what}: {name} = {value!r} is outside [{lo:g}, {hi:g}]")
    return float(value)


def _token(value: Any, name: str, what: str) -> bytes:
    if not isinstance(value, bytes) or len(value) != TOKEN_BYTES:
        raise WireError(f"{what}: {name} must be {TOKEN_BYTES} bytes")
    return value


def _batch(obj: dict[str, Any], key: str, what: str, most: int = MAX_BATCH) -> list[Any]:
    items = _field(obj, key, list, what)
    if len(items) > most:
        raise WireError(f"{what}: {len(items)} {key}, more than {most}")
    return items


# -- results and work requests (worker -> coordinator) ----------------------------------------------
_F4 = np.dtype("<f4")


def walk_problem(quaternions: npt.NDArray[np.float32], contacts: npt.NDArray[np.float32]) -> str | None:
    """What is wrong with a walk's body orientations and contacts, or None (the 3D replay reads them)."""
    if not (np.abs(np.linalg.norm(quaternions.astype(np.float64), axis=1) - 1.0) < 1e-3).all():
        return "its body orientations are not unit quaternions"
    if not np.isin(contacts, (0.0, 1.0)).all():
        return "its contacts are not 0 or 1"
    return None


def trajectory_problem(tr: WireTrajectory, task: Task) -> str | None:
    """What makes a trajectory from the bus unfit for ``task``'s record and replay, or None: its
    joint count, and a walk's body pose and contacts exactly when the task is a walk."""
    got = tr.joint_angles.shape[1]
    if got != task.n_joints:
        return f"{got} joints, the task has {task.n_joints}"
    if (tr.body_orientation is None) != (tr.contacts is None):
        return "only some of a walk's columns"
    walk = tr.body_orientation is not None
    if walk != task.signed_fitness:
        return (
            "a walk's columns on a leg's run"
            if walk
            else "a walk's trajectory without its body pose and contacts"
        )
    if tr.body_orientation is None or tr.contacts is None:
        return None
    return walk_problem(tr.body_orientation, tr.contacts)


def trajectory_of_columns(cols: dict[str, npt.NDArray[np.float32]], n_joints: int) -> WireTrajectory:
    """A decoded legfarm.Trajectory message (record/schemas.py) as columns of ``n_joints`` joints;
    a walk's body pose and contacts where the message has them."""

    def stack(names: list[str]) -> npt.NDArray[np.float32]:
        return np.stack([cols[k] for k in names], axis=1)

    walk = len(cols.get("body_qw", ())) > 0
    return WireTrajectory(
        cols["t"],
        stack(["tcp_x", "tcp_y", "tcp_z"]),
        stack([f"q{j}" for j in range(n_joints)]),
        stack([f"tau{j}" for j in range(n_joints)]),
        stack(["body_qx", "body_qy", "body_qz", "body_qw"]) if walk else None,
        stack([f"contact{i}" for i in range(6)]) if walk else None,
    )


def trajectory_to_dict(tr: WireTrajectory) -> dict[str, Any]:
    out = {
        "n_joints": int(tr.joint_angles.shape[1]),
        "t": tr.t.astype(_F4).tobytes(),
        "tcp": tr.tcp.astype(_F4).tobytes(),
        "q": tr.joint_angles.astype(_F4).tobytes(),
        "tau": tr.torques.astype(_F4).tobytes(),
    }
    if tr.body_orientation is not None:  # a walk's; a leg's map keeps its four columns
        out["quat"] = tr.body_orientation.astype(_F4).tobytes()
    if tr.contacts is not None:
        out["feet"] = tr.contacts.astype(_F4).tobytes()
    return out


def trajectory_from_dict(obj: Any, what: str) -> WireTrajectory:
    if not isinstance(obj, dict):
        raise WireError(f"{what}: trajectory must be a map")
    n_joints = _int(obj.get("n_joints"), "n_joints", what, 1, 64)
    cols = {}
    for key in ("t", "tcp", "q", "tau", "quat", "feet"):
        raw = obj.get(key)
        if raw is None and key in ("quat", "feet"):
            continue
        if not isinstance(raw, bytes) or len(raw) % 4:
            raise WireError(f"{what}: trajectory '{key}' must be float32 bytes")
        cols[key] = np.frombuffer(raw, dtype=_F4)
    n = len(cols["t"])
    if not 1 <= n <= MAX_SAMPLES:
        raise WireError(f"{what}: trajectory has {n} samples, allowed 1 to {MAX_SAMPLES}")
    for key, col in cols.items():
        if not np.isfinite(col).all():
            raise WireError(f"{what}: trajectory '{key}' holds a value that is not finite")
    if cols["t"].min() < 0 or cols["t"].max() > 1e6:
        raise WireError(f"{what}: trajectory times must lie in [0, 1e6] s")
    shapes = {"tcp": 3, "q": n_joints, "tau": n_joints, "quat": 4, "feet": 6}
    for key, width in shapes.items():
        if key in cols and len(cols[key]) != n * width:
            raise WireError(f"{what}: trajectory '{key}' has {len(cols[key])} values, expected {n} x {width}")
    return WireTrajectory(
        cols["t"],
        cols["tcp"].reshape(n, 3),
        cols["q"].reshape(n, n_joints),
        cols["tau"].reshape(n, n_joints),
        cols["quat"].reshape(n, 4) if "quat" in cols else None,
        cols["feet"].reshape(n, 6) if "feet" in cols else None,
    )


_I4 = np.dtype("<i4")
_F8 = np.dtype("<f8")


def profile_to_dict(p: ErrorProfile) -> dict[str, Any]:
    return {
        "n": p.n_steps,
        "steps": p.steps,
        "error": p.error,
        "cut": p.cut.value,
        "width": p.width,
        "bound": p.bound,
        "k": np.asarray(p.record_steps, dtype=_I4).tobytes(),
        "d2": np.asarray(p.record_d2, dtype=_F8).tobytes(),
        "e": np.asarray(p.record_error, dtype=_F8).tobytes(),
    }


def profile_from_dict(
    obj: Any, n_steps: int | None, what: str, check_every: int | None = None, signed: bool = False
) -> ErrorProfile:
    """Decode, and with ``n_steps`` check against the task (farm/termination.py, ``check_profile``);
    ``signed``: the task's scores may be negative (a walk's)."""
    if not isinstance(obj, dict):
        raise WireError(f"{what}: profile must be a map")
    try:
        cut = Cut(str(obj.get("cut")))
    except ValueError:
        raise WireError(
            f"{what}: profile cut = {obj.get('cut')!r} is not one of {[c.value for c in Cut]}"
        ) from None
    n = _int(obj.get("n"), "profile n", what, 1, 2**31 - 1)
    cols: dict[str, tuple[Any, ...]] = {}
    columns = (("k", "i", 4, "int32"), ("d2", "d", 8, "float64"), ("e", "d", 8, "float64"))
    for key, code, size, name in columns:
        raw = obj.get(key)
        if not isinstance(raw, bytes) or len(raw) % size or len(raw) // size > n:
            raise WireError(f"{what}: profile '{key}' must be at most {n} {name} values as bytes")
        cols[key] = struct.unpack(f"<{len(raw) // size}{code}", raw)  # a tenth of numpy's cost here
    profile = ErrorProfile(
        n_steps=n,
        steps=_int(obj.get("steps"), "profile steps", what, 0, n),
        error=_real(obj.get("error"), "profile error", what, -math.inf if signed else 0.0, math.inf),
        cut=cut,
        width=_real(obj.get("width"), "profile width", what, 0.0, math.inf),
        bound=_real(obj.get("bound"), "profile bound", what, 0.0, math.inf),
        record_steps=cols["k"],
        record_d2=cols["d2"],
        record_error=cols["e"],
    )
    try:
        return check_profile(profile, n if n_steps is None else n_steps, check_every, signed)
    except ProfileError as exc:
        raise WireError(f"{what}: {exc}") from None


def result_to_list(r: WireResult) -> list[Any]:
    traj = trajectory_to_dict(r.trajectory) if r.trajectory is not None else None
    profile = profile_to_dict(r.profile) if r.profile is not None else None
    return [r.eval_id, r.attempt, profile, r.wall_time, r.error, traj, r.token, r.trajectory_digest]


def result_from_list(
    item: Any,
    what: str = "result",
    n_steps: int | None = None,
    check_every: int | None = None,
    platform: str = "",
    signed: bool = False,
) -> WireResult:
    if not isinstance(item, list) or len(item) != 8:
        raise WireError(f"{what}: expected a list of 8 fields")
    eval_id, attempt, profile, wall, error, traj, token, traj_digest = item
    if not isinstance(traj_digest, bytes) or len(traj_digest) not in (0, DIGEST_BYTES):
        raise WireError(f"{what}: trajectory digest must be empty or {DIGEST_BYTES} bytes")
    if traj_digest and traj is not None:
        raise WireError(f"{what}: a result carries its trajectory or its digest, not both")
    if error is not None and (not isinstance(error, str) or not error):
        raise WireError(f"{what}: error = {error!r} is not a non-empty string")
    if (profile is None) == (error is None):
        raise WireError(f"{what}: a result carries either a profile or an error")
    return WireResult(
        _int(eval_id, "eval id", what),
        _int(attempt, "attempt", what, 0, 1_000_000),
        profile_from_dict(profile, n_steps, what, check_every, signed) if profile is not None else None,
        _real(wall, "wall time", what, 0.0, 1e6),
        error[:500] if error is not None else None,
        trajectory_from_dict(traj, what) if traj is not None else None,
        _token(token, "token", what),
        platform,
        traj_digest,
    )


def decoded_result_python(
    item: Any, n_steps: int | None, check_every: int | None, platform: str, signed: bool
) -> WireResult | None:
    """:func:`result_from_list`'s result, or None where it refuses ``item`` (it then says why)."""
    try:
        return result_from_list(item, "result", n_steps, check_every, platform, signed)
    except WireError:
        return None


try:
    from farm._wire import decoded_result as _compiled_decoded_result
except ModuleNotFoundError:  # not built (no compiler at install): the pure original runs
    _compiled_decoded_result = None  # type: ignore[assignment]

decoded_result = twin("farm.wire.decoded_result", _compiled_decoded_result, decoded_result_python)


def encode_work_request(req: WorkRequest) -> bytes:
    return pack_message(
        {
            "run": req.run,
            "worker": req.worker,
            "want": req.want,
            "buffered": req.buffered,
            "results": [result_to_list(r) for r in req.results],
            "platform": req.platform,
        }
    )


def decode_work_request(
    data: bytes, n_steps: int | None = None, check_every: int | None = None, signed: bool = False
) -> tuple[WorkRequest, list[str]]:
    """The request, and the reasons for the results that were dropped: one bad result (a NaN from a
    diverging simulation, say) costs only itself, never the request or the other results. With
    ``n_steps`` (and the channel's ``check_every``) each result's profile is checked against the task."""
    what = "work request"
    obj = unpack_message(data, what, MAX_REQUEST_BYTES)
    platform = _field(obj, "platform", str, what)[:MAX_PLATFORM]
    results: list[WireResult] = []
    dropped: list[str] = []
    for i, item in enumerate(_batch(obj, "results", what, MAX_REQUEST_RESULTS)):
        result = decoded_result(item, n_steps, check_every, platform, signed)
        if result is None:  # refused, or a form the compiled twin leaves to the original: it decides
            try:
                result = result_from_list(item, f"{what} result {i}", n_steps, check_every, platform, signed)
            except WireError as exc:
                dropped.append(str(exc))
                continue
        results.append(result)
    request = WorkRequest(
        run=_field(obj, "run", str, what),
        worker=_field(obj, "worker", str, what)[:200],
        want=_int(obj.get("want"), "want", what, 0, MAX_BATCH),
        buffered=_int(obj.get("buffered"), "buffered", what, 0, MAX_BATCH),
        results=tuple(results),
        platform=platform,
    )
    return request, dropped


# -- tasks and work replies (coordinator -> worker) -------------------------------------------------
def encode_work_reply(reply: WorkReply) -> bytes:
    return pack_message(
        {
            "run": reply.run,
            "task": reply.task_hash,
            "done": reply.done,
            "trajectories": reply.trajectories,
            "held": reply.held,
            "publish": reply.publish,
            "batch": reply.batch,
            "gather": reply.gather,
            "tasks": [
                [
                    t.eval_id,
                    t.attempt,
                    t.channel_width,
                    t.complete,
                    t.seed,
                    genome_to_dict(t.genome),
                    t.bound,
                    t.token,
                ]
                for t in reply.tasks
            ],
        }
    )


def decode_work_reply(data: bytes, bounds: GeneBounds | None = None) -> tuple[WorkReply, list[RefusedTask]]:
    """The reply, and the tasks that were refused as ``(eval_id, attempt, reason, token)``: a task whose
    genome fails validation is dropped on its own, the others in the batch still run."""
    what = "work reply"
    obj = unpack_message(data, what, MAX_REPLY_BYTES)
    run = _field(obj, "run", str, what)
    task_hash = _field(obj, "task", str, what)
    done = _field(obj, "done", bool, what)
    trajectories = _field(obj, "trajectories", bool, what)
    held = obj.get("held", False)  # optional: absent in a reply means not held
    if not isinstance(held, bool):
        raise WireError(f"{what}: 'held' has type {type(held).__name__}")
    publish = obj.get("publish", False)
    if not isinstance(publish, bool):
        raise WireError(f"{what}: 'publish' has type {type(publish).__name__}")
    batch = _int(obj.get("batch", 1), "batch", what, 1, MAX_BATCH_HINT)
    gather = obj.get("gather", False)  # optional: absent (a build before it) means ask as ever
    if not isinstance(gather, bool):
        raise WireError(f"{what}: 'gather' has type {type(gather).__name__}")
    tasks: list[WireTask] = []
    refused: list[RefusedTask] = []
    for i, item in enumerate(_batch(obj, "tasks", what)):
        where = f"{what} task {i}"
        if not isinstance(item, list) or len(item) != 8:
            raise WireError(f"{where}: expected a list of 8 fields")
        eval_id = _int(item[0], "eval id", where)
        attempt = _int(item[1], "attempt", where, 0, 1_000_000)
        width = _real(item[2], "channel width", where, 1e-9, 1e6)
        bound = _real(item[6], "bound", where, 0.0, math.inf)
        if not isinstance(item[3], bool):
            raise WireError(f"{where}: complete = {item[3]!r} is not a boolean")
        seed = _int(item[4], "seed", where)
        token = _token(item[7], "token", where)
        try:
            genome = genome_from_dict(item[5], bounds)
        except GenomeError as exc:
            refused.append((eval_id, attempt, f"genome: {exc}", token))
            continue
        tasks.append(WireTask(eval_id, attempt, width, item[3], seed, genome, bound, token))
    return WorkReply(run, task_hash, tuple(tasks), done, trajectories, held, publish, batch, gather), refused


# -- the task description, fetched once per run by content hash ------------------------------------
def encode_task_reply(run: str, task_hash: str, task: dict[str, Any]) -> bytes:
    return pack_message({"run": run, "hash": task_hash, "task": task})


def decode_task_reply(data: bytes) -> tuple[str, str, dict[str, Any]]:
    what = "task reply"
    obj = unpack_message(data, what)
    return _field(obj, "run", str, what), _field(obj, "hash", str, what), _field(obj, "task", dict, what)


def encode_error(message: str) -> bytes:
    return pack_message({"error": message})


def decode_error(data: bytes) -> str | None:
    """The farm's error text, or None if the error did not come from a farm peer (Zenoh's own
    errors, such as a query timeout, are plain text)."""
    try:
        obj = unpack_message(data, "error reply")
    except WireError:
        return None
    return str(obj.get("error"))


# -- migrants between islands (docs/algorithm.md, "Islands") ---------------------------------------
def encode_migrants(run: str, genomes: list[Genome]) -> bytes:
    return pack_message({"run": run, "genomes": [genome_to_dict(g) for g in genomes]})


def decode_migrants(data: bytes, bounds: GeneBounds, max_genomes: int) -> tuple[str, list[Genome], list[str]]:
    """The sending island's run id, the genomes that pass validation, and why the others did not.
    A migrant is evaluated where it arrives: the worst a sender can do is send poor genomes."""
    what = "migrants"
    obj = unpack_message(data, what, MAX_REPLY_BYTES)  # genomes, as many as a work reply holds
    run = _field(obj, "run", str, what)
    items = _field(obj, "genomes", list, what)
    if len(items) > max_genomes:
        raise WireError(f"{what}: {len(items)} genomes, more than the {max_genomes} an island sends")
    genomes: list[Genome] = []
    refused: list[str] = []
    for i, item in enumerate(items):
        try:
            genomes.append(genome_from_dict(item, bounds))
        except GenomeError as exc:
            refused.append(f"{what} genome {i}: {exc}")
    return run, genomes, refused
