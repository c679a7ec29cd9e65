"""``farm report RUN.mcap -o DIR``: PNG plots of a run and an index.md that shows them together."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from farm.codec import genome_from_json
from farm.forces import force_table
from farm.task import EvalTask, Task, WalkTask, task_of
from record.reader import RunLog, load_run, load_trajectories, summary


def _rolling(x: np.ndarray, window: int) -> np.ndarray:
    if len(x) == 0:
        return x
    window = max(1, min(window, len(x)))
    c = np.cumsum(np.insert(x.astype(float), 0, 0.0))
    out = (c[window:] - c[:-window]) / window
    return np.concatenate([np.full(window - 1, np.nan), out])


def _pyplot() -> Any:
    """matplotlib's pyplot, drawing to files only (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


Save = Callable[[Any, str], None]


class _Figures:
    """The report's PNG files, written into ``out`` in the order they are made."""

    def __init__(self, out: Path, plt: Any) -> None:
        self.out = out
        self.plt = plt
        self.written: list[Path] = []

    def save(self, fig: Any, name: str) -> None:
        p = self.out / name
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        self.plt.close(fig)
        self.written.append(p)


def _write_index(out: Path, lines: list[str]) -> Path:
    index = out / "index.md"
    index.write_text("\n".join(lines) + "\n")
    return index


def write_report(path: str | Path, out_dir: str | Path, run: RunLog | None = None) -> list[Path]:
    """Write a run's plots and an index.md showing them into ``out_dir``; the files, index.md last.
    ``run``: the file's run, loaded already (an islands report loads each island once)."""
    plt = _pyplot()
    if run is None:
        run = load_run(path)
    task_dict = run.task()
    task = task_of(task_dict) if task_dict else EvalTask()
    best = run.best
    if best is not None and best["eval_id"] not in run.trajectories:
        run.trajectories.update(load_trajectories(path, [best["eval_id"]]))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures = _Figures(out, plt)
    _convergence(run, task, plt, figures.save)
    _termination(run, plt, figures.save)
    _throughput(run, plt, figures.save)
    if best is not None and best["eval_id"] in run.trajectories:
        trajectory = run.trajectories[best["eval_id"]]
        if isinstance(task, WalkTask):
            _walk_plots(task, best, trajectory, plt, figures.save)
        else:
            _best_trajectory(task, best, trajectory, plt, figures.save)
    if best is not None and isinstance(task, EvalTask):
        _forces(task, best, plt, figures.save)
    return [*figures.written, _write_index(out, _index_lines(run, figures.written))]


def _step_bests(ax: Any, run: RunLog, label: str) -> None:
    """The best fitness against the evaluations, held to the run's last evaluation."""
    be = [b["evaluations"] for b in run.bests] + [len(run)]
    bf = [b["fitness"] for b in run.bests] + [run.bests[-1]["fitness"]]
    ax.step(be, bf, where="post", label=label)


def _convergence(run: RunLog, task: Task, plt: Any, save: Save) -> None:
    """As the paper's Fig. 4 and Fig. 6 right."""
    fig, ax = plt.subplots(figsize=(7, 4))
    # the median is left out (format 4), or a huge placeholder (older), before the queue holds anything
    stats = [p for p in run.population if p.get("median", math.inf) < 1e300]
    if stats:
        ax.plot([p["evaluations"] for p in stats], [p["median"] for p in stats], label="median of the queue")
    if run.bests:
        _step_bests(ax, run, "best (complete evaluation)")
    if not task.signed_fitness:  # a walk's fitness is minus metres walked: no log scale
        ax.set_yscale("log")
    ax.set_xlabel("evaluations")
    ax.set_ylabel("fitness (lower is better)")
    ax.set_title("Convergence")
    ax.legend()
    save(fig, "convergence.png")


def _termination(run: RunLog, plt: Any, save: Save) -> None:
    """Premature termination and simulated steps over the run (section 4.1)."""
    ev = run.evaluations
    n = np.arange(1, len(run) + 1)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    estimates = ~ev["full_run"]
    a1.plot(n[estimates], _rolling(ev["terminated"][estimates], 200), color="tab:red")
    a1.set_ylabel("terminated early\n(rolling 200)")
    a1.set_ylim(0, 1)
    a2.plot(n, ev["steps"], ",", alpha=0.4)
    a2.plot(n, _rolling(ev["steps"], 200), color="k", label="rolling mean")
    a2.set_ylabel("steps simulated")
    a2.set_xlabel("evaluations")
    a2.legend()
    save(fig, "termination.png")


