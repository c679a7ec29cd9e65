"""The hexapod walk (issue 14): what one walk evaluation costs, what a hand-structured gait reaches,
and what the GP reaches through the same fitness.

    python benchmarks/walk.py --cost                       # one evaluation against bare stepping
    python benchmarks/walk.py --tripod --generations 40    # the structured baseline (CMA-ES, 9 numbers)
    python benchmarks/walk.py --gp --evaluations 3000 --seeds 1 2 3 4 5 --save benchmarks/results/walk-gp.json
    python benchmarks/walk.py --load benchmarks/results/walk-gp.json [--describe]

All on ``configs/hexapod.toml`` (the full task: 10 s, the worst of 3 fuzzy robots). In-process GP runs
depend only on their seed and evaluation budget, not on the machine's load.

The structured baseline is what a roboticist would write first: an open-loop tripod (legs 0, 2, 4
against 1, 3, 5, half a period apart) whose joints follow sinusoids, with nine numbers (period, hip yaw
swing and bias, hip pitch and knee bias, swing and phase) searched by CMA-ES. It knows the answer's
shape; the GP has to find it.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from farm.config import FarmConfig, load_config  # noqa: E402
from farm.task import FallRule, WalkTask  # noqa: E402

CONFIG = ROOT / "configs" / "hexapod.toml"


def _task() -> WalkTask:
    task = load_config(CONFIG).task
    assert isinstance(task, WalkTask)
    return task


def cost(repeats: int) -> None:
    """One walk evaluation (3 robots x 10 s, fall checks, energy, contacts for the record) against
    the bare floor: the same steps with the same torques and nothing else per step."""
    from farm.gait import walk_torques
    from farm.genome import Genome, GenomeKind
    from sim._pybullet import pb
    from sim.walk import evaluate_walk, robot_specs, world_for

    task = _task()
    # a genome that stands for the whole run, so that every step is simulated: constant torques
    standing = Genome.from_arrays(GenomeKind.GAIT, [1, 2], [[0.0, -1.0], [0.0, 1.0]])
    worlds = [world_for(s, task.sim) for s in robot_specs(task)]
    table = walk_torques(standing, task).tolist()
    rows: list[tuple[str, float, float]] = []
    for name in ("bare stepping", "walk evaluation (recorded)", "walk evaluation (not recorded)"):
        times = []
        steps = 0
        for _ in range(repeats):
            t0 = time.perf_counter()
            if name == "bare stepping":
                for w in worlds:
                    w.reset()
                    for row in table:
                        pb.setJointMotorControlArray(
                            w.body, w.joints, pb.TORQUE_CONTROL, forces=row, physicsClientId=w.client
                        )
                        pb.stepSimulation(physicsClientId=w.client)
                steps = len(table) * len(worlds)
            else:
                r = evaluate_walk(task, standing, record=name.endswith("(recorded)"))
                steps = r.steps
            times.append(time.perf_counter() - t0)
        rows.append((name, min(times), min(times) / steps * 1e6))
    print(f"| {'run':<31} | seconds (best of {repeats}) | µs per step | against bare |")
    print("|---|---|---|---|")
    for name, sec, per in rows:
        print(f"| {name:<31} | {sec:.3f} | {per:.1f} | {per / rows[0][2]:.2f}x |")
    print(f"\n({steps} steps: {len(worlds)} robots x {task.sim.n_steps}; the standing genome falls: "
          f"{'no' if steps == len(worlds) * task.sim.n_steps else 'yes'})")  # fmt: skip


def tripod_torques(x: np.ndarray, task: WalkTask) -> np.ndarray:
    n = task.sim.n_steps
    t = np.arange(n) * task.sim.dt
    lo, hi = task.walk.period_min, task.walk.period_max
    period = lo + (hi - lo) / (1 + math.exp(-float(x[0])))
    limit = float(task.hexapod.leg.max_force[0])
    yaw_swing, pitch_bias, pitch_swing, knee_bias, knee_swing, pitch_phase, knee_phase, yaw_bias = (
        np.clip(x[1:9], -1, 1) * limit
    )
    table = np.zeros((n, 18))
    for leg in range(6):
        side = 1.0 if leg < 3 else -1.0
        ph = 2 * math.pi * (t / period + (0.0 if leg in (0, 2, 4) else 0.5))
        table[:, 3 * leg] = side * (yaw_bias / 3 + yaw_swing * np.sin(ph))
        table[:, 3 * leg + 1] = pitch_bias + pitch_swing * np.sin(ph + pitch_phase)
        table[:, 3 * leg + 2] = knee_bias + knee_swing * np.sin(ph + knee_phase)
    return np.clip(table, -limit, limit)


def tripod_fitness(x: np.ndarray, task: WalkTask) -> float:
    from sim.walk import robot_specs, walk_once, world_for

    table = tripod_torques(x, task)
    scores = [walk_once(world_for(s, task.sim), task, table, False).fitness for s in robot_specs(task)]
    return max(scores) if task.walk.aggregate is FallRule.WORST else float(np.mean(scores))


def tripod(job: tuple[int, int]) -> dict[str, Any]:
    import cma

    seed, generations = job
    task = _task()
    es = cma.CMAEvolutionStrategy(np.zeros(9), 0.5, {"seed": seed, "popsize": 12, "verbose": -9})
    evaluations = 0
    t0 = time.perf_counter()
    curve = []
    for _ in range(generations):
        xs = es.ask()
        fs = [tripod_fitness(np.asarray(x), task) for x in xs]
        es.tell(xs, fs)
        evaluations += len(xs)
        curve.append((evaluations, float(es.result.fbest)))
    best = float(es.result.fbest)
    seconds = time.perf_counter() - t0
    x = list(map(float, es.result.xbest))
    return {
        "seed": seed,
        "best": best,
        "evaluations": evaluations,
        "seconds": seconds,
        "curve": curve,
        "x": x,
    }


def gp_run(job: tuple[FarmConfig, int]) -> dict[str, Any]:
    from coordinator.events import NewBest
    from coordinator.inprocess import run_inprocess

    cfg, seed = job
    t0 = time.perf_counter()
    bests: list[tuple[float, int, float]] = []
    genomes: list[Any] = [None]

    def listen(event: Any) -> None:
        if isinstance(event, NewBest):
            bests.append((time.perf_counter() - t0, event.evaluations, event.fitness))
            genomes[0] = event.genome

    summary = run_inprocess(cfg.with_seed(seed), listener=listen)
    evaluations = summary.engine.stats.evaluations
    out: dict[str, Any] = {"seed": seed, "best": summary.best_fitness, "evaluations": evaluations}
    out |= {"seconds": summary.wall_time, "bests": bests}
    if genomes[0] is not None:
        from farm.codec import genome_to_json

        out["genome"] = genome_to_json(genomes[0])
        out["walk"] = describe_walk(cfg.task, genomes[0])  # type: ignore[arg-type]
    return out


def describe_walk(task: WalkTask, genome: Any) -> dict[str, Any]:
    """Each robot's walk of ``genome``, its period and offsets, and the gait its legs make."""
    from farm.gait import gait_parameters, walk_torques
    from sim.walk import robot_specs, walk_once, world_for

    table = walk_torques(genome, task)
    walks = [
        walk_once(world_for(s, task.sim), task, table, True, meter_energy=True) for s in robot_specs(task)
    ]
    period, offsets = gait_parameters(genome, task)
    first = walks[0].trajectory
    return {
        "distances": [w.distance for w in walks],
        "fell_at": [w.fell_at for w in walks],
        "energy": [w.energy for w in walks],
        "period": period,
        "offsets": [float(o) for o in offsets],
        "gait": gait_name(first.contacts if first is not None else None),
        "duty": [float(d) for d in first.contacts.mean(axis=0)] if first is not None else [],
    }


