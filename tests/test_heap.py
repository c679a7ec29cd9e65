"""farm/heap.py: a process that keeps freed memory faults far less on buffers that come and go."""

import json
import subprocess
import sys

import pytest

CHURN = """
import json, resource, sys
from farm.heap import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "keep" else None
for _ in range(5):  # what a recorder does with a chunk: a buffer made, written, copied, let go
    chunk = bytearray(1 << 20)
    chunk[::4096] = b"x" * len(chunk[::4096])
    copy = bytes(chunk)
    del chunk, copy
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(200):
    chunk = bytearray(1 << 20)
    chunk[::4096] = b"x" * len(chunk[::4096])
    copy = bytes(chunk)
    del chunk, copy
print(json.dumps({"kept": kept, "faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before}))
"""


def _churn(mode: str) -> dict:
    done = subprocess.run([sys.executable, "-c", CHURN, mode], capture_output=True, text=True, check=True)
    return json.loads(done.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")
def test_a_process_that_keeps_freed_memory_does_not_fault_its_buffers_in_again():
    default, kept = _churn("default"), _churn("keep")
    assert kept["kept"] is True
    # 200 rounds of 2 MiB: with the defaults each round maps (or grows) and faults its pages again
    assert default["faults"] > 200 * 256, default
    assert kept["faults"] < default["faults"] / 10, (kept, default)