def _throughput(run: RunLog, plt: Any, save: Save) -> None:
    """Each worker's evaluations per second over the run."""
    ev = run.evaluations
    fig, ax = plt.subplots(figsize=(7, 4))
    t0 = ev["dispatched_at"].min() if len(run) else 0.0
    workers = np.array(run.workers)
    edges = np.arange(0.0, max(1.0, ev["received_at"].max() - t0) + 1.0, 1.0) if len(run) else np.arange(2.0)
    for w in sorted(set(run.workers)):
        counts, _ = np.histogram(ev["received_at"][workers == w] - t0, bins=edges)
        ax.plot(edges[:-1], counts, label=w)
    ax.set_xlabel("seconds into the run")
    ax.set_ylabel("evaluations per second")
    ax.set_title("Worker throughput")
    if len(set(run.workers)) <= 12:
        ax.legend(fontsize="small")
    save(fig, "throughput.png")


def _best_trajectory(task: EvalTask, best: dict[str, Any], tr: dict[str, Any], plt: Any, save: Save) -> None:
    """The best evaluation's tool centre point against the ideal path, axis by axis."""
    from farm.geometry import rest_tcp
    from farm.trajectory import ideal_path

    t = tr["t"].astype(float)
    ideal = ideal_path(task.trajectory, rest_tcp(task.leg), t)
    fig, axes = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    for i, (a, name) in enumerate(zip(axes, ("x", "y", "z"), strict=True)):
        a.plot(t, ideal[:, i], "--", color="tab:green", label="ideal x_s(t)")
        a.plot(t, tr[f"tcp_{name}"], color="tab:orange", label="TCP")
        a.set_ylabel(f"{name} (m)")
    axes[0].legend()
    axes[0].set_title(f"Best trajectory (evaluation {best['eval_id']}, fitness {best['fitness']:.4f})")
    axes[-1].set_xlabel("time (s)")
    save(fig, "best_trajectory.png")


def _forces(task: EvalTask, best: dict[str, Any], plt: Any, save: Save) -> None:
    """The torque curves the best genome drives each joint with."""
    genome = genome_from_json(best["genome"], task.bounds)
    sim = task.sim
    table = force_table(genome, sim.dt, sim.n_steps, sim.t_end, task.leg.max_force)
    fig, ax = plt.subplots(figsize=(7, 4))
    times = np.arange(sim.n_steps) * sim.dt
    for j, name in enumerate(task.leg.joint_names):
        ax.plot(times, table[:, j], label=name)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("torque (N m)")
    ax.set_title(f"Force curves of the best individual ({genome.kind.value}, {len(genome)} genes)")
    ax.legend()
    save(fig, "forces.png")


def _index_lines(run: RunLog, written: list[Path]) -> list[str]:
    info = summary(run)
    lines = [f"# Run {info['run_id']} ({info['name']})", "", "| | |", "|---|---|"]
    for key in ("evaluations", "tournaments", "best_fitness", "terminated_fraction", "workers", "lost",
                "redispatched", "duplicates", "duration"):  # fmt: skip
        lines.append(f"| {key} | {info[key]} |")
    lines.append("")
    lines += [f"![{p.stem}]({p.name})" for p in written]
    return lines


