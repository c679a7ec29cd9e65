"""``make demo`` against the machine it runs on, side by side in one run.

    python benchmarks/demo.py [--seconds 60] [--save runs/demo-bench.json]

1. **Two cores' rate.** The demo's own evaluations (its task; complete runs with their trajectories,
   as a worker simulates them) one after another in this process, on one core; twice that is what two
   cores can do. A run's genomes do not all cost the same: a converged run's candidates simulate a
   fifth to a third faster than its first ones. So the rate is measured on 128 of the genomes the demo
   evaluated, spread over its record, right after it, and scaled to the machine's speed over the run
   by the demo's first CMA-ES candidates, measured before the farm runs and after it (this machine's
   speed moves between minutes; against these alone is the figure this benchmark printed before, also
   printed). That twice one core holds is measured too: the first candidates in two processes at once,
   on both cores (their sum is printed beside twice the one-core rate). The rate without trajectories
   (benchmarks/sim.py's) is printed beside it.
2. **The demo.** ``farm coordinator --config configs/demo.toml --local-workers 2`` as ``make demo`` runs
   it, for ``--seconds`` of run time: evaluations per second, against two cores' rate, and the extra
   simulations verification asked for (a check re-runs a result on another worker).
3. **Each process's CPU** per evaluation, read from /proc while the demo runs (coordinator, its
   recorder process, each worker), against a worker's CPU per simulation.
4. **The record.** Bytes on disk per evaluation, each channel's share (its messages' bytes before
   compression), and how long after the run's last result the file was complete; and each worker's
   time in the simulations it records (their wall times over the run's span): a share that a slower
   minute moves less than it moves a rate, so two builds' demos compare on it better.

``--compare-mix RECORD`` instead times the demo's first candidates against the genomes of a demo's
record, one evaluation of each in turn. ``--recorder-nice 0,19 [--rounds 3]`` instead runs demos
with the local recorder at each nice value in turn (LEGFARM_RECORDER_NICE, app/local_processes.py),
round after round, and prints each one's evaluations a second and their ratio to the first value's
in the same round.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import multiprocessing
import os
import re
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

# benchmarks/ holds files named like the packages (sim.py); keep it off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

from coordinator.optimizer import make_optimizer  # noqa: E402
from farm.codec import genome_from_json  # noqa: E402
from farm.config import FarmConfig, load_config  # noqa: E402
from farm.genome import Genome  # noqa: E402
from farm.wire import WireTrajectory  # noqa: E402
from record.reader import scan  # noqa: E402
from record.schemas import encode_wire_trajectory  # noqa: E402
from sim import evaluate  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "configs" / "demo.toml"
TICK = os.sysconf("SC_CLK_TCK")


def in_process_rate(
    seconds: float, trajectories: bool, config: Path = DEMO, genomes: list[Genome] | None = None
) -> float:
    """Evaluations a second on one core: ``genomes`` (by default the demo's first CMA-ES candidates)
    over and over."""
    cfg = load_config(config)
    if genomes is None:
        genomes = first_candidates(cfg)
    evaluate(cfg.task, genomes[0], record=trajectories, check=False)  # the world is built once
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        simulate(cfg, genomes[n % len(genomes)], n, trajectories)
        n += 1
    return n / (time.perf_counter() - t0)


def first_candidates(cfg: FarmConfig) -> list[Genome]:
    return [r.genome for r in make_optimizer(cfg).ask(64)]


def simulate(cfg: FarmConfig, genome: Genome, n: int, trajectories: bool = True) -> None:
    """One evaluation as a worker makes it: with ``trajectories``, the trajectory packed as it goes to
    the recorder."""
    r = evaluate(cfg.task, genome, record=trajectories, check=False)
    if trajectories:
        assert r.trajectory is not None
        encode_wire_trajectory(n, WireTrajectory.of(r.trajectory))


def _rate_in_child(args: tuple[float, str]) -> float:
    return in_process_rate(args[0], trajectories=True, config=Path(args[1]))


def two_process_rate(seconds: float, config: Path = DEMO) -> float:
    """Evaluations a second of two processes at once, each as :func:`in_process_rate` (summed)."""
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(2) as pool:
        return float(sum(pool.map(_rate_in_child, [(seconds, str(config))] * 2)))


def _cpu(pid: int) -> float:
    return _usage(pid)[0]


def _usage(pid: int) -> tuple[float, int]:
    """CPU seconds (user + system) and minor page faults of ``pid`` so far."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK, int(fields[7])


def _machine_busy() -> tuple[float, float]:
    """The whole machine's busy and idle CPU seconds so far, all cores (/proc/stat; iowait is idle)."""
    with open("/proc/stat") as f:
        fields = [int(x) for x in f.readline().split()[1:]]
    idle = fields[3] + fields[4]
    return (sum(fields[:8]) - idle) / TICK, idle / TICK


def _children(pid: int) -> dict[int, str]:
    """Every descendant of ``pid``, with its command line."""
    parent: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    parent[int(entry)] = int(f.read().rsplit(")", 1)[1].split()[1])
            except OSError:
                continue
    found: dict[int, str] = {}
    frontier = [pid]
    while frontier:
        p = frontier.pop()
        for child, ppid in parent.items():
            if ppid == p and child not in found:
                try:
                    found[child] = Path(f"/proc/{child}/cmdline").read_bytes().replace(b"\0", b" ").decode()
                except OSError:
                    continue
                frontier.append(child)
    return found


def _role(cmdline: str) -> str | None:
    for role in ("worker", "recorder"):
        if f" {role} " in cmdline:
            return role
    return None


def run_demo(
    seconds: float, out: Path, demo: Path = DEMO, env: dict[str, str] | None = None
) -> dict[str, object]:
    """The demo as make demo runs it (``env``: more of its environment), with its processes' CPU read
    while they live."""
    config = out.with_suffix(".toml")
    config.write_text(re.sub(r"max_wall_time = \d+", f"max_wall_time = {seconds:g}", demo.read_text()))
    record = out.with_suffix(".mcap")
    cmd = [sys.executable, "-m", "app", "coordinator", "--config", str(config), "--local-workers", "2",
           "-o", str(record), "--overwrite", "-q"]  # fmt: skip
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, **(env or {})},
    )
    cpu: dict[int, tuple[str, float]] = {}
    coordinator = 0.0
    # page faults from 5 s in (start-up's imports left out) to each process's last reading
    faults: dict[int, tuple[str, float, int, float, int]] = {}  # pid -> role, first/last time, faults
    started = time.monotonic()
    machine = _machine_busy()
    while proc.poll() is None:
        now = time.monotonic()
        roles = {pid: _role(cmdline) for pid, cmdline in _children(proc.pid).items()}
        for pid, role in [*roles.items(), (proc.pid, "coordinator")]:
            if role is None:
                continue
            with contextlib.suppress(OSError):  # it ended between the two reads
                used, faulted = _usage(pid)
                if role == "coordinator":
                    coordinator = used
                else:
                    cpu[pid] = (role, used)
                if now - started >= 5.0:
                    first = faults.get(pid, (role, now, faulted, now, faulted))
                    faults[pid] = (role, first[1], first[2], now, faulted)
        time.sleep(0.5)
    busy, idle = (b - a for a, b in zip(machine, _machine_busy(), strict=True))
    text = proc.stdout.read() if proc.stdout else ""
    done = re.search(r"done: (\d+) evaluations.* in ([\d.]+) s .*verified (\d+) of (\d+) checked", text)
    if proc.returncode != 0 or done is None:
        raise SystemExit(f"the demo failed (exit {proc.returncode}):\n{text}")
    evaluations, wall, checks = int(done.group(1)), float(done.group(2)), int(done.group(4))
    by_role: Counter[str] = Counter()
    for role, seconds_cpu in cpu.values():
        by_role[role] += seconds_cpu
    by_role["coordinator"] = coordinator
    fault_rate: Counter[str] = Counter()
    for role, t0, f0, t1, f1 in faults.values():
        fault_rate[role] += (f1 - f0) / (t1 - t0) if t1 > t0 else 0.0
    return {
        "evaluations": evaluations,
        "wall": wall,
        "checks": checks,
        "cpu": dict(by_role),
        "faults": dict(fault_rate),  # minor page faults a second, each role's processes together
        "workers": sum(1 for role, _ in cpu.values() if role == "worker"),
        "machine": {"busy": busy, "idle": idle},  # all cores, from the start to the end of the process
        "record": str(record),
        "best": re.search(r"best fitness ([\d.]+) \(complete evaluation; ([\d.]+) mm RMS", text).groups(),  # type: ignore[union-attr]
        "text": text,
    }


