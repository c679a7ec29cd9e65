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
if sys.argv[2:3] == ["profile"]:  # where the coordinator's time goes, one worker process, cProfile
    import cProfile, pstats
    profiler = cProfile.Profile()
    profiler.enable()
    bench.farm_rate(bench.config(population=4000, evaluations=n), 1, ["--fake-eval-time", "0"], skip=n // 10)
    profiler.disable()
    own = {}
    for (path, _, name), row in pstats.Stats(profiler).stats.items():
        key = f"{os.path.basename(path)}:{name}"
        own[key] = own.get(key, 0.0) + row[2]
    top = int(sys.argv[3]) if len(sys.argv) > 3 else 40
    for key, seconds in sorted(own.items(), key=lambda kv: -kv[1])[:top]:
        print("PROFILE", key, f"{seconds / n * 1e6:.2f}")
    print("PROFILE total", f"{sum(own.values()) / n * 1e6:.2f}")
    sys.exit(0)
rates = []
for procs in (1, 2):
    cfg = bench.config(population=4000, evaluations=n)
    rate, _ = bench.farm_rate(cfg, procs, ["--fake-eval-time", "0"], skip=n // 10)
    rates.append(rate)
print("RATES", *(f"{r:.0f}" for r in rates))
"""


def in_worktree(commit: str, args: list[str], timeout: float) -> str:
    """MEASURE's output for ``commit``, run in a worktree of it (removed after); "" if it timed out."""
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "tree"
        subprocess.run(["git", "worktree", "add", "-q", "--detach", str(tree), commit], cwd=ROOT, check=True)
        try:
            env = os.environ | {"PYTHONPATH": str(tree)}
            # a session of its own, so that a build whose workers outlive their run is ended whole
            done = subprocess.run(
                [sys.executable, "-c", MEASURE, *args],
                cwd=tree, env=env, capture_output=True, text=True, timeout=timeout, start_new_session=True,
            )  # fmt: skip
            return done.stdout + "\n".join(done.stderr.strip().splitlines()[-1:])
        except subprocess.TimeoutExpired:
            return ""
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, check=False)


def measure(commit: str, evaluations: int, timeout: float) -> tuple[str, str]:
    out = in_worktree(commit, [str(evaluations)], timeout)
    line = next((x for x in out.splitlines() if x.startswith("RATES")), None)
    if line is None:
        return ("timed out", "") if not out else ("failed", out.strip().splitlines()[-1])
    one, two = line.split()[1:]
    return one, two


def profile(commit: str, evaluations: int, timeout: float) -> dict[str, float]:
    """Each function's own time a result (µs) in the coordinator's process, cProfile, 1 worker process."""
    out = in_worktree(commit, [str(evaluations), "profile", "400"], timeout)
    rows = [x.removeprefix("PROFILE ").rsplit(" ", 1) for x in out.splitlines() if x.startswith("PROFILE ")]
    return {name: float(us) for name, us in rows}


def print_profiles(args: argparse.Namespace) -> None:
    """The functions whose own time a result changed most between the first build and each other."""
    first, *others = args.commits
    base = profile(first, args.evaluations, args.timeout)
    for commit in others:
        other = profile(commit, args.evaluations, args.timeout)
        what = "µs of the coordinator's own time a result (cProfile, 1 worker process)"
        print(f"\n{commit} against {first}, {what}")
        print(f"total {base.get('total', 0):.1f} -> {other.get('total', 0):.1f}\n")
        print(f"| function | {first} | {commit} | change |")
        print("|---|---|---|---|")
        keys = (set(base) | set(other)) - {"total"}
        change = {k: other.get(k, 0.0) - base.get(k, 0.0) for k in keys}
        for k in sorted(keys, key=lambda k: -abs(change[k]))[:15]:
            print(f"| {k} | {base.get(k, 0.0):.2f} | {other.get(k, 0.0):.2f} | {change[k]:+.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("commits", nargs="+", help="commits to measure, in this order")
    ap.add_argument("--evaluations", type=int, default=40_000)
    ap.add_argument("--timeout", type=float, default=300.0, help="s a build may take")
    ap.add_argument(
        "--profile",
        action="store_true",
        help="instead: the coordinator's own time a result by function (cProfile), against the first build",
    )
    args = ap.parse_args()
    if args.profile:
        print_profiles(args)
        return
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
