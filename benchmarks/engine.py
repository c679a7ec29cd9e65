"""The engine's own cost per evaluation: ask + tell + selection + variation, no simulation.

    python benchmarks/engine.py [--tournaments 20000]

Population 600 (Table 1), results told in ask order with a trivial stand-in fitness (the genome's
length plus a seeded random number). The stand-in's own cost is measured separately and subtracted.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

# benchmarks/ holds files named like the packages (sim.py, farm.py); keep it off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

import numpy as np  # noqa: E402

from coordinator.engine import Engine  # noqa: E402
from farm.config import FarmConfig  # noqa: E402
from farm.genome import GenomeKind  # noqa: E402


def run(kind: GenomeKind, tournaments: int, adaptive: bool) -> tuple[float, int]:
    cfg = FarmConfig()
    engine_cfg = dataclasses.replace(
        cfg.engine, max_tournaments=tournaments, adaptive_rates=adaptive, adaptive_channel=adaptive
    )
    eng = Engine(engine_cfg, kind, cfg.task.bounds, cfg.task.channel.width, seed=1)
    noise = np.random.default_rng(0).random(4 * tournaments + 10_000).tolist()
    t0 = time.perf_counter()
    i = 0
    while not eng.done():
        for r in eng.ask(32):
            eng.tell(r.eval_id, len(r.genome) + noise[i], terminated=noise[i] < 0.5)
            i += 1
    return time.perf_counter() - t0, eng.stats.evaluations


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tournaments", type=int, default=20_000)
    args = ap.parse_args()
    print(f"\nEngine cost per evaluation, population 600, {args.tournaments} tournaments")
    print(f"| {'genome':<13} | {'adaptive':<8} | {'evaluations':>11} | {'us/eval':>8} |")
    print(f"|{'-' * 15}|{'-' * 10}|{'-' * 13}|{'-' * 10}|")
    for kind in GenomeKind:
        for adaptive in (False, True):
            elapsed, evals = run(kind, args.tournaments, adaptive)
            print(f"| {kind.value:<13} | {adaptive!s:<8} | {evals:>11} | {elapsed / evals * 1e6:>8.2f} |")


if __name__ == "__main__":
    main()