def where_the_cores_went(
    cpu: dict[str, float], machine: dict[str, float], per_sim_ms: float, one_core: float
) -> list[tuple[str, str]]:
    """The demo's share of two cores, and what took the rest: the coordinator's and the recorder's
    CPU, other CPU on the machine, and idle (workers waiting at a generation's end). The ceiling is
    the share the demo would have if its workers never waited: two cores less the coordinator's and
    the recorder's CPU, at the workers' own CPU per simulation."""
    total = machine["busy"] + machine["idle"]  # from the coordinator's start to its end: its set-up too
    ours = sum(cpu.values())
    shares = {
        "the workers": cpu.get("worker", 0.0) / total,
        "the coordinator": cpu.get("coordinator", 0.0) / total,
        "the recorder": cpu.get("recorder", 0.0) / total,
        "other processes": max(0.0, machine["busy"] - ours) / total,
        "idle": machine["idle"] / total,
    }
    overhead = shares["the coordinator"] + shares["the recorder"]  # of all cores
    cores = (os.cpu_count() or 2) * (1 - overhead)  # what the other two roles leave the workers
    ceiling = min(2.0, cores) / (per_sim_ms / 1e3) / (2 * one_core)  # two workers: two cores at most
    return [
        (
            "the machine's CPU over the demo's process lifetime (start-up included)",
            ", ".join(f"{what} {share:.1%}" for what, share in shares.items()),
        ),
        (
            "the ceiling: the demo against two cores if its workers never waited (two cores less the "
            "coordinator's and the recorder's CPU, at the workers' CPU per simulation)",
            f"{ceiling:.0%}",
        ),
    ]


