"""The record's two commonest messages, /evaluation and /tournament, made from compact items.

The coordinator's listener (coordinator/listener.py) describes each evaluation and tournament as a
flat list of plain values, and the writer turns the list into the message with the functions here:
in the coordinator's process for a file it writes itself, in ``farm recorder`` for the feed
(record/feed.py). The feed packs a list in C (msgpack), where a message's map, its genome as JSON
numbers and its JSON encoding took about half of the listener's 16 to 18 µs a result, more for long
genomes (issue 25: the feed's cost to the coordinator). One function makes each message either
way, so the two records are the same bytes (tests/test_record_messages.py).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from farm.codec import genome_to_json
from farm.genome import Genome, GenomeError, GenomeKind
from farm.termination import Cut

JOINTS_DTYPE = np.dtype("<i8")  # a genome's joint indices in an item
VALUES_DTYPE = np.dtype("<f8")  # its gene table, row by row: float64 keeps it lossless
_COMPLETE = Cut.COMPLETE.value


class ItemError(ValueError):
    """A compact item that does not make its message."""


# An evaluation item, in order (coordinator/listener.py makes it):
EVALUATION_FIELDS = (
    "eval_id",
    "individual",
    "attempt",
    "worker",
    "fitness",
    "error",
    "full_run",
    "cut",  # Cut's value
    "steps",
    "channel_width",
    "wall_time",
    "dispatched_at",
    "received_at",
    "cached_from",  # None unless the engine reused another evaluation's result
    "genome_kind",
    "genome_joints",  # bytes of JOINTS_DTYPE
    "genome_columns",
    "genome_values",  # bytes of VALUES_DTYPE, row-major
    "bound",  # None where there was none (infinite)
    "terminated_at",  # None for a complete run
    "records_k",
    "records_d2",
    "records_e",
    "platform",  # "" where the worker gave none
    "checked",  # None unless verification held the result (coordinator/verify.py)
    "verified_by",
)
_EVALUATION_LENGTH = len(EVALUATION_FIELDS)


def evaluation_message(item: list[Any] | tuple[Any, ...]) -> dict[str, Any]:
    """The /evaluation message of an evaluation item (EVALUATION_FIELDS); its keys in the order the
    record has always had them."""
    if len(item) != _EVALUATION_LENGTH:
        raise ItemError(f"an evaluation item has {_EVALUATION_LENGTH} fields, not {len(item)}")
    (
        eval_id, individual, attempt, worker, fitness, error, full_run, cut, steps, width, wall, sent,
        received, cached_from, kind, joints, columns, values, bound, terminated_at, records_k,
        records_d2, records_e, platform, checked, verified_by,
    ) = item  # fmt: skip
    if not isinstance(joints, bytes) or not isinstance(values, bytes):
        raise ItemError("an evaluation item's genome must be its arrays' bytes")
    try:  # the genome's recorded form is farm.codec's, made from the arrays the listener sent
        genome = Genome(
            GenomeKind(kind),
            np.frombuffer(joints, JOINTS_DTYPE),
            np.frombuffer(values, VALUES_DTYPE).reshape(-1, columns),
        )
    except (GenomeError, ValueError, TypeError) as exc:
        raise ItemError(f"an evaluation item's genome does not fit its kind: {exc}") from None
    record: dict[str, Any] = {
        "eval_id": eval_id,
        "individual": individual,
        "attempt": attempt,
        "worker": worker,
        "fitness": fitness,
        "error": error,
        "full_run": full_run,  # asked to run to the end, past channel and bound
        "terminated": cut != _COMPLETE,
        "cut": cut,
        "steps": steps,
        "channel_width": width,
        "wall_time": wall,
        "dispatched_at": sent,
        "received_at": received,
        "cached": cached_from is not None,
        "genes": len(genome),
        "genome": genome_to_json(genome),
    }
    if bound is not None:
        record["bound"] = bound
    if terminated_at is not None:
        record["terminated_at"] = terminated_at
    if fitness > 0:  # plots read it: the viewers have no log scale
        record["log10_fitness"] = math.log10(fitness)
    # the rest of the profile, so that the result can be told to an engine again (farm rerun)
    record["records_k"] = list(records_k)
    record["records_d2"] = list(records_d2)
    record["records_e"] = list(records_e)
    if cached_from is not None:
        record["cached_from"] = cached_from
    if platform:
        record["platform"] = platform
    if checked is not None:  # held until other workers evaluated it again
        record["checked"] = checked
        record["verified_by"] = verified_by  # empty: nobody else came in time, unverified
    return record


def tournament_message(item: list[Any] | tuple[Any, ...]) -> dict[str, Any]:
    """The /tournament message of a tournament item: (number, participants, parents, replaced,
    offspring)."""
    if len(item) != 5:
        raise ItemError(f"a tournament item has 5 fields, not {len(item)}")
    number, participants, parents, replaced, offspring = item
    return {
        "number": number,
        "participants": list(participants),
        "parents": list(parents),
        "replaced": list(replaced),
        "offspring": list(offspring),
    }


# the topics whose messages the writers make from items
MESSAGE_OF_ITEM: dict[str, Callable[[list[Any] | tuple[Any, ...]], dict[str, Any]]] = {
    "/evaluation": evaluation_message,
    "/tournament": tournament_message,
}
