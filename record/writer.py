"""The run's MCAP file: its channels and messages, the 3D replay of each new best, checkpoints
(docs/recording.md). One writer serves both who write a record: the coordinator's own file
(``--recorder inline``) and the ``farm recorder`` process (record/recorder.py).
"""

from __future__ import annotations

import importlib.metadata
import itertools
import json
import logging
import math
import os
import platform
import socket
import struct
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any, Protocol

import mcap.writer
import numpy as np
import orjson
import zstandard
from mcap._chunk_builder import ChunkBuilder
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import CompressionType, Writer

from farm.bus import island_index
from farm.config import FarmConfig
from farm.geometry import rest_tcp, standing_height
from farm.task import EvalTask, WalkTask
from farm.trajectory import ideal_path
from farm.wire import WireTrajectory, trajectory_of_columns
from record.messages import MESSAGE_OF_ITEM
from record.reader import Scan, scan
from record.scene import (
    frame_transforms,
    rest_scene,
    scene_update,
    walker_frame_transforms,
    walker_rest_scene,
    walker_scene,
)
from record.schemas import (
    CHECKPOINT_ATTACHMENT,
    CHECKPOINT_MEDIA_TYPE,
    FORMAT_VERSION,
    PROFILE,
    TOPICS,
    decode_trajectory,
    json_message,
    schema_data,
    schema_encoding,
    seal_checkpoint,
)
from record.trajectory import pack

REPLAY_RATE = 60.0  # Hz of the replayed transforms (the simulation runs at 240)
log = logging.getLogger("farm.recorder")


def _ns(t: float) -> int:
    return int(t * 1e9)


def run_metadata(
    cfg: FarmConfig, run_id: str, lineage: dict[str, str] | None, clock: Callable[[], float] = time.time
) -> dict[str, dict[str, str]]:
    """The record's ``run`` and ``config`` metadata: made where the run is (its host and pid), written
    by whichever process holds the file; ``app.rerun.config_of`` reads the configuration back."""
    versions = {"legfarm_format": FORMAT_VERSION, "python": platform.python_version()}
    for package in ("legfarm", "numpy", "pybullet", "mujoco", "eclipse-zenoh", "mcap"):
        try:
            versions[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            versions[package] = "unknown"
    run = {
        "run_id": run_id,
        "name": cfg.run.name,
        "seed": str(cfg.run.seed),
        "genome": cfg.run.genome.value,
        "physics": cfg.task.sim.engine.value,  # the engine its fitnesses come from ([sim] engine)
        "source": cfg.source,
        "host": socket.gethostname(),
        "pid": str(os.getpid()),
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(clock())),
        **versions,
        **(lineage or {}),
    }
    island = island_index(run_id) if cfg.islands.count > 1 else None
    if island is not None:  # one file per island (docs/algorithm.md, "Islands")
        run["islands"] = str(cfg.islands.count)
        run["island"] = str(island)
    config = {
        "task": json.dumps(cfg.task.to_dict()),
        "engine": json.dumps(cfg.engine.__dict__),
        "optimizer": cfg.run.optimizer.value,
        "cmaes": json.dumps(cfg.cmaes.__dict__),
        "farm": json.dumps(cfg.farm.__dict__),
        "islands": json.dumps(cfg.islands.__dict__),
        "task_hash": cfg.task.content_hash(),
    }
    return {"run": run, "config": config}


class RecordOut(Protocol):
    """Where the record's messages go (coordinator/listener.py writes them): an MCAP file in this
    process (:class:`McapOut`), or the bus to a ``farm recorder`` process (record/feed.py)."""

    def json(self, topic: str, obj: dict[str, Any], t: float) -> None: ...
    def message(self, topic: str, item: list[Any], t: float) -> None: ...
    def trajectory(self, eval_id: int, payload: bytes, t: float, replay_fitness: float | None) -> None: ...
    def expect_trajectory(
        self, eval_id: int, digest: bytes, t: float, replay_fitness: float | None
    ) -> None: ...
    def log(self, data: bytes, t: float) -> None: ...
    def flush(self) -> None: ...
    def checkpoint(self, body: bytes, t: float) -> int: ...
    def resume_from(self, old: Scan | Path, messages: int) -> None: ...
    def close(self, summary: dict[str, str] | None) -> None: ...


