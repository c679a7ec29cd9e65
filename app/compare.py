"""Compare the runs of a sweep (app/sweep.py): a table and plots from their MCAP records.

For every run: the honest best over simulated evaluations and over wall time (from the ``/best``
records and the time their evaluation came in), the evaluations and seconds to reach given fitness
levels, and the steps simulated per evaluation as the run goes on. Settings are compared by the
median over their seeds, with the range (min to max) beside it.
"""

from __future__ import annotations

import os
import platform
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from record.reader import load_run

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class RunCurve:
    setting: str
    seed: int
    evaluations: FloatArray  # simulated evaluations when each new best came in
    seconds: FloatArray  # wall time since the start when each new best came in
    fitness: FloatArray  # the bests, decreasing
    total_evaluations: int
    total_seconds: float
    steps: FloatArray  # steps of every simulated evaluation, in arrival order
    n_steps: int  # of a complete run
    stalled: str | None
    # the second half of the run: share of results cut early and their mean steps, against the same
    # of the queue's members (asynchronous evaluation can favour short runs: they come back first)
    results_cut: float
    results_steps: float
    queue_cut: float
    queue_steps: float

    @property
    def rate(self) -> float:
        return self.total_evaluations / self.total_seconds if self.total_seconds > 0 else 0.0

    @property
    def best(self) -> float:
        return float(self.fitness[-1]) if len(self.fitness) else float("inf")

    def reached(self, level: float) -> tuple[float, float] | None:
        """(evaluations, seconds) at the first best at or below ``level``."""
        hit = np.flatnonzero(self.fitness <= level)
        return (float(self.evaluations[hit[0]]), float(self.seconds[hit[0]])) if hit.size else None

    def best_at(self, x: FloatArray, along: str) -> FloatArray:
        """The best reached by each of ``x`` evaluations or seconds (inf before the first)."""
        xs = self.evaluations if along == "evaluations" else self.seconds
        order = np.argsort(xs, kind="stable")  # seconds need not follow the order of the bests
        values = np.concatenate([[np.inf], np.minimum.accumulate(self.fitness[order])])
        return values[np.searchsorted(xs[order], x, side="right")]


