"""Which premature-termination rule pays: time and evaluations to reach fitness levels, per rule.

    python benchmarks/termination.py [--config configs/leg.toml] [--seeds 5] [--seconds 600]
                                     [--jobs 2] [--rules off,every-step,...] [--save FILE] [--load FILE]

Every rule runs the same configuration (default configs/leg.toml: Table 1, population 600) for the
same wall time per run and the same seeds, in process (one core per run, ``--jobs`` runs at a time, so
that the runs of all rules share the machine alike). A run records every new honest best (a complete
evaluation) with the wall time, evaluations and integration steps spent so far, and the steps per
evaluation over the run. The tables give medians over seeds with ranges, the time and the evaluations
to reach fitness 1, 0.1 and 0.01 (a level some seeds never reach says how many did), and how the
steps per evaluation grow as the population improves (the paper's remark on Fig. 4).

Rules (docs/algorithm.md, "Termination"):
  off          complete evaluations, no channel, no bound
  every-step   the paper's channel, 5 cm, checked every step ("permanent quality control")
  every-15th   the paper's channel, 5 cm, checked every 1/15 s (section 4.1)
  adaptive     the channel from 10 cm, adapted to cut half the runs (the paper's "ongoing experiments")
  bound        the exact bound: stop once the error sum passes the queue's worst exact score
  bound-median the bound at the queue's median exact score (approximate: see docs/algorithm.md)
  adaptive+bound  both
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

from farm.config import FarmConfig, load_config  # noqa: E402
from farm.task import ChannelSpec  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
LEVELS = (1.0, 0.1, 0.01)


def rules(base: FarmConfig) -> dict[str, FarmConfig]:
    def rule(channel: ChannelSpec, **engine: Any) -> FarmConfig:
        e = dataclasses.replace(base.engine, **{"adaptive_channel": False, "bound": False, **engine})
        return dataclasses.replace(base, task=dataclasses.replace(base.task, channel=channel), engine=e)

    return {
        "off": rule(ChannelSpec(enabled=False)),
        "every-step": rule(ChannelSpec(width=0.05)),
        "every-15th": rule(ChannelSpec(width=0.05, check_interval=1 / 15)),
        "adaptive": rule(ChannelSpec(width=0.10), adaptive_channel=True),
        "bound": rule(ChannelSpec(enabled=False), bound=True, bound_quantile=1.0),
        "bound-median": rule(ChannelSpec(enabled=False), bound=True, bound_quantile=0.5),
        "adaptive+bound": rule(
            ChannelSpec(width=0.10), adaptive_channel=True, bound=True, bound_quantile=1.0
        ),
    }


def one_run(job: tuple[str, FarmConfig, int]) -> dict[str, Any]:
    """One seeded run in this process: its trace of bests and its steps per evaluation over time."""
    from coordinator.events import Evaluated, NewBest
    from coordinator.inprocess import run_inprocess

    name, cfg, seed = job
    t0 = time.perf_counter()
    bests: list[tuple[float, int, int, float]] = []  # (seconds, evaluations, steps, fitness)
    window: list[int] = []
    steps_trace: list[tuple[int, float]] = []  # (evaluations, mean steps of the last 500)

    def listen(event: Any) -> None:
        if isinstance(event, NewBest):
            bests.append((time.perf_counter() - t0, event.evaluations, event.steps, event.fitness))
        elif isinstance(event, Evaluated) and event.cached_from is None:
            window.append(event.profile.steps)
            if len(window) == 500:
                steps_trace.append((len(steps_trace) * 500 + 500, sum(window) / 500))
                window.clear()

    summary = run_inprocess(cfg.with_seed(seed), listener=listen)
    st = summary.engine.stats
    return {
        "rule": name,
        "seed": seed,
        "seconds": summary.wall_time,
        "evaluations": st.evaluations,
        "cache_hits": st.cache_hits,
        "steps": st.steps,
        "best": summary.best_fitness,
        "bests": bests,
        "steps_trace": steps_trace,
        "cut_by_channel": st.terminated,
        "cut_by_bound": st.bound_cuts,
        "bound_cut_parents": st.bound_cut_parents,
    }


def reached(run: dict[str, Any], level: float) -> tuple[float, int] | None:
    for seconds, evaluations, _steps, fitness in run["bests"]:
        if fitness <= level:
            return seconds, evaluations
    return None


def _median_range(values: list[float], fmt: str) -> str:
    if not values:
        return "-"
    med = statistics.median(values)
    return f"{med:{fmt}} ({min(values):{fmt}}-{max(values):{fmt}})" if len(values) > 1 else f"{med:{fmt}}"


def report(runs: list[dict[str, Any]], n_steps: int) -> None:
    names = list(dict.fromkeys(r["rule"] for r in runs))
    by_rule = {name: [r for r in runs if r["rule"] == name] for name in names}
    seeds = max(len(v) for v in by_rule.values())
    print(f"\nFinal best (complete evaluation), median (range) over {seeds} seeds")
    columns = (
        "best fitness",
        "best, mm RMS",
        "evaluations",
        "cache hits",
        "steps / eval",
        "cut: channel / bound",
    )
    print("| rule | " + " | ".join(columns) + " |")
    print("|---|---|---|---|---|---|---|")
    for name, rs in by_rule.items():
        bests = [r["best"] for r in rs]
        rms = [(b / n_steps) ** 0.5 * 1e3 for b in bests]
        evals = [float(r["evaluations"]) for r in rs]
        hits = [float(r["cache_hits"]) for r in rs]
        spe = [r["steps"] / max(1, r["evaluations"]) for r in rs]
        told = [max(1, r["evaluations"] + r["cache_hits"]) for r in rs]
        cut = statistics.median(r["cut_by_channel"] / t for r, t in zip(rs, told, strict=True))
        bound = statistics.median(r["cut_by_bound"] / t for r, t in zip(rs, told, strict=True))
        print(
            f"| {name} | {_median_range(bests, '.3g')} | {_median_range(rms, '.1f')} | "
            f"{_median_range(evals, '.0f')} | {_median_range(hits, '.0f')} | {_median_range(spe, '.0f')} | "
            f"{cut:.0%} / {bound:.0%} |"
        )
    base = by_rule.get("off")
    print("\nWall time (s) and evaluations to reach a fitness level: median over the seeds that reached it")
    head = " | ".join(f"s to {lv:g} | evals to {lv:g}" for lv in LEVELS)
    print(f"| rule | {head} | speed-up to 0.1 vs off |")
    print("|---|" + "---|" * (2 * len(LEVELS) + 1))
    for name, rs in by_rule.items():
        cells = []
        for lv in LEVELS:
            hits = [h for r in rs if (h := reached(r, lv)) is not None]
            note = "" if len(hits) == len(rs) else f" [{len(hits)}/{len(rs)}]"
            if not hits:
                cells += [f"never{note}", "-"]
                continue
            cells.append(_median_range([h[0] for h in hits], ".0f") + note)
            cells.append(_median_range([float(h[1]) for h in hits], ".0f"))
        speed = "-"
        if base is not None:
            mine = [h[0] for r in rs if (h := reached(r, 0.1)) is not None]
            theirs = [h[0] for r in base if (h := reached(r, 0.1)) is not None]
            if len(mine) == len(rs) and len(theirs) == len(base) and mine:
                speed = f"{statistics.median(theirs) / statistics.median(mine):.2f}x"
            elif mine and theirs:
                speed = f"{statistics.median(theirs) / statistics.median(mine):.2f}x (not all seeds)"
        print(f"| {name} | " + " | ".join(cells) + f" | {speed} |")
    print("\nSteps per simulated evaluation over the run (median over seeds), by fifth of the run")
    print("| rule | 1st | 2nd | 3rd | 4th | 5th |")
    print("|---|---|---|---|---|---|")
    for name, rs in by_rule.items():
        fifths: list[list[float]] = [[] for _ in range(5)]
        for r in rs:
            trace = [s for _, s in r["steps_trace"]]
            if len(trace) >= 5:
                k = len(trace) / 5
                for i in range(5):
                    part = trace[int(i * k) : int((i + 1) * k)]
                    fifths[i].append(sum(part) / len(part))
        print(f"| {name} | " + " | ".join(f"{statistics.median(f):.0f}" if f else "-" for f in fifths) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "configs" / "leg.toml"))
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=600.0, help="wall time per run")
    ap.add_argument("--jobs", type=int, default=2, help="runs at a time (one core each)")
    ap.add_argument("--rules", default="off,every-step,every-15th,adaptive,bound,bound-median,adaptive+bound")
    ap.add_argument("--save", default=None, help="write every run's trace to this JSON file")
    ap.add_argument("--load", default=None, help="print the tables of a saved file instead of running")
    ap.add_argument("--resume", action="store_true", help="keep the runs already in --save, run the rest")
    args = ap.parse_args()
    base = load_config(args.config)
    if args.load:
        report(json.loads(Path(args.load).read_text()), base.task.sim.n_steps)
        return
    base = dataclasses.replace(
        base, engine=dataclasses.replace(base.engine, max_tournaments=10**9, max_wall_time=args.seconds)
    )
    chosen = rules(base)
    wanted = args.rules.split(",")
    unknown = [w for w in wanted if w not in chosen]
    if unknown:
        sys.exit(f"unknown rule {unknown[0]!r}; known: {', '.join(chosen)}")
    # seeds outermost, rules interleaved: the machine's load drifts alike for every rule
    jobs = [(name, chosen[name], seed) for seed in range(1, args.seeds + 1) for name in wanted]
    runs: list[dict[str, Any]] = []
    if args.resume and args.save and Path(args.save).exists():
        runs = [r for r in json.loads(Path(args.save).read_text()) if r["rule"] in wanted]
        done = {(r["rule"], r["seed"]) for r in runs}
        jobs = [j for j in jobs if (j[0], j[2]) not in done]
        print(f"resuming: {len(runs)} runs kept from {args.save}")
    print(
        f"Termination rules on {args.config}: population {base.engine.population}, "
        f"{args.seconds:g} s per run, seeds 1..{args.seeds}, {args.jobs} runs at a time ({len(jobs)} runs)",
        flush=True,
    )
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(args.jobs, maxtasksperchild=1) as pool:
        for r in pool.imap_unordered(one_run, jobs):
            runs.append(r)
            best, n = r["best"], r["evaluations"]
            print(f"  {r['rule']:<15} seed {r['seed']}: best {best:.4g} after {n} evaluations", flush=True)
            if args.save:
                Path(args.save).write_text(json.dumps(runs))
    runs.sort(key=lambda r: (wanted.index(r["rule"]), r["seed"]))
    report(runs, base.task.sim.n_steps)


if __name__ == "__main__":
    main()
