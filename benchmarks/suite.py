"""What `make test` costs: its wall time on two processes, and the CPU of each test (its own and its
child processes'), so that the tests worth shortening are the ones at the top of the table.

    python benchmarks/suite.py [--top 15] [-- PYTEST ARGS]

It runs the suite as `make test` does (`pytest -q -n 2`), with a plugin of its own (``-p``) that
writes one line per test: CPU seconds in the test's xdist process and in the children it waited for,
and its wall time. A second table lists the longest tests by wall time with the cores their CPU kept
busy: the ones that wait (sleeps, timeouts, processes starting) rather than compute.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = "suite_cpu_plugin"
PLUGIN_SOURCE = """
import os, resource, time
import pytest

def _cpu():
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime, c.ru_utime + c.ru_stime

@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    before, start = _cpu(), time.perf_counter()
    yield
    after, wall = _cpu(), time.perf_counter() - start
    with open(os.environ["SUITE_CPU_FILE"], "a") as f:
        f.write(f"{after[0] - before[0]:.3f}\\t{after[1] - before[1]:.3f}\\t{wall:.3f}\\t{item.nodeid}\\n")
"""


def farm_processes() -> set[int]:
    """Pids of this machine's `python -m app` roles (a test that leaks one leaves it running)."""
    pattern = "-m app (worker|recorder|router|coordinator)"
    got = subprocess.run(["pgrep", "-f", "--", pattern], capture_output=True, text=True)
    return {int(p) for p in got.stdout.split()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--top", type=int, default=15, help="how many of the costliest tests to list")
    parser.add_argument("pytest_args", nargs="*", help="more pytest arguments (after --)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / f"{PLUGIN}.py").write_text(PLUGIN_SOURCE)
        out = Path(tmp) / "cpu.tsv"
        env = {**os.environ, "SUITE_CPU_FILE": str(out), "PYTHONPATH": tmp}
        cmd = [sys.executable, "-m", "pytest", "-q", "-n", "2", "-p", PLUGIN, *args.pytest_args]
        running = farm_processes()
        before = os.times()
        start = time.perf_counter()
        done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - start
        after = os.times()
        time.sleep(3.0)  # a role's own shutdown after its test, before it counts as left behind
        left = farm_processes() - running
        rows = [line.split("\t") for line in out.read_text().splitlines()] if out.exists() else []
    tail = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else done.stderr[-500:]
    tests = sorted(((float(a) + float(b), float(a), float(b), name) for a, b, _, name in rows), reverse=True)
    # a test that takes long for little CPU waits (sleeps, timeouts, processes starting): the cores
    # it leaves idle are what a third pytest process would fill, and what shortening its waits saves
    waits = sorted(((float(w), float(a) + float(b), name) for a, b, w, name in rows), reverse=True)
    total = sum(t[0] for t in tests)
    cpu = (after.children_user + after.children_system) - (before.children_user + before.children_system)
    print(f"\n`make test`'s suite on 2 processes (`python benchmarks/suite.py`): {tail}\n")
    print("| what | figure |\n|---|---|")
    print(f"| wall time | {wall:.0f} s (the standard: at most 300 s) |")
    print(f"| CPU of the whole run | {cpu:.0f} s, {cpu / wall:.2f} cores busy on average |")
    print(f"| CPU counted per test | {total:.0f} s over {len(tests)} tests |")
    print(f"| farm processes left running after it | {len(left)} {sorted(left) if left else ''} |")
    print(f"\nThe {args.top} costliest tests, CPU seconds:\n")
    print("| test | CPU s | in pytest | in its processes |\n|---|---|---|---|")
    for whole, own, children, name in tests[: args.top]:
        print(f"| {name} | {whole:.1f} | {own:.1f} | {children:.1f} |")
    print(f"\nThe {args.top} longest tests, wall seconds, and the cores their CPU kept busy:\n")
    print("| test | wall s | CPU s | cores busy |\n|---|---|---|---|")
    for w, c, name in waits[: args.top]:
        print(f"| {name} | {w:.1f} | {c:.1f} | {c / max(w, 1e-9):.2f} |")
    idle = sum(max(0.0, w - c) for w, c, _ in waits)
    print(
        f"\nWall time of the tests less their CPU, summed: {idle:.0f} s (time a test holds a pytest "
        "process while using less than a core)"
    )
    sys.exit(done.returncode)


if __name__ == "__main__":
    main()
