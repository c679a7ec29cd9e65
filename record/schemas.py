"""Channels and schemas of a run's MCAP file (docs/recording.md), shared by the recorder and readers.

Encodings the viewers show: json with a jsonschema for the small records; protobuf for trajectories
(fixed point and delta-coded, by hand with NumPy: record/trajectory.py) and for the Foxglove types
(``foxglove.FrameTransforms``, ``foxglove.SceneUpdate``, ``foxglove.Log``).
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
import sys
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import orjson
from google.protobuf import descriptor_pb2
from google.protobuf.descriptor import FileDescriptor

from record.trajectory import (
    ALL_TRAJECTORY_FIELDS,
    float_file_descriptor,
    pack,
    packed_file_descriptor,
    unpack,
    unpack_floats,
)

if TYPE_CHECKING:
    from farm.wire import WireTrajectory

PROFILE = "legfarm"
CACHE_WORKER = "cache"  # the worker that cached results are recorded under
# /engine/order: the engine's calls as (op, value) pairs: ask(value); the asked request value; tell(value);
# abandon(value); retract(value)
ORDER_ASK, ORDER_HANDED_OUT, ORDER_TELL, ORDER_ABANDON, ORDER_RETRACT = 0, 1, 2, 3, 4
# 2: evaluations carry cut, error, bound, cache fields; 3: their records, the call order;
# 4: plain jsonschema types (flat gene tables, no nulls, no placeholders); 5: packed trajectories
FORMAT_VERSION = "5"

_NUMBER = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}


def json_message(obj: dict[str, Any]) -> bytes:
    """A JSON message's bytes, as every record writes them: orjson (NumPy values too), or the standard
    library's rules for what orjson does not know. Made once, where the message is made: the feed
    carries these bytes to the recorder, which writes them as they are (record/feed.py); /evaluation
    and /tournament are made by the writer from their items (record/messages.py)."""
    try:
        return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)
    except TypeError:
        return json.dumps(obj, separators=(",", ":")).encode()


def json_number(x: float) -> float:
    """A number as format 1 to 3 files wrote it: JSON has no inf, so the largest double stood for
    it (readers of those files compare with this; new files leave an unknown value out)."""
    return x if math.isfinite(x) else sys.float_info.max


def _object(title: str, properties: dict[str, Any], optional: tuple[str, ...] = ()) -> dict[str, Any]:
    """A record schema; the ``optional`` fields are left out of a message when they do not apply."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": properties,
        "required": sorted(set(properties) - set(optional)),
        "additionalProperties": False,
    }


# Plain types only, as every viewer takes them (Lichtblick refuses anyOf, null, a type-less enum
# and arrays of arrays): the gene table is flattened row by row, ``columns`` values a gene.
GENOME = {
    "type": "object",
    "properties": {
        "kind": _STR,  # "instructions" or "spline"
        "joints": {"type": "array", "items": _INT},
        "columns": _INT,
        "values": {"type": "array", "items": _NUMBER},
    },
    "required": ["columns", "joints", "kind", "values"],
    "additionalProperties": False,
}
RATES = {
    "type": "object",
    "properties": {
        name: _NUMBER
        for name in (
            "micro_mutation",
            "macro_mutation",
            "micro_crossover",
            "macro_crossover",
            "homologous_crossover",
        )
    },
    "additionalProperties": False,
}

JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    "legfarm.Evaluation": _object(
        "legfarm.Evaluation",
        {
            "eval_id": _INT,
            "individual": _INT,
            "attempt": _INT,
            "worker": _STR,
            "fitness": _NUMBER,
            "log10_fitness": _NUMBER,
            "error": _NUMBER,
            "full_run": _BOOL,  # asked to run to the end (a best confirmed, a refresh); 1-4: "complete"
            "terminated": _BOOL,
            "terminated_at": _NUMBER,
            "cut": _STR,
            "steps": _INT,
            "channel_width": _NUMBER,
            "bound": _NUMBER,
            "wall_time": _NUMBER,
            "dispatched_at": _NUMBER,
            "received_at": _NUMBER,
            "cached": _BOOL,
            "cached_from": _INT,
            "genes": _INT,
            "genome": GENOME,
            "records_k": {"type": "array", "items": _INT},
            "records_d2": {"type": "array", "items": _NUMBER},
            "records_e": {"type": "array", "items": _NUMBER},
            "platform": _STR,  # the worker's OS, CPU, Python and library versions
            "checked": _STR,  # held for verification: "best" or "sample"
            "verified_by": _STR,  # the workers that agreed (empty: accepted unverified)
        },
        optional=(
            "bound",
            "cached_from",
            "terminated_at",
            "log10_fitness",
            "platform",
            "checked",
            "verified_by",
        ),
    ),
    "legfarm.EngineOrder": _object(
        "legfarm.EngineOrder",
        {
            "first": _INT,  # index of this message's first call in the whole run
            # 0 ask(n), 1 a request it handed out, 2 tell, 3 abandon, 4 retract
            "op": {"type": "array", "items": _INT},
            "value": {"type": "array", "items": _INT},  # n for an ask, else the eval id
        },
    ),
    "legfarm.Tournament": _object(
        "legfarm.Tournament",
        {
            "number": _INT,
            "participants": {"type": "array", "items": _INT},
            "parents": {"type": "array", "items": _INT},
            "replaced": {"type": "array", "items": _INT},
            "offspring": {"type": "array", "items": _INT},
        },
    ),
    "legfarm.Population": _object(
        "legfarm.Population",
        {
            "evaluations": _INT,
            "cache_hits": _INT,
            "tournaments": _INT,
            "best": _NUMBER,
            "best_estimate": _NUMBER,
            "median": _NUMBER,
            "worst": _NUMBER,
            "log10_best": _NUMBER,
            "log10_median": _NUMBER,
            "length_mean": _NUMBER,
            "length_min": _INT,
            "length_max": _INT,
            "terminated_fraction": _NUMBER,
            "bound_cut_fraction": _NUMBER,
            "steps_per_evaluation": _NUMBER,
            "queue_cut_fraction": _NUMBER,
            "queue_steps_mean": _NUMBER,
            "channel_width": _NUMBER,
            "rank_width": _NUMBER,
            "bound_level": _NUMBER,
            "rates": RATES,
            "mutation_sigma": _NUMBER,
            "workers": _INT,
            "in_flight": _INT,
        },
        # left out while not known (a placeholder such as 1.8e308 wrecks a plot's axis)
        optional=(
            "best",
            "best_estimate",
            "median",
            "worst",
            "log10_best",
            "log10_median",
            "channel_width",
            "rank_width",
            "bound_level",
            "mutation_sigma",
            "steps_per_evaluation",
        ),
    ),
    "legfarm.Best": _object(
        "legfarm.Best",
        {
            "eval_id": _INT,
            "individual": _INT,
            "fitness": _NUMBER,
            "evaluations": _INT,
            "genome": GENOME,
            "restored": _BOOL,  # the best again after a better one was proved false (docs/protocol.md)
            "source": _INT,  # a best answered from the cache: the evaluation whose run it is
        },
        ("restored", "source"),
    ),
    "legfarm.WalkReplay": _object(
        "legfarm.WalkReplay",
        {
            "eval_id": _INT,
            "t": _NUMBER,
            "walked": _NUMBER,
            "height": _NUMBER,
            "tilt": _NUMBER,
            "legs_down": _INT,
        },
    ),
    "legfarm.FarmEvent": _object(
        "legfarm.FarmEvent",
        {
            # duplicate, unknown, forged, quarantined, mismatch, retracted, refused, redispatched,
            # lost, replaced, worker_joined, worker_left
            "kind": _STR,
            "eval_id": _INT,
            "worker": _STR,
            "reason": _STR,
        },
        optional=("eval_id",),
    ),
}

