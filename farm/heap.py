"""glibc's malloc in a process that allocates and frees large buffers all the time: keep what it frees.

The recorder turns every trajectory message (about 100 KB: a worker's puts), every chunk (1 MiB, its
copy and its compressed form) into buffers that live for a moment. With glibc's defaults the top of
the heap is handed back to the kernel as soon as 128 KB of it is free (and an arena's heap shrunk),
so the next buffer faults its pages in again: 5,000 page faults a second in a MuJoCo demo's
recorder, against about 220 with the heap kept (`python benchmarks/demo.py`, the recorder's faults
row; docs/benchmarks.md). Kept, the heap stays at the run's peak, a few tens of MB.
"""

from __future__ import annotations

import ctypes
import logging

log = logging.getLogger("farm.heap")

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
M_MMAP_THRESHOLD = -3
TRIM_THRESHOLD = 256 << 20  # free memory at the heap's top kept, up to this
MMAP_THRESHOLD = 16 << 20  # allocations below this come from the heap, not a mapping of their own


def keep_freed_memory() -> bool:
    """Tell glibc's malloc to keep freed memory for the next allocation (this process, from now on).
    False where the C library has no ``mallopt`` (macOS) or refuses the values; the process then
    runs as before."""
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        log.debug("no mallopt in this C library: freed memory goes back as the C library decides")
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok = bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD)) and bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD))
    if not ok:
        log.debug("mallopt refused the thresholds: freed memory goes back as the C library decides")
    return ok