class McapOut:
    """The run's MCAP file: channels, messages, the 3D replay of new bests, checkpoints."""

    def __init__(
        self,
        path: Path,
        cfg: FarmConfig,
        metadata: dict[str, dict[str, str]],
        overwrite: bool = False,
        compression: str = "zstd",
        clock: Callable[[], float] = time.time,
    ) -> None:
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists; choose another --output or pass --overwrite")
        if compression not in _COMPRESSION:
            raise ValueError(f"compression {compression!r}: choose one of {', '.join(_COMPRESSION)}")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.cfg = cfg
        self.clock = clock
        self._file: IO[bytes] = path.open("wb")
        self.writer = _Writer(self._file, chunk_size=1 << 20, compression=_COMPRESSION[compression])
        self.writer.start(profile=PROFILE, library="legfarm")
        self._channels: dict[str, int] = {}
        for topic, (schema, encoding) in TOPICS.items():
            sid = self.writer.register_schema(schema, schema_encoding(encoding), schema_data(schema))
            self._channels[topic] = self.writer.register_channel(topic, encoding, sid)
        for name in ("run", "config"):
            self.writer.add_metadata(name, metadata[name])
        # the frames of the replay in progress not written yet: (log time, its messages, when its best came)
        self._replay: deque[tuple[float, Callable[[], list[tuple[str, bytes]]], float]] = deque()
        self._shown = False  # the 3D view at rest has been written (at the record's first message)
        self.messages = 0  # written so far: a checkpoint says how many a resumed record keeps
        self.trajectories = 0

    def write(self, topic: str, payload: bytes, log_time: float, publish_time: float | None = None) -> None:
        if not self._shown:
            self._shown = True
            self._show_at_rest(log_time)
        self._replay_until(log_time)
        self._put(topic, payload, log_time, publish_time)

    def _put(self, topic: str, payload: bytes, log_time: float, publish_time: float | None = None) -> None:
        t = _ns(log_time)
        pub = _ns(publish_time) if publish_time is not None else t
        self.writer.add_message(self._channels[topic], log_time=t, data=payload, publish_time=pub)
        self.messages += 1

    def json(self, topic: str, obj: dict[str, Any], t: float) -> None:
        self.write(topic, json_message(obj), t)

    def message(self, topic: str, item: list[Any], t: float) -> None:
        """The message of ``topic`` made from its compact item (record/messages.py)."""
        self.write(topic, json_message(MESSAGE_OF_ITEM[topic](item)), t)

    def trajectory(self, eval_id: int, payload: bytes, t: float, replay_fitness: float | None) -> None:
        """``payload``: legfarm.Trajectory protobuf bytes (record/schemas.py); with a fitness, the
        evaluation was a new best and is replayed in 3D."""
        self.write("/trajectory", payload, t)
        self.trajectories += 1
        if replay_fitness is not None:
            _, cols = decode_trajectory(payload)
            try:
                tr = trajectory_of_columns(cols, self.cfg.task.n_joints)
            except (KeyError, ValueError) as exc:  # checked before, so a bug: the record goes on
                log.warning(
                    "evaluation %d is not replayed: its trajectory does not fit the task (%r)", eval_id, exc
                )
                return
            self.replay(eval_id, replay_fitness, tr, t)

    def expect_trajectory(self, eval_id: int, digest: bytes, t: float, replay_fitness: float | None) -> None:
        raise RuntimeError("a trajectory published on the bus reaches a file through record/feed.py")

    def log(self, data: bytes, t: float) -> None:
        self.write("/log", data, t)

    def flush(self) -> None:
        self.writer.flush()
        self._file.flush()

    def checkpoint(self, body: bytes, t: float) -> int:
        """Attach the state ``body`` (coordinator/checkpoint.py), sealed with every message so far."""
        self.flush()
        blob = seal_checkpoint(body, self.messages)
        self.writer.add_attachment(_ns(t), _ns(t), CHECKPOINT_ATTACHMENT, CHECKPOINT_MEDIA_TYPE, blob)
        self._file.flush()
        return len(blob)

    def resume_from(self, old: Scan | Path, messages: int) -> None:
        """Start with the first ``messages`` messages of a crashed record (all that its checkpoint
        covers, in their order and with their times)."""
        if isinstance(old, Path):
            old = scan(old)
        topics = {cid: ch.topic for cid, ch in old.channels.items()}
        # a record of format 4 or older kept float32 trajectories: packed as this file's are
        floats = {cid for cid, ch in old.channels.items() if old.schemas.get(ch.schema_id) is not None
                  and old.schemas[ch.schema_id].name == "legfarm.Trajectory"}  # fmt: skip
        for m in old.messages[:messages]:
            topic = topics.get(m.channel_id)
            if topic in self._channels:
                data = m.data if m.channel_id not in floats else _repacked(m.data)
                self.writer.add_message(
                    self._channels[topic], log_time=m.log_time, data=data, publish_time=m.publish_time
                )
                self.messages += 1
        self._shown = self._shown or messages > 0
        self.flush()

    def close(self, summary: dict[str, str] | None) -> None:
        self._replay_until(math.inf)  # the last replay plays out after the run's end
        if summary:
            self.writer.add_metadata("summary", summary)
        self.writer.finish()
        self._file.close()

    # -- 3D replay ------------------------------------------------------------------------------------
    def replay(self, eval_id: int, fitness: float, tr: WireTrajectory, now: float) -> None:
        """The leg (or the walker) moving along a new best's trajectory, from the moment it came in.
        A newer best cuts it short: a frame is made and written only once the record's time reaches
        it, so what a replay had not shown yet costs nothing and leaves nothing behind, and the
        timeline is the run's wall time and at most the last replay."""
        task = self.cfg.task
        step = max(1, round(1.0 / (REPLAY_RATE * float(task.sim.dt * task.sim.record_every))))
        if isinstance(task, WalkTask):
            if tr.body_orientation is None:
                return  # a walk's trajectory without its body pose cannot be drawn
            frames = _walker_frames(task, tr, eval_id, fitness, now, step)
        else:
            frames = _leg_frames(task, tr, eval_id, fitness, now, step)
        self._replay = deque((t, draw, now) for t, draw in frames)

    def _replay_until(self, log_time: float) -> None:
        """Write the frames of the replay in progress that the record's time has reached."""
        while self._replay and self._replay[0][0] <= log_time:
            t, draw, came = self._replay.popleft()
            for topic, data in draw():
                self._put(topic, data, t, came)

    def _show_at_rest(self, t: float) -> None:
        """The leg (or the walker) at rest from the record's first instant, before any best comes:
        the 3D panel has its frames from the start."""
        task = self.cfg.task
        if isinstance(task, WalkTask):
            spec = task.hexapod
            at_rest = (0.0, 0.0, standing_height(spec))
            self._put("/replay/scene", walker_rest_scene(spec, t), t)
            self._put("/replay/tf", walker_frame_transforms(spec, at_rest, (0, 0, 0, 1), np.zeros(18), t), t)
            return
        leg = task.leg
        ideal = ideal_path(task.trajectory, rest_tcp(leg), np.linspace(0.0, task.sim.t_end, 61))
        self._put("/replay/scene", rest_scene(leg, ideal, t), t)
        self._put("/replay/tf", frame_transforms(leg, np.zeros(3), t), t)