def gait_name(contacts: np.ndarray | None) -> str:
    """A name for the contact pattern: which legs are down together. Tripod: legs 0, 2, 4 against
    1, 3, 5; wave: one leg lifted at a time; pronk: all together; else the correlation of legs."""
    if contacts is None or len(contacts) < 10:
        return "-"
    c = contacts[len(contacts) // 5 :]  # past the first steps
    if c.std(axis=0).max() == 0:
        return "no steps (legs never lift)" if c.mean() > 0.5 else "no contact"
    corr = np.corrcoef(c.T + 1e-9 * np.random.default_rng(0).random(c.T.shape))
    a, b = [0, 2, 4], [1, 3, 5]
    within = np.mean([corr[i, j] for g in (a, b) for i in g for j in g if i < j])
    across = np.mean([corr[i, j] for i in a for j in b])
    lifted = 6 - c.sum(axis=1)
    if within > 0.5 and across < -0.3:
        return f"tripod (within {within:.2f}, across {across:.2f})"
    if np.mean(corr[np.triu_indices(6, 1)]) > 0.6:
        return "pronk (all legs together)"
    if (lifted[lifted > 0] == 1).mean() > 0.8:
        return "wave (one leg lifted at a time)"
    return f"irregular (mean leg correlation {np.mean(corr[np.triu_indices(6, 1)]):.2f})"


def report_gp(runs: list[dict[str, Any]]) -> None:
    print("| seed | evaluations | best fitness | walked by each robot (m) | fell | period (s) | gait |")
    print("|---|---|---|---|---|---|---|")
    for r in sorted(runs, key=lambda r: r["seed"]):
        w = r.get("walk", {})
        dist = ", ".join(f"{d:.2f}" for d in w.get("distances", []))
        fell = "no" if not any(f is not None for f in w.get("fell_at", [])) else "yes"
        period, name = w.get("period", math.nan), w.get("gait", "-")
        row = [str(r["seed"]), str(r["evaluations"]), f"{r['best']:.3f}", dist, fell, f"{period:.2f}", name]
        print("| " + " | ".join(row) + " |")
    worst = [min(r["walk"]["distances"]) for r in runs if "walk" in r]
    if worst:
        med = statistics.median(worst)
        lo, hi = min(worst), max(worst)
        print(f"\nmedian of the worst robot's distance: {med:.2f} m (range {lo:.2f} to {hi:.2f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cost", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tripod", action="store_true")
    ap.add_argument("--generations", type=int, default=40)
    ap.add_argument("--gp", action="store_true")
    ap.add_argument("--evaluations", type=int, default=3000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--save", type=Path)
    ap.add_argument("--load", type=Path)
    ap.add_argument("--describe", action="store_true", help="with --load: walk the best genomes again")
    ap.add_argument(
        "--init-gait", choices=("random", "tripod", "wave"), help="with --gp: this [engine] init_gait"
    )
    a = ap.parse_args()
    if a.cost:
        cost(a.repeats)
    if a.tripod:
        with ProcessPoolExecutor(a.jobs) as pool:
            results = list(pool.map(tripod, [(s, a.generations) for s in a.seeds]))
        print("| seed | evaluations | best fitness (worst of 3 robots) | seconds |")
        print("|---|---|---|---|")
        for r in results:
            print(f"| {r['seed']} | {r['evaluations']} | {r['best']:.3f} | {r['seconds']:.0f} |")
        if a.save:
            a.save.write_text(json.dumps({"tripod": results}, indent=1))
    if a.gp:
        import dataclasses

        cfg = load_config(CONFIG)
        engine = dataclasses.replace(cfg.engine, max_evaluations=a.evaluations, max_wall_time=0.0)
        if a.init_gait:
            engine = dataclasses.replace(engine, init_gait=a.init_gait)
        cfg = dataclasses.replace(cfg, engine=engine)
        runs = []
        with ProcessPoolExecutor(a.jobs) as pool:
            for run in pool.map(gp_run, [(cfg, s) for s in a.seeds]):
                runs.append(run)
                if a.save:  # after every seed: a long benchmark cut short keeps what it did
                    meta = {"evaluations": a.evaluations, "init_gait": engine.init_gait}
                    a.save.write_text(json.dumps(meta | {"gp": runs}, indent=1))
        report_gp(runs)
    if a.load:
        data = json.loads(a.load.read_text())
        if "gp" in data:
            if a.describe:  # the best genomes' walks again, with this code's gait detection
                from farm.codec import genome_from_json

                task = _task()
                for r in data["gp"]:
                    if "genome" in r:
                        r["walk"] = describe_walk(task, genome_from_json(r["genome"], task.bounds))
                if a.save:
                    a.save.write_text(json.dumps(data, indent=1))
            report_gp(data["gp"])
        if "tripod" in data:
            for r in data["tripod"]:
                print(f"tripod seed {r['seed']}: {r['best']:.3f} after {r['evaluations']} evaluations")


if __name__ == "__main__":
    main()
