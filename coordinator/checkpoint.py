"""Checkpoints: the coordinator's whole state in the run's MCAP, so that a crash loses nothing (issue 11).

Every ``[record] checkpoint_seconds`` (30 s) and at the end, the record is flushed and a checkpoint is
attached to it as an MCAP attachment (viewers ignore attachments): the optimiser (engine, queue,
RNG, cache, statistics), the coordinator's counters, the recorder's, the run's elapsed time, and how
many messages the record held. ``farm coordinator --resume RUN.mcap`` reads the last intact
checkpoint, writes a new file that starts with those messages (what was recorded after the checkpoint
is redone, so every evaluation is recorded exactly once) and goes on with the same run id. What was in
flight is dispatched again.

The state is pickled (the optimisers are plain Python objects; a hand-written format for every field
of two optimisers would be a second copy of them to keep in step). Loading uses an allow-list of
classes, so a checkpoint cannot run code of its choosing; a SHA-256 over the compressed state names a
damaged one; the run id, task hash and optimiser settings must match the record's.
"""

from __future__ import annotations

import dataclasses
import io
import json
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zstandard

from farm.config import CmaesConfig, EngineConfig, FarmConfig
from record.reader import Scan, scan
from record.schemas import CHECKPOINT_ATTACHMENT, seal_checkpoint, unseal_checkpoint

# What a checkpoint may contain, by name: the classes of our optimisers' state, NumPy's arrays and
# generators, cma's classes, plain containers. Anything else (os.system, builtins.eval, a RecordListener that
# would open a file) is refused on load. An allow-list narrows what a crafted file can do; it is not a
# sandbox: resume only from records you trust as you trust your configs.
_ALLOWED: dict[str, frozenset[str]] = {
    "builtins": frozenset(
        {"set", "frozenset", "dict", "list", "tuple", "float", "int", "complex", "bool", "str", "bytes",
         "bytearray", "slice", "range", "object"}
    ),
    "collections": frozenset({"Counter", "OrderedDict", "deque"}),
    "copyreg": frozenset({"_reconstructor"}),
    "coordinator.checkpoint": frozenset({"Checkpoint"}),
    "coordinator.cmaes": frozenset({"CmaEs", "IntoBounds"}),
    "coordinator.engine": frozenset({"Engine", "Individual"}),
    "coordinator.leancma": frozenset({"LeanCma"}),
    "coordinator.events": frozenset({"Best", "EvalRequest", "Stats"}),
    "coordinator.stats": frozenset({"CoordinatorStats"}),
    "coordinator.operators": frozenset({"Ranges"}),
    "farm.config": frozenset({"CmaesConfig", "EngineConfig"}),
    "farm.genome": frozenset({"GeneBounds", "Genome", "GenomeKind"}),
    "farm.task": frozenset({"ChannelSpec"}),
    "farm.termination": frozenset({"Cut", "ErrorProfile", "ExitPenalty"}),
    "numpy": frozenset({"dtype", "ndarray"}),
    "numpy.linalg": frozenset({"eigh"}),  # cma keeps the function it decomposes with
    "numpy.random._mt19937": frozenset({"MT19937"}),
    "numpy.random._pcg64": frozenset({"PCG64"}),
    "numpy.random._pickle": frozenset({"__bit_generator_ctor", "__generator_ctor", "__randomstate_ctor"}),
    "numpy.random.bit_generator": frozenset({"SeedSequence", "__pyx_unpickle_SeedSequence"}),
}  # fmt: skip
for _numpy_core in ("numpy.core", "numpy._core"):  # the name changed in NumPy 2
    _ALLOWED[f"{_numpy_core}.multiarray"] = frozenset({"_reconstruct", "scalar"})
    _ALLOWED[f"{_numpy_core}.numeric"] = frozenset({"_frombuffer"})
_CMA_FUNCTIONS = frozenset({"_cc_from_c1", "_pass", "is_feasible"})