def _walk_plots(
    task: WalkTask, best: dict[str, Any], tr: dict[str, np.ndarray], plt: Any, save: Save
) -> None:
    """The best walk (its first robot's): distance, body height and tilt, the gait diagram, and the
    force pattern of its genome over two periods."""
    from farm.gait import gait_parameters, walk_torques

    t = tr["t"].astype(float)
    heading = math.radians(task.walk.direction)
    dist = (tr["tcp_x"] - tr["tcp_x"][0]) * math.cos(heading) + (tr["tcp_y"] - tr["tcp_y"][0]) * math.sin(
        heading
    )
    qx, qy = tr["body_qx"].astype(float), tr["body_qy"].astype(float)
    tilt = np.degrees(np.arccos(np.clip(1 - 2 * (qx**2 + qy**2), -1, 1)))
    fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(7, 6.5), sharex=True)
    a1.plot(t, dist, color="tab:orange")
    a1.set_ylabel("walked (m)")
    a1.set_title(f"Best walk (evaluation {best['eval_id']}, fitness {best['fitness']:.4f}; first robot)")
    a2.plot(t, tr["tcp_z"], color="tab:blue")
    a2.axhline(task.walk.min_height, ls="--", color="tab:red", label="fall below")
    a2.set_ylabel("body height (m)")
    a2.legend(fontsize="small")
    a3.plot(t, tilt, color="tab:purple")
    a3.axhline(task.walk.max_tilt, ls="--", color="tab:red")
    a3.set_ylabel("tilt (deg)")
    a3.set_xlabel("time (s)")
    save(fig, "walk.png")

    fig, ax = plt.subplots(figsize=(7, 3))
    names = ["R front", "R middle", "R hind", "L front", "L middle", "L hind"]
    dt = float(np.median(np.diff(t))) if len(t) > 1 else task.sim.dt
    for leg in range(6):
        down = tr[f"contact{leg}"] > 0.5
        starts = t[down] - dt
        ax.broken_barh([(s, dt) for s in starts], (leg - 0.4, 0.8), color="k")
    ax.set_yticks(range(6), names)
    ax.invert_yaxis()
    ax.set_xlabel("time (s)")
    ax.set_title("Gait diagram: black where a leg touches the ground")
    save(fig, "gait.png")

    genome = genome_from_json(best["genome"], task.bounds)
    period, offsets = gait_parameters(genome, task)
    table = walk_torques(genome, task)
    steps = min(len(table), round(2 * period / task.sim.dt))
    times = np.arange(steps) * task.sim.dt
    fig, ax = plt.subplots(figsize=(7, 4))
    for j, name in enumerate(task.hexapod.leg.joint_names):
        ax.plot(times, table[:steps, j], label=f"right front {name}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("torque (N m)")
    phases = ", ".join(f"{o:.2f}" for o in offsets)
    ax.set_title(f"Force pattern, two periods of {period:.2f} s (phase offsets {phases})", fontsize="small")
    ax.legend(fontsize="small")
    save(fig, "forces.png")


def write_islands_report(paths: list[Path], out_dir: str | Path) -> list[Path]:
    """The files of a run's islands: each island's report in a folder of its own, and the run as a
    whole: every island's best against its evaluations, and the run's best against all of them."""
    from record.reader import run_summary_of

    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = [load_run(p) for p in paths]
    figures = _Figures(out, plt)
    _islands_plot(paths, runs, plt, figures.save)
    written = list(figures.written)
    whole = written[0]
    info = run_summary_of([summary(r) for r in runs])
    lines = [f"# Run {info['run']}: {len(paths)} islands", "", "| | |", "|---|---|"]
    lines += [f"| {key} | {value} |" for key, value in info.items()]
    lines += ["", f"![{whole.stem}]({whole.name})", ""]
    for p, run in zip(paths, runs, strict=True):
        sub = out / p.stem
        written += write_report(p, sub, run)
        lines.append(f"- [{p.stem}]({p.stem}/index.md)")
    return [*written, _write_index(out, lines)]


def _islands_plot(paths: list[Path], runs: list[RunLog], plt: Any, save: Save) -> None:
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 6))
    merged: list[tuple[float, float]] = []  # (time a best came, its fitness), all islands
    for p, run in zip(paths, runs, strict=True):
        island = run.metadata.get("run", {}).get("island", p.stem)
        if run.bests:
            _step_bests(a1, run, f"island {island}")
        times = run.evaluations["received_at"]
        for b in run.bests:
            at = times[run.evaluations["eval_id"] == b["eval_id"]]
            if len(at):
                merged.append((float(at[0]), b["fitness"]))
    a1.set_yscale("log")
    a1.set_xlabel("evaluations of the island")
    a1.set_ylabel("best fitness")
    a1.set_title("Each island")
    a1.legend(fontsize="small")
    if merged:
        merged.sort()
        t0 = min(float(r.evaluations["dispatched_at"].min()) for r in runs if len(r))
        xs, ys, best = [], [], math.inf
        for t, f in merged:
            best = min(best, f)
            xs.append(t - t0)
            ys.append(best)
        a2.step(xs, ys, where="post", color="k")
        a2.set_yscale("log")
    a2.set_xlabel("seconds into the run")
    a2.set_ylabel("best of any island")
    a2.set_title("The run as a whole")
    save(fig, "islands.png")