def curve_of(path: Path, setting: str, seed: int) -> RunCurve:
    run = load_run(path)
    ev = run.evaluations
    start = float(ev["dispatched_at"].min()) if len(run) else 0.0
    received = dict(zip(ev["eval_id"].tolist(), ev["received_at"].tolist(), strict=True))
    bests = sorted(run.bests, key=lambda b: b["evaluations"])
    task = run.task() or {}
    sim = task.get("sim", {})
    n_steps = round(sim.get("t_end", 3.0) / sim.get("dt", 1 / 240))
    simulated = ~ev["cached"]
    ordinary = simulated & ~ev["full_run"]
    later = np.zeros(len(run), dtype=bool)
    later[len(run) // 2 :] = True
    half = ordinary & later
    late_population = run.population[len(run.population) // 2 :]
    queue_cut = [p["queue_cut_fraction"] for p in late_population if "queue_cut_fraction" in p]
    queue_steps = [p["queue_steps_mean"] for p in late_population if "queue_steps_mean" in p]
    return RunCurve(
        setting=setting,
        seed=seed,
        evaluations=np.array([b["evaluations"] for b in bests], dtype=float),
        seconds=np.array([received.get(b["eval_id"], start) - start for b in bests], dtype=float),
        fitness=np.array([b["fitness"] for b in bests], dtype=float),
        total_evaluations=int(simulated.sum()),
        total_seconds=float(ev["received_at"].max() - start) if len(run) else 0.0,
        steps=ev["steps"][simulated].astype(float),
        n_steps=n_steps,
        stalled=run.metadata.get("summary", {}).get("stalled"),
        results_cut=float((ev["cut"][half] != "complete").mean()) if half.any() else float("nan"),
        results_steps=float(ev["steps"][half].mean()) if half.any() else float("nan"),
        queue_cut=float(np.mean(queue_cut)) if queue_cut else float("nan"),
        queue_steps=float(np.mean(queue_steps)) if queue_steps else float("nan"),
    )


def load_curves(out: Path, settings: list[str], seeds: list[int]) -> dict[str, list[RunCurve]]:
    curves: dict[str, list[RunCurve]] = {}
    for name in settings:
        curves[name] = [curve_of(out / name / f"{seed}.mcap", name, seed) for seed in seeds]
    return curves


def _median_range(values: list[float], fmt: str) -> str:
    if not values:
        return "-"
    med = statistics.median(values)
    if len(values) == 1 or min(values) == max(values):
        return f"{med:{fmt}}"
    return f"{med:{fmt}} ({min(values):{fmt}} to {max(values):{fmt}})"


def table(curves: dict[str, list[RunCurve]], levels: tuple[float, ...]) -> str:
    """The comparison as a markdown table: medians over seeds, ranges in brackets."""
    head = [
        "setting",
        "seeds",
        "best fitness",
        "best, mm RMS",
        "evaluations",
        "evaluations / s",
        "steps / evaluation",
    ]
    for lv in levels:
        head += [f"evaluations to {lv:g}", f"s to {lv:g}"]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, rs in curves.items():
        bests = [r.best for r in rs]
        # a run without a complete evaluation has no best: it counts in "best fitness" (as inf), not here
        rms = [(b / r.n_steps) ** 0.5 * 1e3 for b, r in zip(bests, rs, strict=True) if np.isfinite(b)]
        cells = [
            name,
            str(len(rs)),
            _median_range(bests, ".3g"),
            _median_range(rms, ".1f"),
            _median_range([float(r.total_evaluations) for r in rs], ".0f"),
            _median_range([r.rate for r in rs], ".0f"),
            _median_range([float(r.steps.mean()) for r in rs if len(r.steps)], ".0f"),
        ]
        for lv in levels:
            hits = [h for r in rs if (h := r.reached(lv)) is not None]
            note = "" if len(hits) == len(rs) else f" [{len(hits)}/{len(rs)} seeds]"
            if not hits:
                cells += [f"never{note}", "never"]
                continue
            cells.append(_median_range([h[0] for h in hits], ".0f") + note)
            cells.append(_median_range([h[1] for h in hits], ".0f") + note)
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


def makeup_table(curves: dict[str, list[RunCurve]]) -> str:
    """What the queue is made of against what comes back, over the second half of the runs."""
    rows = [
        "| setting | results cut early | queue members cut early | steps of results | steps of queue members"
        " |",
        "|---|---|---|---|---|",
    ]
    for name, rs in curves.items():
        cells = []
        for attr, fmt in (
            ("results_cut", ".0%"),
            ("queue_cut", ".0%"),
            ("results_steps", ".0f"),
            ("queue_steps", ".0f"),
        ):
            values = [v for r in rs if np.isfinite(v := getattr(r, attr))]
            cells.append(_median_range(values, fmt))
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def machine() -> str:
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.node()}: {os.cpu_count()} cores {model}, Python {platform.python_version()}".strip()


def plots(curves: dict[str, list[RunCurve]], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for along, label in (("evaluations", "simulated evaluations"), ("seconds", "wall time, s")):
        fig, ax = plt.subplots(figsize=(7.5, 4.5))
        top = max(
            (r.total_evaluations if along == "evaluations" else r.total_seconds)
            for rs in curves.values()
            for r in rs
        )
        x = np.linspace(0, max(top, 1.0), 300)
        for name, rs in curves.items():
            ys = np.array([r.best_at(x, along) for r in rs])
            with np.errstate(invalid="ignore"):
                med = np.median(ys, axis=0)
            ok = np.isfinite(med)
            (line,) = ax.plot(x[ok], med[ok], label=f"{name} (median of {len(rs)})")
            lo, hi = ys.min(axis=0), ys.max(axis=0)
            band = np.isfinite(hi)
            ax.fill_between(x[band], lo[band], hi[band], color=line.get_color(), alpha=0.15, linewidth=0)
        ax.set_yscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("best fitness (complete evaluation)")
        ax.set_title(f"Best fitness against {label}: median, and min to max over seeds")
        ax.legend(fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
        p = out / f"best_vs_{along}.png"
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
    fig, ax = plt.subplots(figsize=(7.5, 4.0))
    for name, rs in curves.items():
        width = max(1, min(len(r.steps) for r in rs) // 40)
        means = [
            np.convolve(r.steps, np.ones(width) / width, mode="valid")[::width] for r in rs if len(r.steps)
        ]
        if not means:
            continue
        n = min(len(m) for m in means)
        ax.plot(np.arange(n) * width + width, np.median([m[:n] for m in means], axis=0), label=name)
    ax.set_xlabel("simulated evaluations")
    ax.set_ylabel("steps per evaluation")
    ax.set_title("Steps simulated per evaluation as the run goes on (median over seeds)")
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    p = out / "steps_per_evaluation.png"
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)
    return written


def write_comparison(
    out: str | Path, settings: list[str], seeds: list[int], levels: tuple[float, ...], command: str = ""
) -> tuple[Path, str]:
    """``out/summary.md`` with the table and the plots; returns its path and the table."""
    out = Path(out)
    curves = load_curves(out, settings, seeds)
    md_table = table(curves, levels)
    images = plots(curves, out)
    stalled = [f"{r.setting} seed {r.seed}: {r.stalled}" for rs in curves.values() for r in rs if r.stalled]
    lines: list[Any] = [
        "# Sweep comparison",
        "",
        f"Command: `{command}`" if command else "",
        f"Machine: {machine()}",
        "",
        "Medians over seeds, (min to max) in brackets; a level some seeds never reached says how many did.",
        "Evaluations are simulated ones (results answered from the cache are not counted).",
        "",
        md_table,
        "",
        "Queue make-up over the second half of each run (median over seeds): asynchronous evaluation",
        "can favour runs that come back fast, and runs cut early are the fastest.",
        "",
        makeup_table(curves),
        "",
        *(f"Stalled: {s}" for s in stalled),
        "",
        *(f"![{p.stem}]({p.name})" for p in images),
        "",
    ]
    path = out / "summary.md"
    path.write_text("\n".join(str(x) for x in lines))
    return path, md_table