def _random_method(obj: Any, name: str) -> Any:
    """pickle's getattr, for the one use the optimisers have: cma keeps ``RandomState.randn``."""
    if isinstance(obj, np.random.RandomState | np.random.Generator) and not name.startswith("_"):
        return getattr(obj, name)
    raise CheckpointError(f"the checkpoint asks for attribute {name!r} of a {type(obj).__name__}")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the text says why."""


@dataclass(frozen=True)
class Checkpoint:
    run_id: str
    task_hash: str
    settings: str  # the optimiser's settings as recorded (engine, cmaes, optimizer, seed): must match
    elapsed: float  # s of the run's time at the checkpoint
    messages: int  # messages the record held: a resumed record starts with exactly these
    engine: Any  # the optimiser (coordinator.optimizer.AskTell), without its listeners
    farm: dict[str, Any]  # the coordinator's counters
    recorder: dict[str, Any]  # the recorder's counters


# Classes that moved since a checkpoint was taken: (module, name) then -> (module, name) now. A
# checkpoint names each class by its module path, so every move of a pickled class adds a line here.
_MOVED: dict[tuple[str, str], tuple[str, str]] = {
    ("coordinator.farm", "FarmStats"): ("coordinator.stats", "CoordinatorStats"),  # issue 21's layout
    ("coordinator.engine", "Best"): ("coordinator.events", "Best"),
    ("coordinator.engine", "EvalRequest"): ("coordinator.events", "EvalRequest"),
    ("coordinator.engine", "Stats"): ("coordinator.events", "Stats"),
    ("farm.task", "ExitPenalty"): ("farm.termination", "ExitPenalty"),
}


class _Unpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        module, name = _MOVED.get((module, name), (module, name))
        if module == "builtins" and name == "getattr":
            return _random_method
        if name in _ALLOWED.get(module, ()):
            return super().find_class(module, name)
        if module.startswith("cma."):
            found = super().find_class(module, name)
            if isinstance(found, type) or name in _CMA_FUNCTIONS:
                return found
        raise CheckpointError(f"the checkpoint holds {module}.{name}, which a checkpoint may not contain")


def state_body(cp: Checkpoint) -> bytes:
    """The compressed state; how many messages it covers is added where the record is written
    (record/schemas.py, ``seal_checkpoint``: a recorder on another host knows that count, the
    coordinator does not)."""
    return zstandard.ZstdCompressor(level=3).compress(pickle.dumps(cp, protocol=pickle.HIGHEST_PROTOCOL))


def encode(cp: Checkpoint) -> bytes:
    return seal_checkpoint(state_body(cp), cp.messages)


def decode(data: bytes) -> Checkpoint:
    try:
        count, body = unseal_checkpoint(data)
    except ValueError as exc:
        raise CheckpointError(str(exc)) from None
    try:
        raw = zstandard.ZstdDecompressor().decompress(body)
        cp = _Unpickler(io.BytesIO(raw)).load()
    except CheckpointError:
        raise
    except Exception as exc:  # a well-hashed but unreadable state: an incompatible build
        raise CheckpointError(f"the checkpoint cannot be read by this build: {exc!r}") from None
    if not isinstance(cp, Checkpoint):
        raise CheckpointError(f"the checkpoint holds a {type(cp).__name__}, not a checkpoint")
    return cp if count is None else dataclasses.replace(cp, messages=count)


def take(
    run_id: str,
    cfg: FarmConfig,
    engine: Any,
    elapsed: float,
    recorder: dict[str, Any],
    farm: dict[str, Any] | None = None,
) -> bytes:
    """A checkpoint of ``engine`` (and the coordinator's ``farm`` counters), as a :func:`state_body`
    for the record's writer to seal (record/schemas.py)."""
    return state_body(
        Checkpoint(
            run_id=run_id,
            task_hash=cfg.task.content_hash(),
            settings=settings_of(cfg),
            elapsed=elapsed,
            messages=-1,  # sealed in by the writer
            engine=engine,
            farm=farm or {},
            recorder=recorder,
        )
    )


def settings_of(cfg: FarmConfig) -> str:
    """What a resumed optimiser must have been made with: a checkpoint of another config is refused."""
    return json.dumps(
        {
            "optimizer": cfg.run.optimizer.value,
            "genome": cfg.run.genome.value,
            "seed": cfg.run.seed,
            "engine": cfg.engine.__dict__,
            "cmaes": cfg.cmaes.__dict__,
        },
        sort_keys=True,
    )


def _with_defaults(settings: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint's settings with the keys its build did not have yet at their defaults: a key added
    later (issue 13's step sizes, say) is what that build did, so such a checkpoint still resumes."""
    for section, defaults in (("engine", EngineConfig()), ("cmaes", CmaesConfig())):
        if isinstance(settings.get(section), dict):
            settings[section] = {**json.loads(json.dumps(defaults.__dict__)), **settings[section]}
    return settings


def check_matches(cp: Checkpoint, cfg: FarmConfig, where: str) -> None:
    """Refuse a checkpoint that was not taken under ``cfg`` (the task or the optimiser differ)."""
    if cp.task_hash != cfg.task.content_hash():
        raise CheckpointError(
            f"{where}: the checkpoint's task (hash {cp.task_hash}) is not the configuration's "
            f"({cfg.task.content_hash()}); resume with the run's own configuration"
        )
    theirs, ours = _with_defaults(json.loads(cp.settings)), json.loads(settings_of(cfg))
    if theirs != ours:
        diff = sorted(
            f"{section}.{key}"
            for section in ours
            for key in (ours[section] if isinstance(ours[section], dict) else [""])
            if (theirs.get(section, {}).get(key) if key else theirs.get(section))
            != (ours[section].get(key) if key else ours[section])
        )
        raise CheckpointError(f"{where}: the checkpoint was taken with other settings ({', '.join(diff)})")


def last_in(path: Path) -> tuple[Checkpoint, Scan]:
    """The newest intact checkpoint in a run's file (complete, or left by a killed coordinator), and
    everything readable in the file."""
    s = scan(path)
    found = [(n, a) for n, a in s.attachments if a.name == CHECKPOINT_ATTACHMENT]
    if not found:
        why = f"; reading stopped at {s.problem}" if s.problem else ""
        raise CheckpointError(
            f"{path} holds no checkpoint (recorded by a build without them, or ended before the first){why}"
        )
    problems = []
    for n, attachment in reversed(found):
        try:
            cp = decode(attachment.data)
        except CheckpointError as exc:
            problems.append(str(exc))
            continue
        if cp.messages != n:
            problems.append(f"the checkpoint covers {cp.messages} messages but follows {n} in the file")
            continue
        return cp, s
    raise CheckpointError(f"{path}: none of its {len(found)} checkpoints can be used: {problems[0]}")
