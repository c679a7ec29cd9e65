"""Does the GP compete? Its variants against CMA-ES, same evaluate(), same budget, same seeds (issue 13).

    python benchmarks/gp.py [--evaluations 24000] [--seeds 5] [--jobs 2] [--variants a,b,...]
                            [--save FILE] [--resume] [--load FILE]

Every variant is `configs/leg.toml` with a few keys changed (VARIANTS below, each line a config a user
can write), run in process for the same number of simulated evaluations (cache hits are free, as in
a real run), one core per run, ``--jobs`` runs at a time so that all variants share the machine alike.
CMA-ES runs in the same benchmark: the `cma` package over 8 fixed-time B-spline values a joint
(coordinator/cmaes.py), every evaluation complete. The table gives the best complete fitness (median
and range over the seeds), in mm RMS too, and the evaluations each run took to reach a few levels.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import statistics
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

from app.sweep import apply  # noqa: E402
from farm.config import FarmConfig, config_from_dict  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
LEVELS = (1.0, 0.3, 0.1, 0.0615)  # the last: what CMA-ES reaches here (0.06140)

# What each variant changes in configs/leg.toml (Table 1, population 600, the median bound).
SMALL = {"engine.population": 100, "engine.init_length_min": 3, "engine.init_length_max": 20}
ONE_FIFTH = {
    "engine.mutation_scale": "range",
    "engine.mutation_sigma": 0.1,
    "engine.sigma_adaptation": "one_fifth",
}
SELF = {"engine.mutation_scale": "range", "engine.mutation_sigma": 0.1, "engine.sigma_adaptation": "self"}
RANGE = {"engine.mutation_scale": "range", "engine.mutation_sigma": 0.05}
GROWTH = {"engine.init_force": 0.1, "engine.insertion": "split"}
VARIANTS: dict[str, dict[str, Any]] = {
    "table1": {},
    "pop100": SMALL,
    "pop100+one-fifth": {**SMALL, **ONE_FIFTH},
    "pop100+one-fifth+growth": {**SMALL, **ONE_FIFTH, **GROWTH},
    "pop100+growth": {**SMALL, **GROWTH},
    "pop50": {**SMALL, "engine.population": 50},
    "pop100 tournament8": {**SMALL, "engine.tournament_size": 8},
    "pop100 no-crossover": {
        **SMALL,
        "engine.p_micro_crossover": 0.0,
        "engine.p_macro_crossover": 0.0,
        "engine.p_homologous_crossover": 0.0,
    },
    "pop100+range": {**SMALL, **RANGE},
    "pop100+self": {**SMALL, **SELF},
    "pop100+self+growth": {**SMALL, **SELF, **GROWTH},
    "pop100+self+growth+spline": {**SMALL, **SELF, **GROWTH, "run.genome": "spline"},
    "cmaes": {
        "run.optimizer": "cmaes",
        "run.genome": "spline",
        "channel.enabled": False,
        "engine.bound": False,
    },
}


def build(name: str, overrides: dict[str, Any], evaluations: int) -> FarmConfig:
    base = tomllib.loads((ROOT / "configs" / "leg.toml").read_text())
    data = apply(base, {**overrides, "engine.max_tournaments": 10**12, "engine.max_evaluations": evaluations})
    return config_from_dict(data, f"benchmarks/gp.py variant {name!r}")


def one_run(job: tuple[str, FarmConfig, int]) -> dict[str, Any]:
    from coordinator.events import NewBest
    from coordinator.inprocess import run_inprocess

    name, cfg, seed = job
    t0 = time.perf_counter()
    bests: list[tuple[float, int, float]] = []  # (seconds, evaluations, fitness)
    genes: list[int] = [0]

    def listen(event: Any) -> None:
        if isinstance(event, NewBest):
            bests.append((time.perf_counter() - t0, event.evaluations, event.fitness))
            genes[0] = len(event.genome)

    summary = run_inprocess(cfg.with_seed(seed), listener=listen)
    st = summary.engine.stats
    return {
        "variant": name,
        "seed": seed,
        "seconds": summary.wall_time,
        "evaluations": st.evaluations,
        "steps": st.steps,
        "best": summary.best_fitness,
        "bests": bests,
        "best_genes": genes[0],
        "sigma": summary.engine.mutation_step() if hasattr(summary.engine, "mutation_step") else None,
    }


def _median_range(values: list[float], fmt: str) -> str:
    if not values:
        return "-"
    med = statistics.median(values)
    return f"{med:{fmt}} ({min(values):{fmt}} to {max(values):{fmt}})" if len(values) > 1 else f"{med:{fmt}}"


def _ordered(runs: list[dict[str, Any]]) -> list[str]:
    """The variants of ``runs`` in the order of VARIANTS (unknown ones last)."""
    order = list(VARIANTS)
    return sorted({r["variant"] for r in runs}, key=lambda n: order.index(n) if n in order else len(order))


def report(runs: list[dict[str, Any]], n_steps: int) -> None:
    if not runs:
        print("no runs")
        return
    names = _ordered(runs)
    by = {n: sorted((r for r in runs if r["variant"] == n), key=lambda r: r["seed"]) for n in names}
    evals = max(r["evaluations"] for r in runs)
    print(f"\nBest complete fitness after {evals:,} simulated evaluations, median (range) over the seeds")
    levels = " | ".join(f"evals to {lv:g}" for lv in LEVELS)
    print(
        f"| variant | seeds | best fitness | best, mm RMS | per seed | genes of the best | steps / eval "
        f"| {levels} |"
    )
    print("|---|---|---|---|---|---|---|" + "---|" * len(LEVELS))
    for name, rs in by.items():
        bests = [r["best"] for r in rs]
        rms = [(b / n_steps) ** 0.5 * 1e3 for b in bests]
        cells = []
        for lv in LEVELS:
            hits = [next((e for _, e, f in r["bests"] if f <= lv), None) for r in rs]
            got = [float(h) for h in hits if h is not None]
            note = "" if len(got) == len(rs) else f" [{len(got)}/{len(rs)}]"
            cells.append((f"{statistics.median(got):,.0f}" if got else "never") + note)
        per_seed = ", ".join(f"{b:.3g}" for b in bests)
        genes = statistics.median(r["best_genes"] for r in rs)
        steps = statistics.median(r["steps"] / r["evaluations"] for r in rs)
        print(
            f"| {name} | {len(rs)} | {_median_range(bests, '.3g')} | {_median_range(rms, '.1f')} "
            f"| {per_seed} | {genes:.0f} | {steps:.0f} | " + " | ".join(cells) + " |"
        )


def plot(runs: list[dict[str, Any]], path: Path, variants: list[str] | None = None) -> None:
    """Median best-so-far against simulated evaluations, one line per variant (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = variants or _ordered(runs)
    evals = max(r["evaluations"] for r in runs)
    xs = np.linspace(evals / 100, evals, 100)
    fig, ax = plt.subplots(figsize=(8, 5))
    for i, name in enumerate(names):
        rs = [r for r in runs if r["variant"] == name]
        if not rs:
            continue
        style = ("-", "--", "-.")[i // 10 % 3]  # the colour cycle has ten colours
        curves = []
        for r in rs:
            at = np.array([e for _, e, _ in r["bests"]] or [evals])
            best = np.minimum.accumulate(np.array([f for _, _, f in r["bests"]] or [np.inf]))
            idx = np.searchsorted(at, xs, side="right") - 1
            curves.append(np.where(idx >= 0, best[np.maximum(idx, 0)], np.nan))
        ax.plot(xs, np.nanmedian(np.array(curves), axis=0), style, label=f"{name} ({len(rs)} seeds)")
    ax.set_yscale("log")
    ax.set_xlabel("simulated evaluations")
    ax.set_ylabel("best complete fitness (m², median over seeds)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--evaluations", type=int, default=24_000, help="simulated evaluations per run")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=2, help="runs at a time (one core each)")
    ap.add_argument(
        "--variants", default=",".join(VARIANTS), help=f"comma-separated, of: {', '.join(VARIANTS)}"
    )
    ap.add_argument("--save", default=None, help="write every run to this JSON file as it ends")
    ap.add_argument("--resume", action="store_true", help="keep the runs already in --save, run the rest")
    ap.add_argument("--load", default=None, help="print the table of a saved file instead of running")
    ap.add_argument("--plot", default=None, help="also draw the median best against evaluations (PNG)")
    ap.add_argument("--plot-variants", default=None, help="comma-separated: only these in the plot")
    args = ap.parse_args()
    n_steps = build("table1", {}, 1).task.sim.n_steps
    if args.load:
        saved = json.loads(Path(args.load).read_text())
        report(saved, n_steps)
        if args.plot:
            only = [v.strip() for v in args.plot_variants.split(",")] if args.plot_variants else None
            plot(saved, Path(args.plot), only)
        return
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variant(s) {', '.join(unknown)}; known: {', '.join(VARIANTS)}")
    runs: list[dict[str, Any]] = []
    if args.resume and args.save and Path(args.save).exists():
        runs = [r for r in json.loads(Path(args.save).read_text()) if r["evaluations"] == args.evaluations]
    done = {(r["variant"], r["seed"]) for r in runs}
    # seed-major order: the variants of one seed run side by side, so they share the machine alike
    jobs = [
        (name, build(name, VARIANTS[name], args.evaluations), seed)
        for seed in range(1, args.seeds + 1)
        for name in names
        if (name, seed) not in done
    ]
    print(f"{len(jobs)} runs of {args.evaluations:,} evaluations, {args.jobs} at a time", flush=True)
    with multiprocessing.get_context("spawn").Pool(args.jobs, maxtasksperchild=1) as pool:
        for r in pool.imap_unordered(one_run, jobs):
            runs.append(r)
            print(
                f"  {r['variant']} seed {r['seed']}: best {r['best']:.4g} after {r['evaluations']} "
                f"evaluations in {r['seconds']:.0f} s",
                flush=True,
            )
            if args.save:
                Path(args.save).write_text(json.dumps(runs))
    report(runs, n_steps)
    if args.plot:
        plot(runs, Path(args.plot))


if __name__ == "__main__":
    main()
