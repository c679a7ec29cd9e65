"""The coordinator's no-op capacity of several builds of this repository, one after another in one run.

    python benchmarks/capacity_by_build.py 522eb11 9f298a8 HEAD [--evaluations 40000]

Each commit is checked out in a git worktree (under the system's temp folder, removed after) and
measured with its own benchmark code: the ``farm_rate`` of its ``benchmarks/throughput.py`` (or
``farm.py`` there, its name before) with workers that answer at once (``--fake-eval-time 0``),
population 4,000, one and then two worker processes, the worktree first on ``PYTHONPATH`` so that
the coordinator and its workers run that build. This machine's speed moves between minutes: compare
the builds of one run only, and put the same build first and last to see the drift.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# run inside the worktree: the capacity section of that build's own benchmark
MEASURE = """
import importlib.util, os, sys
tree = os.getcwd()
sys.path.insert(0, tree)
name = "throughput" if os.path.exists("benchmarks/throughput.py") else "farm"
spec = importlib.util.spec_from_file_location("capacity_bench", f"{tree}/benchmarks/{name}.py")
bench = importlib.util.module_from_spec(spec)
sys.modules["capacity_bench"] = bench
spec.loader.exec_module(bench)


def stop(workers):  # early builds' benchmark stopped its workers with a helper of another shape
    for w in workers:
        proc = getattr(w, "proc", w)
        proc.terminate()
        try:
            proc.wait(5)
        except Exception:
            proc.kill()


if hasattr(bench, "stop_workers"):
    bench.stop_workers = stop
n = int(sys.argv[1])
rates = []
for procs in (1, 2):
    cfg = bench.config(population=4000, evaluations=n)
    rate, _ = bench.farm_rate(cfg, procs, ["--fake-eval-time", "0"], skip=n // 10)
    rates.append(rate)
print("RATES", *(f"{r:.0f}" for r in rates))
"""


def measure(commit: str, evaluations: int, timeout: float) -> tuple[str, str]:
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "tree"
        subprocess.run(["git", "worktree", "add", "-q", "--detach", str(tree), commit], cwd=ROOT, check=True)
        try:
            env = os.environ | {"PYTHONPATH": str(tree)}
            # a session of its own, so that a build whose workers outlive their run is ended whole
            done = subprocess.run(
                [sys.executable, "-c", MEASURE, str(evaluations)],
                cwd=tree, env=env, capture_output=True, text=True, timeout=timeout, start_new_session=True,
            )  # fmt: skip
            line = next((x for x in done.stdout.splitlines() if x.startswith("RATES")), None)
            if line is None:
                return "failed", (done.stderr.strip().splitlines() or ["no output"])[-1]
            one, two = line.split()[1:]
            return one, two
        except subprocess.TimeoutExpired:
            return "timed out", ""
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, check=False)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("commits", nargs="+", help="commits to measure, in this order")
    ap.add_argument("--evaluations", type=int, default=40_000)
    ap.add_argument("--timeout", type=float, default=300.0, help="s a build may take")
    args = ap.parse_args()
    command = "python benchmarks/capacity_by_build.py"
    print(f"\nNo-op capacity by build, {args.evaluations} evaluations (`{command}`)\n")
    print("| build | subject | 1 worker process | 2 worker processes |")
    print("|---|---|---|---|")
    for commit in args.commits:
        subject = subprocess.run(
            ["git", "log", "-1", "--format=%h %s", commit],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        sha, _, title = subject.partition(" ")
        one, two = measure(commit, args.evaluations, args.timeout)
        print(f"| {sha} | {title[:70]} | {one} | {two} |", flush=True)


if __name__ == "__main__":
    main()
