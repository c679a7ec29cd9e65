"""Python's cycle collector during a farm role's loop: seldom, and never over what set-up made.

A coordinator holds a large, long-lived heap (every individual, its genome, the queue, the cache) and
makes dozens of short-lived objects per result. With CPython's default threshold (a young-generation
collection every 700 net allocations) its full collections walked the whole heap: 10.6 us a result of
the coordinator's thread with the recorder feed on, 3.3 us without, against 1.0 and 0.7 with this
setting (`python benchmarks/throughput.py --only 7`, its collector column; docs/benchmarks.md).
Nothing in the farm depends on cycles being freed soon: the loops make few, and they are collected all
the same, only less often.
"""

from __future__ import annotations

import contextlib
import gc
from collections.abc import Iterator

# net allocations between young-generation collections (CPython's default is 700); the older
# generations keep their default ratios, so a full collection still comes, 70 times more seldom
YOUNG_THRESHOLD = 50_000


@contextlib.contextmanager
def seldom_collected() -> Iterator[None]:
    """For the duration: what exists now is frozen out of every collection (``gc.freeze``), and the
    young generation is collected every :data:`YOUNG_THRESHOLD` allocations. Restored after."""
    before = gc.get_threshold()
    gc.freeze()
    gc.set_threshold(max(before[0], YOUNG_THRESHOLD), *before[1:])
    try:
        yield
    finally:
        gc.set_threshold(*before)
        gc.unfreeze()