def _repacked(float_trajectory: bytes) -> bytes:
    """A legfarm.Trajectory (float32 columns) as the legfarm.PackedTrajectory this build writes."""
    eval_id, cols = decode_trajectory(float_trajectory, "legfarm.Trajectory")
    return pack(eval_id, {name: c for name, c in cols.items() if len(c)})


Frame = tuple[float, Callable[[], list[tuple[str, bytes]]]]  # a replay frame: its time, its messages


def _leg_frames(
    task: EvalTask, tr: WireTrajectory, eval_id: int, fitness: float, start: float, step: int
) -> list[Frame]:
    """A leg's replay: its scene (the paths and the label), then the leg frame by frame."""
    leg = task.leg

    def scene() -> list[tuple[str, bytes]]:
        ideal = ideal_path(task.trajectory, rest_tcp(leg), tr.t.astype(np.float64))
        return [("/replay/scene", scene_update(leg, tr, ideal, eval_id, fitness, start))]

    def pose(k: int) -> Callable[[], list[tuple[str, bytes]]]:
        return lambda: [("/replay/tf", frame_transforms(leg, tr.joint_angles[k], start + float(tr.t[k])))]

    return [(start, scene), *((start + float(tr.t[k]), pose(k)) for k in range(0, len(tr), step))]