# topic -> (schema name, encoding)
TOPICS: dict[str, tuple[str, str]] = {
    "/evaluation": ("legfarm.Evaluation", "json"),
    "/trajectory": ("legfarm.PackedTrajectory", "protobuf"),  # formats 1 to 4: legfarm.Trajectory
    "/tournament": ("legfarm.Tournament", "json"),
    "/population": ("legfarm.Population", "json"),
    "/best": ("legfarm.Best", "json"),
    "/farm/event": ("legfarm.FarmEvent", "json"),
    "/engine/order": ("legfarm.EngineOrder", "json"),
    "/log": ("foxglove.Log", "protobuf"),
    "/replay/tf": ("foxglove.FrameTransforms", "protobuf"),
    "/replay/scene": ("foxglove.SceneUpdate", "protobuf"),
    "/replay/walk": ("legfarm.WalkReplay", "json"),  # a walk's replay: walked, height, tilt per frame
}


def file_descriptor_set(*files: FileDescriptor | descriptor_pb2.FileDescriptorProto) -> bytes:
    """A FileDescriptorSet with the files and everything they import (what MCAP protobuf wants)."""
    out = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(f: FileDescriptor | descriptor_pb2.FileDescriptorProto) -> None:
        if isinstance(f, descriptor_pb2.FileDescriptorProto):
            proto = f
        else:
            for dep in f.dependencies:
                add(dep)
            proto = descriptor_pb2.FileDescriptorProto()
            f.CopyToProto(proto)
        if proto.name not in seen:
            seen.add(proto.name)
            out.file.append(proto)

    for f in files:
        add(f)
    return out.SerializeToString()


def schema_data(name: str) -> bytes:
    if name in JSON_SCHEMAS:
        return json.dumps(JSON_SCHEMAS[name]).encode()
    if name == "legfarm.PackedTrajectory":
        return file_descriptor_set(packed_file_descriptor())
    if name == "legfarm.Trajectory":  # formats 1 to 4
        return file_descriptor_set(float_file_descriptor())
    from foxglove_schemas_protobuf import FrameTransforms_pb2, Log_pb2, SceneUpdate_pb2

    module = {
        "foxglove.Log": Log_pb2,
        "foxglove.FrameTransforms": FrameTransforms_pb2,
        "foxglove.SceneUpdate": SceneUpdate_pb2,
    }
    return file_descriptor_set(module[name].DESCRIPTOR)


def schema_encoding(message_encoding: str) -> str:
    return "jsonschema" if message_encoding == "json" else "protobuf"


# -- trajectories (record/trajectory.py) ------------------------------------------------------------
def encode_trajectory(
    eval_id: int,
    t: npt.ArrayLike,
    tcp: npt.ArrayLike,
    joint_angles: npt.ArrayLike,
    torques: npt.ArrayLike,
    body_orientation: npt.ArrayLike | None = None,
    contacts: npt.ArrayLike | None = None,
) -> bytes:
    """The legfarm.PackedTrajectory of a run's samples. Three joints and no body: the leg's ten
    columns; 18 joints, the body's orientation and contacts: a walk's (ValueError for what cannot be
    packed: a value that is not finite, columns of different lengths)."""
    t_a = np.asarray(t, dtype=np.float64)
    n = len(t_a)

    def rows(a: npt.ArrayLike, width: int) -> npt.NDArray[np.float64]:
        out = np.asarray(a, dtype=np.float64)
        return out.reshape(n, width) if out.ndim != 2 else out

    q, tau = rows(joint_angles, 3), rows(torques, 3)
    xyz = rows(tcp, 3)
    columns: dict[str, npt.ArrayLike] = {"t": t_a, "tcp_x": xyz[:, 0], "tcp_y": xyz[:, 1], "tcp_z": xyz[:, 2]}
    walk = q.shape[1] > 3 or body_orientation is not None or contacts is not None
    joints = q.shape[1] if walk else 3
    columns |= {f"q{j}": q[:, j] for j in range(min(3, joints))}
    columns |= {f"tau{j}": tau[:, j] for j in range(min(3, joints))}
    if walk:
        columns |= {f"q{j}": q[:, j] for j in range(3, joints)}
        columns |= {f"tau{j}": tau[:, j] for j in range(3, joints)}
        if body_orientation is not None:
            b = rows(body_orientation, 4)
            columns |= {f"body_q{c}": b[:, k] for k, c in enumerate("xyzw")}
        if contacts is not None:
            c6 = rows(contacts, 6)
            columns |= {f"contact{leg}": c6[:, leg] for leg in range(6)}
    return pack(eval_id, columns)


