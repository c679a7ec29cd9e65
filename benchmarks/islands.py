"""Islands against one coordinator: simulated workers (50 ms evaluations), the same total budget and
population per island, 1, 2 and 4 islands (docs/algorithm.md, "Islands").

    python benchmarks/islands.py [--quick] [--slots 100]

Each run is `farm coordinator` with `[islands] count = n` (no record), and worker processes of 50
slots each that serve every island. Printed: evaluations per second of the whole run, the speed-up
against one worker slot's 20 a second, and each coordinator process's CPU per result (from its own
`done:` line), with the capacity that CPU projects for n islands on n cores.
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
    farm = [sys.executable, "-m", "farm"]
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
                "--exit-after-run",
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--slots", type=int, default=100, help="simulated worker slots (50 per process)")
    args = ap.parse_args()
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
