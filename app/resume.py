"""``farm coordinator --resume RUN.mcap``: go on with a run from its last checkpoint (issue 11).

The resumed segment is a new file that starts with every message the checkpoint covers and goes on
from there, so it holds the whole run, each evaluation once, and `farm inspect`, `farm report` and the
viewers read it as one run. Its run id is the first segment's with ``-r<k>``: workers that were
serving the crashed segment drop what they held for it (answers to dispatches nobody remembers) and
find the new one by themselves; ``farm worker --run ID`` follows the segments of ``ID``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from coordinator.checkpoint import Checkpoint, CheckpointError, check_matches, last_in
from coordinator.listener import RecordListener, output_path, record_to_file
from farm.bus import island_index, new_run_id
from farm.config import ConfigError, FarmConfig, config_of
from record.reader import Scan
from record.writer import McapOut

log = logging.getLogger("farm.coordinator")


@dataclass(frozen=True)
class Resumed:
    checkpoint: Checkpoint
    old: Scan
    cfg: FarmConfig
    run_id: str
    path: Path  # the new segment's file
    lineage: dict[str, str]  # run metadata linking it to the one before


def segment_run_id(first: str, segment: int) -> str:
    return f"{first}-r{segment}"


def prepare(resume: Path, cfg: FarmConfig | None, output: Path | None, overwrite: bool) -> Resumed:
    """Read ``resume``'s last intact checkpoint and decide the new segment (CheckpointError if the
    file or its checkpoint cannot be used, or ``cfg`` is not the run's configuration)."""
    if not resume.is_file():
        raise CheckpointError(f"{resume}: no such file")
    cp, old = last_in(resume)
    meta = {m.name: dict(m.metadata) for m in old.metadata}
    run = meta.get("run", {})
    if run.get("continues_at_batch"):  # its checkpoints count its own messages, not the run's
        raise CheckpointError(
            f"{resume} holds the run only from record batch {run['continues_at_batch']} (a recorder took "
            "over mid-run); resume from the file the run began in"
        )
    if run.get("run_id") != cp.run_id:
        raise CheckpointError(
            f"{resume}: the checkpoint is of run {cp.run_id!r}, the record of {run.get('run_id')!r}"
        )
    if cfg is None:
        try:
            cfg = config_of(meta)
        except ConfigError as exc:
            raise CheckpointError(f"{resume}: {exc}") from None
    check_matches(cp, cfg, str(resume))
    segment = int(run.get("segment", "0")) + 1
    first = run.get("first_run_id", cp.run_id)
    path = output if output is not None else resume.with_name(f"{resume.stem}-resume{segment}.mcap")
    if path.resolve() == resume.resolve():
        raise CheckpointError(f"{path}: the resumed segment cannot overwrite the record it resumes")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; choose another --output or pass --overwrite")
    lineage = {
        "first_run_id": first,
        "segment": str(segment),
        "resumed_from": str(resume),
        "resumed_from_run_id": cp.run_id,
        "resumed_at_elapsed": repr(cp.elapsed),
    }
    return Resumed(cp, old, cfg, segment_run_id(first, segment), path, lineage)


def target(
    cfg: FarmConfig, output: Path | None, resumed: Resumed | None, run_id: str | None = None
) -> tuple[FarmConfig, str, Path | None]:
    """(configuration, run id, record path) of a run: a new one (``run_id``: an island's, given),
    or the next segment of ``resumed``."""
    if resumed is not None:
        return resumed.cfg, resumed.run_id, resumed.path
    run_id = run_id or new_run_id()
    return cfg, run_id, output_path(cfg, output, run_id)


def island_of(resumed: Resumed) -> int | None:
    """The island a crashed segment was, so that it resumes as that island (its run id says)."""
    return island_index(resumed.run_id) if resumed.cfg.islands.count > 1 else None


def open_record(
    cfg: FarmConfig, path: Path, run_id: str, overwrite: bool, resumed: Resumed | None
) -> RecordListener:
    """The run's record listener, writing the file in this process; a resumed segment's starts with
    what its checkpoint covers."""
    listener = record_to_file(cfg, path, run_id, overwrite, resumed.lineage if resumed is not None else None)
    if resumed is not None:
        start_segment(listener, resumed)
    return listener


def start_segment(listener: RecordListener, resumed: Resumed) -> None:
    """The new file begins with what the checkpoint covers."""
    cp = resumed.checkpoint
    # a file written here starts from the scan made already; a recorder elsewhere reads the old file
    old = resumed.old if isinstance(listener.out, McapOut) else Path(resumed.lineage["resumed_from"])
    listener.out.resume_from(old, cp.messages)
    listener.resume_counters(cp.recorder)
    listener.flush()
    log.info(
        "resuming %s at %.1f s of run time: %d messages kept, %d evaluations done",
        cp.run_id,
        cp.elapsed,
        cp.messages,
        cp.engine.stats.evaluations,
    )


def checkpoints(
    listener: RecordListener, state: Callable[[dict[str, int]], bytes], every: float
) -> Callable[[object], None]:
    """A tick that attaches a checkpoint to the record every ``every`` seconds (0: never; the caller
    takes one at exit)."""
    last = time.monotonic()

    def tick(_: object) -> None:
        nonlocal last
        now = time.monotonic()
        if every > 0 and now - last >= every:
            last = now
            listener.checkpoint(state)

    return tick