def _walker_frames(
    task: WalkTask, tr: WireTrajectory, eval_id: int, fitness: float, start: float, step: int
) -> list[Frame]:
    """A walk's replay: its scene, the body and legs frame by frame, and the walk's own plot values."""
    assert tr.body_orientation is not None
    spec = task.hexapod  # the first robot's: the one whose walk is recorded
    heading = math.radians(task.walk.direction)
    dx, dy = tr.tcp[:, 0] - tr.tcp[0, 0], tr.tcp[:, 1] - tr.tcp[0, 1]
    along = dx * math.cos(heading) + dy * math.sin(heading)
    q = tr.body_orientation

    def scene() -> list[tuple[str, bytes]]:
        return [("/replay/scene", walker_scene(spec, tr, float(along[-1]), eval_id, fitness, start))]

    def pose(k: int) -> Callable[[], list[tuple[str, bytes]]]:
        def draw() -> list[tuple[str, bytes]]:
            t = start + float(tr.t[k])
            up = 1.0 - 2.0 * (float(q[k, 0]) ** 2 + float(q[k, 1]) ** 2)
            frame = {
                "eval_id": eval_id,
                "t": float(tr.t[k]),
                "walked": float(along[k]),
                "height": float(tr.tcp[k, 2]),
                "tilt": math.degrees(math.acos(max(-1.0, min(1.0, up)))),
                "legs_down": int(np.count_nonzero(tr.contacts[k] > 0.5)) if tr.contacts is not None else 0,
            }
            tf = walker_frame_transforms(spec, tr.tcp[k], q[k], tr.joint_angles[k], t)
            return [("/replay/tf", tf), ("/replay/walk", orjson.dumps(frame))]

        return draw

    return [(start, scene), *((start + float(tr.t[k]), pose(k)) for k in range(0, len(tr), step))]


_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
ZSTD_LEVEL = 1


class _ZstdAtLevel:
    """What mcap's writer calls as ``zstandard.compress`` for a chunk, at our level. Its own call takes
    zstd's default, 3: on the MuJoCo demo's record that is 84 us an evaluation against 45 us at level
    1, for 3.67 against 4.01 KB on disk (docs/benchmarks.md, "The record"), and the recorder's CPU is
    what keeps up with the workers, not the disk."""

    def __init__(self, level: int) -> None:
        self.level = level

    def compress(self, data: bytes) -> bytes:
        return zstandard.ZstdCompressor(level=self.level).compress(data)


mcap.writer.zstandard = _ZstdAtLevel(ZSTD_LEVEL)  # type: ignore[assignment]

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log and publish time
_MESSAGE_FIELDS = 2 + 4 + 8 + 8  # the record length counts these and the data


class _MessageIndex(MessageIndex):
    """mcap's message index, its (time, offset) pairs written in one call, not two each."""

    def write(self, stream: RecordBuilder) -> None:
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(len(self.records) * 16)
        stream.write(struct.pack(f"<{2 * len(self.records)}Q", *itertools.chain.from_iterable(self.records)))
        stream.finish_record()


class _ChunkBuilder(ChunkBuilder):
    """mcap's chunk builder, a message written as one header and its data (its own takes a Message
    record and six writes, two seeks among them)."""

    def add(self, channel_id: int, log_time: int, data: bytes, publish_time: int) -> None:
        if self.num_messages == 0 or log_time < self.message_start_time:
            self.message_start_time = log_time
        if log_time > self.message_end_time:
            self.message_end_time = log_time
        index = self.message_indices.get(channel_id)
        if index is None:
            index = self.message_indices[channel_id] = _MessageIndex(channel_id=channel_id, records=[])
        buffer = self.record_writer._buffer
        index.records.append((log_time, buffer.tell()))
        self.num_messages += 1
        buffer.write(
            _MESSAGE_HEAD.pack(
                Opcode.MESSAGE, _MESSAGE_FIELDS + len(data), channel_id, 0, log_time, publish_time
            )
        )
        buffer.write(data)


_FINALIZE_CHUNK = getattr(Writer, "_Writer__finalize_chunk")  # noqa: B009 (mypy: a private name)


class _Writer(Writer):
    """mcap's Writer, whose add_message for a chunked file takes a fifth of the recorder's Python at
    the demo's rate: the same work in fewer steps, and the same bytes (tests/test_recording.py
    writes a file both ways). It reaches into the writer's private state, so a version of mcap that
    changes it fails that test, not a record."""

    def __init__(self, output: IO[bytes], chunk_size: int, compression: CompressionType) -> None:
        super().__init__(output, chunk_size=chunk_size, compression=compression)
        self._chunk_size = chunk_size
        self._chunks = _ChunkBuilder()
        self._Writer__chunk_builder = self._chunks  # Writer's own name for it, mangled
        self._stats = getattr(self, "_Writer__statistics")  # noqa: B009 (mypy: a private name)

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        if sequence or type(data) is not bytes:  # len() is the byte count of bytes only
            return super().add_message(channel_id, log_time, data, publish_time, sequence)
        stats = self._stats
        if stats.message_count == 0 or log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        stats.channel_message_counts[channel_id] += 1
        stats.message_count += 1
        chunks = self._chunks
        chunks.add(channel_id, log_time, data, publish_time)
        if chunks.record_writer._buffer.tell() > self._chunk_size:
            _FINALIZE_CHUNK(self)
