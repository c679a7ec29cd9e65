"""The engine's own cost per result: ask + tell + selection + variation + scoring, no simulation.

    python benchmarks/engine.py [--tournaments 20000]
    python benchmarks/engine.py --populations 600,10000 --tournaments 8000   # steady state, by population

Population 600 (Table 1), results told in ask order with a trivial stand-in: the genome's length plus
a seeded random number as its error, and half of the results cut by the channel in force (so that the
adaptive channel moves the rank width and the queue is rescored, as in a real run). The cost is per
result, simulated or answered from the cache.

``--populations`` compares populations at the same work per result. The error there is the genome's
distance from 20 genes (the middle of the initial lengths) plus the random number: with its length as
the error, selection shrinks every genome to nothing, and a small population gets there first (after
8,000 tournaments population 600 held 0.1 genes a genome and answered 61 % of its results from the
cache, population 10,000 held 6.9 and answered 6 %), so the two measured different work, not the cost
of a larger population.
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
from farm.termination import Cut, ErrorProfile, complete_profile  # noqa: E402

N = 720
TARGET_LENGTH = 20  # --populations: the error is the distance from this many genes


def stand_in(error: float, width: float, cut: bool) -> ErrorProfile:
    if not cut:
        return complete_profile(error, N)
    d2 = 2 * width * width
    return ErrorProfile(N, 100, error, Cut.CHANNEL, width, np.inf, (99,), (d2,), (error,))


def run(
    kind: GenomeKind,
    tournaments: int,
    adaptive: bool,
    bound: bool,
    population: int = 600,
    steady: bool = False,
    target_length: int | None = None,
) -> tuple[float, int, int, float]:
    """Seconds, results and cache hits of a run (``steady``: only those once every individual of the
    initial population has a result), and the genes a genome held at its end."""
    cfg = FarmConfig()
    engine_cfg = dataclasses.replace(
        cfg.engine,
        population=population,
        max_tournaments=tournaments,
        adaptive_rates=adaptive,
        adaptive_channel=adaptive,
        bound=bound,
    )
    eng = Engine(engine_cfg, kind, cfg.task.bounds, cfg.task.channel, seed=1)
    noise = np.random.default_rng(0).random(4 * tournaments + 4 * population + 10_000).tolist()
    i = 0
    t0, first, first_hits = time.perf_counter(), 0, 0
    while not eng.done():
        # steady: from the first ask once every individual of the initial population has a result
        # (the queue fills at 80 % of it, while the last fifth's random genomes are still to be
        # made and evaluated: a cost per individual of the start, not per result of a run)
        if steady and not first and eng.stats.results >= population:
            t0, first, first_hits = time.perf_counter(), eng.stats.results, eng.stats.cache_hits
        for r in eng.ask(32):
            cut = noise[i] < 0.5 and not r.complete
            size = len(r.genome) if target_length is None else abs(len(r.genome) - target_length)
            eng.tell(r.eval_id, stand_in(size + noise[i], r.channel_width, cut))
            i += 1
    genes = float(np.mean(eng.genome_lengths()))
    return time.perf_counter() - t0, eng.stats.results - first, eng.stats.cache_hits - first_hits, genes


def by_population(kind: GenomeKind, populations: list[int], args: argparse.Namespace) -> None:
    """Per result once the queue is full (adaptive rates and channel, the bound on), the populations
    interleaved; the best of ``--rounds`` runs of each, and its ratio to the first population's."""
    best = dict.fromkeys(populations, float("inf"))
    hit_share = dict.fromkeys(populations, 0.0)
    genes = dict.fromkeys(populations, 0.0)
    target = None if args.length_error else TARGET_LENGTH
    for _ in range(args.rounds):
        for pop in populations:
            elapsed, results, hits, genes[pop] = run(
                kind, args.tournaments, True, True, pop, steady=True, target_length=target
            )
            best[pop] = min(best[pop], elapsed / results)
            hit_share[pop] = hits / results
    error = "genes + noise (the old stand-in)" if target is None else f"|genes - {target}| + noise"
    print(
        f"\nEngine cost per result in steady state ({kind.value}, adaptive, bound), "
        f"{args.tournaments} tournaments, best of {args.rounds}, error {error}"
    )
    print(
        "| population | us/result | against the first | answered from the cache | genes a genome at the end |"
    )
    print("|---|---|---|---|---|")
    for pop in populations:
        ratio = best[pop] / best[populations[0]]
        print(f"| {pop:,} | {best[pop] * 1e6:.1f} | {ratio:.2f}x | {hit_share[pop]:.0%} | {genes[pop]:.1f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tournaments", type=int, default=20_000)
    ap.add_argument("--population", type=int, default=600)
    ap.add_argument(
        "--populations",
        help="e.g. 600,10000: the steady-state cost per result of each, interleaved, against the first",
    )
    ap.add_argument("--rounds", type=int, default=3, help="with --populations: runs of each")
    ap.add_argument(
        "--length-error",
        action="store_true",
        help="with --populations: the old stand-in (the error is the genome's length), which shrinks genomes",
    )
    args = ap.parse_args()
    if args.populations:
        by_population(GenomeKind.SPLINE, [int(p) for p in args.populations.split(",")], args)
        return
    print(f"\nEngine cost per result, population {args.population}, {args.tournaments} tournaments")
    head = f"| {'genome':<13} | {'adaptive':<8} | {'bound':<5} | {'results':>8} | {'cache hits':>10} |"
    print(f"{head} {'us/result':>9} |")
    print(f"|{'-' * 15}|{'-' * 10}|{'-' * 7}|{'-' * 10}|{'-' * 12}|{'-' * 11}|")
    for kind in GenomeKind:
        for adaptive, bound in ((False, False), (True, False), (True, True)):
            elapsed, results, hits, _ = run(kind, args.tournaments, adaptive, bound, args.population)
            print(
                f"| {kind.value:<13} | {adaptive!s:<8} | {bound!s:<5} | {results:>8} | {hits:>10} | "
                f"{elapsed / results * 1e6:>9.2f} |"
            )


if __name__ == "__main__":
    main()