def encode_wire_trajectory(eval_id: int, tr: WireTrajectory) -> bytes:
    """The legfarm.PackedTrajectory of a trajectory as a worker sends it (farm/wire.py)."""
    return encode_trajectory(
        eval_id, tr.t, tr.tcp, tr.joint_angles, tr.torques, tr.body_orientation, tr.contacts
    )


def decode_trajectory(
    data: bytes, schema: str = "legfarm.PackedTrajectory"
) -> tuple[int, dict[str, npt.NDArray[np.float32]]]:
    """(eval id, float32 columns) of a /trajectory message whose channel has ``schema``: every column
    name of a walk is a key, empty where the message has no such column. ValueError if unreadable."""
    if schema == "legfarm.Trajectory":
        return unpack_floats(data)
    eval_id, cols = unpack(data)
    empty = np.zeros(0, dtype=np.float32)
    return eval_id, {name: cols.get(name, empty) for name in ALL_TRAJECTORY_FIELDS}


# -- checkpoints: attachments of the record ----------------------------------------------------------
# The coordinator's state (coordinator/checkpoint.py) travels sealed: a magic line, a format version, a
# SHA-256 over the count of messages it covers and the compressed state, the count, the state. Who
# writes the file seals it, since only the writer knows how many messages the file holds.
CHECKPOINT_ATTACHMENT = "legfarm-checkpoint"
CHECKPOINT_MEDIA_TYPE = "application/x-legfarm-checkpoint"
CHECKPOINT_MAGIC = b"LEGFARM-CHECKPOINT\n"
CHECKPOINT_VERSION = 2  # 2: the message count outside the compressed state, sealed in by the writer
_HEADER = struct.Struct("<H32s")  # version, sha256 of (count and) the compressed state
_COUNT = struct.Struct("<Q")  # messages the checkpoint covers


def seal_checkpoint(body: bytes, messages: int) -> bytes:
    """The attachment: ``body`` (the compressed state) covering the record's first ``messages``."""
    digest = hashlib.sha256(_COUNT.pack(messages) + body).digest()
    return CHECKPOINT_MAGIC + _HEADER.pack(CHECKPOINT_VERSION, digest) + _COUNT.pack(messages) + body


def unseal_checkpoint(data: bytes) -> tuple[int | None, bytes]:
    """(messages covered, compressed state) of a sealed checkpoint; ValueError naming what is wrong.
    Format 1 (the first checkpointing build) kept the count inside the state: None."""
    if not data.startswith(CHECKPOINT_MAGIC):
        raise ValueError("not a legfarm checkpoint (its first bytes are wrong)")
    head = data[len(CHECKPOINT_MAGIC) : len(CHECKPOINT_MAGIC) + _HEADER.size]
    if len(head) < _HEADER.size:
        raise ValueError("the checkpoint is cut short")
    version, digest = _HEADER.unpack(head)
    rest = data[len(CHECKPOINT_MAGIC) + _HEADER.size :]
    count: int | None
    if version == 1:
        count, body = None, rest
    elif version == CHECKPOINT_VERSION:
        if len(rest) < _COUNT.size:
            raise ValueError("the checkpoint is cut short")
        (count,), body = _COUNT.unpack(rest[: _COUNT.size]), rest[_COUNT.size :]
    else:
        raise ValueError(f"checkpoint format {version}; this build reads 1 and {CHECKPOINT_VERSION}")
    if hashlib.sha256(rest).digest() != digest:
        raise ValueError("the checkpoint is damaged: its SHA-256 does not match")
    return count, body
