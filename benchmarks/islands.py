"""Islands against one coordinator: simulated workers (50 ms evaluations), the same total budget and
population per island, 1, 2 and 4 islands (docs/algorithm.md, "Islands").

    python benchmarks/islands.py [--quick] [--slots 100]
    python benchmarks/islands.py --convergence [--seeds 5] [--evaluations 12000]

Each run is `farm coordinator` with `[islands] count = n` (no record), and worker processes of 50
slots each that serve every island. Printed: evaluations per second of the whole run, the speed-up
against one worker slot's 20 a second, and each coordinator process's CPU per result (from its own
`done:` line), with the capacity that CPU projects for n islands on n cores.

With --convergence: whether islands help or hurt at equal evaluations. Real leg evaluations on two
local workers, the demo's settings (termination bound at the queue's median), the same total
population (100, split between the islands) and the same total budget, 1, 2 and 4 islands, several
seeds; the run's best is the best complete fitness of any island.
"""

from __future__ import annotations

import argparse
import re
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DONE = re.compile(r"done: (\d+) evaluations, \d+ tournaments in ([\d.]+) s .*CPU (\d+) µs per result")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def config(tmp: Path, islands: int, population: int, evaluations: int) -> Path:
    cfg = tmp / f"islands{islands}.toml"
    cfg.write_text(
        f"""[run]
name = "bench-islands"
seed = 1
genome = "instructions"

[channel]
enabled = false

[engine]
population = {population}
init_length_min = 5
init_length_max = 30
max_tournaments = 1000000000
max_evaluations = {evaluations // islands}

[islands]
count = {islands}
migration_interval = 200
migrants = 2
"""
    )
    return cfg


def run(tmp: Path, islands: int, slots: int, population: int, evaluations: int) -> tuple[float, list[int]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    farm = [sys.executable, "-m", "app"]
    cfg = config(tmp, islands, population, evaluations)
    parent = subprocess.Popen(
        [*farm, "coordinator", "--config", str(cfg), "--listen", endpoint, "--quiet"],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    per_process = 50
    workers = [
        subprocess.Popen(
            [
                *farm,
                "worker",
                "--connect",
                endpoint,
                "--procs",
                "1",
                "--fake-eval-time",
                "0.05",
                "--slots",
                str(min(per_process, slots - i)),
                "--quiet",
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for i in range(0, slots, per_process)
    ]
    out, _ = parent.communicate(timeout=900)
    for w in workers:
        w.terminate()
        w.wait(timeout=30)
    done = [DONE.search(line) for line in out.splitlines()]
    found = [m for m in done if m]
    if len(found) != islands:
        raise RuntimeError(f"expected {islands} islands' done lines, got:\n{out}")
    total = sum(int(m.group(1)) for m in found)
    wall = max(float(m.group(2)) for m in found)
    return total / wall, [int(m.group(3)) for m in found]


BEST = re.compile(r"best fitness ([\d.e+-]+|inf) \(complete")


def converge(tmp: Path, islands: int, seed: int, evaluations: int) -> float:
    text = (ROOT / "configs/demo.toml").read_text()
    text = text.replace("population = 100", f"population = {100 // islands}")
    text = text.replace("max_wall_time = 60         # s", f"max_evaluations = {evaluations // islands}")
    text = text.replace('output = "runs/{name}-{run}.mcap"   # a new file per run, never overwritten', "")
    text += f"\n[islands]\ncount = {islands}\nmigration_interval = 50\nmigrants = 1\n"
    cfg = tmp / f"converge-{islands}-{seed}.toml"
    cfg.write_text(text)
    done = subprocess.run(
        [sys.executable, "-m", "app", "coordinator", "--config", str(cfg), "--seed", str(seed),
         "--local-workers", "2", "--quiet"],
        stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=1200,
    )  # fmt: skip
    bests = [float(m.group(1)) for m in BEST.finditer(done.stdout)]
    if done.returncode != 0 or len(bests) != islands:
        raise RuntimeError(
            f"islands {islands}, seed {seed}: exit {done.returncode}\n{done.stdout}\n{done.stderr}"
        )
    return min(bests)


def convergence(seeds: int, evaluations: int) -> None:
    print(
        f"\nIslands at equal evaluations: {evaluations} leg evaluations, total population 100, {seeds} seeds"
    )
    print("| islands | population each | best fitness per seed | median | median mm RMS |")
    print("|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        results = {
            n: [converge(Path(tmp), n, seed, evaluations) for seed in range(1, seeds + 1)] for n in (1, 2, 4)
        }
    for n, bests in results.items():
        median = sorted(bests)[len(bests) // 2]
        rms = (median / 720) ** 0.5 * 1000
        each = ", ".join(f"{b:.3f}" for b in bests)
        print(f"| {n} | {100 // n} | {each} | {median:.3f} | {rms:.1f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--slots", type=int, default=100, help="simulated worker slots (50 per process)")
    ap.add_argument("--convergence", action="store_true", help="best fitness at equal evaluations instead")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--evaluations", type=int, default=12000)
    args = ap.parse_args()
    if args.convergence:
        convergence(args.seeds, args.evaluations)
        return
    evaluations = 2000 if args.quick else 12000
    population = 1000
    print(f"\nIslands: {args.slots} simulated 50 ms worker slots, {evaluations} evaluations in all")
    print(
        "| islands | evals/s | speed-up against one slot | coordinator CPU µs per result (each) "
        "| projected evals/s, one core per island |"
    )
    print("|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for islands in (1, 2, 4):
            rate, cpus = run(Path(tmp), islands, args.slots, population, evaluations)
            projected = sum(1e6 / c for c in cpus)
            each = ", ".join(str(c) for c in cpus)
            print(f"| {islands} | {rate:.0f} | {rate / 20:.0f} | {each} | {projected:,.0f} |")


if __name__ == "__main__":
    main()