def record_genomes(path: Path, n: int = 128, last: bool = False) -> list[Genome]:
    """``n`` genomes the demo evaluated, spread evenly over its record (``last``: its last ``n``): its
    own mix of work (a run that converges simulates its later, calmer candidates faster than its
    first ones)."""
    s = scan(path)
    topic = {cid: ch.topic for cid, ch in s.channels.items()}
    evaluations = [m for m in s.messages if topic[m.channel_id] == "/evaluation"]
    chosen = evaluations[-n:] if last else evaluations[:: max(1, len(evaluations) // n)][:n]
    return [genome_from_json(json.loads(m.data)["genome"]) for m in chosen]


def compare_mix(record: Path, seconds: float, config: Path = DEMO) -> None:
    """The demo's first candidates against the genomes its record holds (spread over it, and its last
    64), one evaluation of each in turn, so that the machine's speed moves all three alike."""
    cfg = load_config(config)
    sets = {
        "the demo's first CMA-ES candidates": first_candidates(cfg),
        "128 genomes spread over the record": record_genomes(record),
        "the record's last 64 genomes": record_genomes(record, 64, last=True),
    }
    times: dict[str, list[float]] = {k: [] for k in sets}
    evaluate(cfg.task, sets["the demo's first CMA-ES candidates"][0], record=True, check=False)
    n, end = 0, time.perf_counter() + seconds
    while time.perf_counter() < end:
        for what, genomes in sets.items():
            t0 = time.perf_counter()
            simulate(cfg, genomes[n % len(genomes)], n)
            times[what].append(time.perf_counter() - t0)
        n += 1
    print(f"\nOne evaluation with its trajectory, in turn (`benchmarks/demo.py --compare-mix {record}`)\n")
    print("| genomes | evaluations | median | mean |\n|---|---|---|---|")
    for what, ts in times.items():
        ts.sort()
        print(f"| {what} | {len(ts)} | {ts[len(ts) // 2] * 1e3:.3f} ms | {sum(ts) / len(ts) * 1e3:.3f} ms |")


def record_costs(path: Path) -> dict[str, object]:
    s = scan(path)
    topic = {cid: ch.topic for cid, ch in s.channels.items()}
    size: Counter[str] = Counter()
    evaluations = []
    simulating: Counter[str] = Counter()  # each worker's evaluations' wall time (its own clock)
    span = [math.inf, 0.0]  # the first dispatch, the last result
    for m in s.messages:
        t = topic.get(m.channel_id, "?")
        size[t] += len(m.data)
        if t == "/evaluation":
            evaluations.append(m.log_time)
            r = json.loads(m.data)
            if not r["cached"]:
                simulating[r["worker"]] += r["wall_time"]
                span = [min(span[0], r["dispatched_at"]), max(span[1], r["received_at"])]
    summary = next((m.metadata for m in s.metadata if m.name == "summary"), {})
    return {
        "bytes": path.stat().st_size,
        "evaluations": len(evaluations),
        "queries": int(summary.get("queries", 0)),  # 0: a build whose summary did not count them
        "by_channel": dict(size),
        # of the run's span, the share each worker spent in the simulations the record holds: less noisy
        # than a rate between runs (a slower machine slows the simulations too); checks are not in it
        "simulating": sorted((w / (span[1] - span[0]) for w in simulating.values()), reverse=True)
        if simulating and span[1] > span[0]
        else [],
        "last_result": max(evaluations) / 1e9 if evaluations else 0.0,
        "complete_after": path.stat().st_mtime - max(evaluations) / 1e9 if evaluations else float("nan"),
    }


def compare_recorder_nice(values: list[int], seconds: float, rounds: int) -> None:
    """The demo with its local recorder at each nice value in turn, ``rounds`` times (interleaved)."""
    from app.local_processes import RECORDER_NICE_ENV

    rates: dict[int, list[float]] = {v: [] for v in values}
    rows = []
    for r in range(rounds):
        for v in values:
            with tempfile.TemporaryDirectory() as tmp:
                demo = run_demo(seconds, Path(tmp) / "demo", env={RECORDER_NICE_ENV: str(v)})
                rec = record_costs(Path(str(demo["record"])))
            n, wall = int(demo["evaluations"]), float(demo["wall"])  # type: ignore[arg-type]
            cpu: dict[str, float] = demo["cpu"]  # type: ignore[assignment]
            rates[v].append(n / wall)
            rows.append(
                f"| {r + 1} | {v} | {n / wall:.0f} | {cpu.get('recorder', 0.0) / n * 1e3:.3f} | "
                f"{float(rec['complete_after']):.1f} s |"  # type: ignore[arg-type]
            )
    print(
        f"\nthe local recorder's nice value, {seconds:g}-s demos "
        "(`python benchmarks/demo.py --recorder-nice`)\n"
    )
    print(
        "| round | nice | evaluations/s | recorder CPU, ms an evaluation "
        "| file complete after the last result |"
    )
    print("|---|---|---|---|---|")
    print("\n".join(rows))
    base = values[0]
    for v in values[1:]:
        ratios = [a / b for a, b in zip(rates[v], rates[base], strict=True)]
        print(f"\nnice {v} against nice {base}, round by round: " + ", ".join(f"{x:.3f}x" for x in ratios))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="the demo's run time")
    ap.add_argument("--rate-seconds", type=float, default=15.0, help="each in-process measurement")
    ap.add_argument("--save", type=Path, help="the figures as JSON")
    ap.add_argument("--config", type=Path, default=DEMO, help="another demo configuration (an experiment)")
    ap.add_argument(
        "--recorder-nice",
        help="instead: demos with the local recorder at these nice values in turn (say 0,19), --rounds times",
    )
    ap.add_argument("--rounds", type=int, default=3, help="with --recorder-nice: rounds of them")
    ap.add_argument(
        "--compare-mix",
        type=Path,
        metavar="RECORD",
        help="instead: the first candidates' cost against a demo record's genomes, in turn (--rate-seconds)",
    )
    args = ap.parse_args()
    if args.compare_mix:
        compare_mix(args.compare_mix, args.rate_seconds, args.config)
        return
    if args.recorder_nice:
        compare_recorder_nice([int(v) for v in args.recorder_nice.split(",")], args.seconds, args.rounds)
        return
    before = in_process_rate(args.rate_seconds, trajectories=True, config=args.config)
    bare = in_process_rate(args.rate_seconds / 2, trajectories=False, config=args.config)
    both = two_process_rate(args.rate_seconds, config=args.config)
    with tempfile.TemporaryDirectory() as tmp:
        demo = run_demo(args.seconds, Path(tmp) / "demo", args.config)
        rec = record_costs(Path(str(demo["record"])))
        mix = record_genomes(Path(str(demo["record"])))
    own = in_process_rate(args.rate_seconds, trajectories=True, config=args.config, genomes=mix)
    after = in_process_rate(args.rate_seconds, trajectories=True, config=args.config)
    first = (before + after) / 2
    one_core = own * first / after  # the demo's own mix, at the machine's speed over the whole run
    n, wall = int(demo["evaluations"]), float(demo["wall"])  # type: ignore[arg-type]
    rate = n / wall
    cpu: dict[str, float] = demo["cpu"]  # type: ignore[assignment]
    simulations = n + int(demo["checks"])  # type: ignore[arg-type]
    per_sim = cpu.get("worker", 0.0) / simulations * 1e3
    rows = [
        (
            "one core, in process, with trajectories, the demo's first candidates (before, after)",
            f"{before:.0f}, {after:.0f} evaluations/s",
        ),
        ("one core, in process, without trajectories", f"{bare:.0f} evaluations/s"),
        (
            "two processes at once, in process, with trajectories",
            f"{both:.0f} evaluations/s ({both / (before + after):.2f}x twice the one-core rate)",
        ),
        (
            f"one core, in process, with trajectories, {len(mix)} of the demo's own evaluations spread "
            "over its record (right after it; scaled by the first candidates' before/after mean)",
            f"{own:.0f} evaluations/s ({one_core:.0f} scaled)",
        ),
        ("the demo", f"{n} evaluations in {wall:.1f} s: {rate:.0f}/s"),
        ("**the demo against two cores** (its own evaluations' rate)", f"**{rate / (2 * one_core):.0%}**"),
        (
            "the demo against twice the first candidates' rate (this benchmark's figure before "
            "2026-12-25's fifteenth session)",
            f"{rate / (2 * first):.0%}",
        ),
    ]
    # the reference is only as good as the machine was steady while it was measured
    moved = abs(before - after) / max(before, after) > 0.15 or abs(both / (before + after) - 1) > 0.15
    if moved:
        rows.append(
            (
                "**the reference moved** (one core before and after, or two processes against twice "
                "one core, apart by more than 15 %): the share above is no result",
                f"against the two processes at once: {rate / both:.0%}",
            )
        )
    rows += [
        (
            "verification's extra simulations",
            f"{demo['checks']} ({simulations / n - 1:.1%} of the evaluations)",
        ),
        ("a worker's CPU per simulation", f"{per_sim:.2f} ms"),
    ]
    if rec["simulating"]:
        shares = ", ".join(f"{x:.1%}" for x in rec["simulating"])  # type: ignore[attr-defined]
        rows.append(("the workers' time in the recorded simulations (each; checks not counted)", shares))
    if rec["queries"]:
        queries = int(rec["queries"])  # type: ignore[call-overload]
        rows.append(("the workers' requests (results they carried, each)", f"{queries} ({n / queries:.1f})"))
    for role in ("coordinator", "recorder"):
        ms = cpu.get(role, 0.0) / n * 1e3
        rows.append(
            (f"the {role}'s CPU per evaluation", f"{ms:.3f} ms ({ms / per_sim:.1%} of a simulation's)")
        )
    rows += where_the_cores_went(cpu, demo["machine"], per_sim, one_core)  # type: ignore[arg-type]
    faults: dict[str, float] = demo["faults"]  # type: ignore[assignment]
    workers = max(1, int(demo["workers"]))  # type: ignore[call-overload]
    rows.append(
        (
            "minor page faults a second, from 5 s in: the coordinator, the recorder, a worker",
            f"{faults.get('coordinator', 0):,.0f}, {faults.get('recorder', 0):,.0f}, "
            f"{faults.get('worker', 0) / workers:,.0f}",
        )
    )
    size: dict[str, int] = rec["by_channel"]  # type: ignore[assignment]
    on_disk = int(rec["bytes"])  # type: ignore[call-overload]
    rows.append(("the record on disk", f"{on_disk / n / 1e3:.2f} KB per evaluation ({on_disk / 1e6:.1f} MB)"))
    total = sum(size.values())
    for t, b in sorted(size.items(), key=lambda kv: -kv[1])[:5]:
        rows.append((f"{t}, before compression", f"{b / n / 1e3:.2f} KB per evaluation ({b / total:.0%})"))
    rows.append(("the file complete after the last result", f"{float(rec['complete_after']):.1f} s"))  # type: ignore[arg-type]
    best, mm = demo["best"]  # type: ignore[misc]
    rows.append(("the demo's best", f"{best} ({mm} mm RMS) after {n} evaluations"))
    print(f"\nmake demo against two cores, {args.seconds:g} s of run time (`python benchmarks/demo.py`)\n")
    print("| what | figure |\n|---|---|")
    for what, figure in rows:
        print(f"| {what} | {figure} |")
    if args.save:
        args.save.parent.mkdir(parents=True, exist_ok=True)
        kept = {k: v for k, v in demo.items() if k != "text"}
        figures = {
            "one_core": [before, after],
            "own_mix": own,
            "bare": bare,
            "two_processes": both,
            "demo": kept,
            "record": rec,
        }
        args.save.write_text(json.dumps(figures, indent=1))


if __name__ == "__main__":
    main()
