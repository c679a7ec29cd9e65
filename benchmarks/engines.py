"""The farm on each physics engine: ``make demo``'s run on PyBullet and on MuJoCo, with CMA-ES and with
the paper's GP, each for the same wall time, in one run (the cases interleaved).

    python benchmarks/engines.py [--seconds 60] [--rounds 1]
    python benchmarks/engines.py --dynamics      # only how far the engines' dynamics differ (20 s)
    python benchmarks/engines.py --profiler      # only MuJoCo with its built-in profiler on and off

Each case is ``farm coordinator --config configs/demo.toml --local-workers 2`` with ``[sim] engine``
and ``[run] optimizer`` set (benchmarks/demo.py runs it and reads the processes' CPU). Printed per case:
evaluations a second with 2 local workers, against one core's in-process rate of the same engine; the
time and the evaluations to a best of 0.1 (the record's /best); and the best after the run, with its
mm RMS. The in-process rates are measured before the runs.

``--dynamics`` (also printed first in a full run): the same genomes on both engines, in process. For the
leg, 16 of the demo's CMA-ES genomes and 16 random instruction genomes, complete: the largest gap
between the two TCP paths, the fitness's relative difference, the rank correlation of the fitnesses
(what selection sees) and each engine's floor. For the walker, 8 of configs/hexapod.toml's first gaits
on 2 robots for 2 s: whether the same walks fall, the distance's difference for those that stay up,
and the share of the record's legs-down flags that agree.

``--profiler``: MuJoCo's evaluations in process with its built-in profiler on (the bindings' default
timer, which ``mujoco.set_mjcb_time(None)`` restores) and off (sim/mujoco_leg.py's ``profiler_off``, what
the farm runs), alternating for ``--rounds`` rounds (3 at least): the demo's leg task with its first
52 CMA-ES candidates, and configs/hexapod.toml's walk with its first 8 gaits; evaluations a second, the
ratio, and whether each genome's fitness is the same to the bit.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import re
import sys
import tempfile
from pathlib import Path
from types import ModuleType

HERE = Path(__file__).resolve().parent
# benchmarks/ holds files named like the packages (sim.py, record.py); keep it off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != HERE]

from record.reader import scan  # noqa: E402


def _beside(name: str) -> ModuleType:
    """The benchmark ``name``.py beside this one, loaded by path: with this folder on the import path,
    benchmarks/sim.py would shadow the sim package."""
    spec = importlib.util.spec_from_file_location(f"benchmark_{name}", HERE / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_demo = _beside("demo")
DEMO, in_process_rate, run_demo = _demo.DEMO, _demo.in_process_rate, _demo.run_demo
spearman = _beside("sim").spearman
TARGET = 0.1


def config_for(engine: str, optimizer: str, folder: Path) -> Path:
    text = DEMO.read_text()
    text = re.sub(r'optimizer = "\w+"', f'optimizer = "{optimizer}"', text)
    path = folder / f"demo-{engine}-{optimizer}.toml"
    text, n = re.subn(r'^engine = "\w+"', f'engine = "{engine}"', text, flags=re.MULTILINE)
    if n == 0:  # a demo config without the line: the [sim] table is added
        text += f'\n[sim]\nengine = "{engine}"\n'
    path.write_text(text)
    return path


def to_target(record: Path) -> tuple[float | None, int | None]:
    """Seconds from the first evaluation and evaluations to the first best at or under TARGET."""
    s = scan(record)
    topic = {cid: ch.topic for cid, ch in s.channels.items()}
    start = None
    for m in s.messages:  # log order
        t = topic.get(m.channel_id)
        if t == "/evaluation" and start is None:
            start = m.log_time
        if t == "/best":
            best = json.loads(m.data)
            if best["fitness"] <= TARGET and start is not None:
                return (m.log_time - start) / 1e9, int(best["evaluations"])
    return None, None


def dynamics() -> None:
    import dataclasses

    import numpy as np

    from coordinator.optimizer import make_optimizer
    from farm.config import load_config
    from farm.genome import GenomeKind, random_genome
    from farm.task import ChannelSpec, EvalTask, PhysicsEngine, SimSettings, WalkSpec, WalkTask
    from sim import evaluate
    from sim.reference import reference

    demo = load_config(DEMO)
    # the demo's task on PyBullet (the demo itself runs MuJoCo), complete
    leg = dataclasses.replace(demo.task, channel=ChannelSpec(enabled=False)).with_engine(
        PhysicsEngine.PYBULLET
    )
    assert isinstance(leg, EvalTask)
    rng = np.random.default_rng(5)
    families = {
        "CMA-ES's first 16": [r.genome for r in make_optimizer(demo).ask(16)],
        "16 random instructions": [
            random_genome(GenomeKind.INSTRUCTIONS, leg.bounds, 30, rng) for _ in range(16)
        ],
    }
    print("\nThe leg on both engines, the same genomes, complete (`benchmarks/engines.py --dynamics`)")
    print("| genomes | largest TCP gap, median (max) | fitness difference, median (max) | rank correlation |")
    print("|---|---|---|---|")
    for name, genomes in families.items():
        gaps, diffs, fp, fm = [], [], [], []
        for g in genomes:
            a, b = evaluate(leg, g), evaluate(leg.with_engine(PhysicsEngine.MUJOCO), g)
            assert a.trajectory is not None and b.trajectory is not None
            gaps.append(np.linalg.norm(a.trajectory.tcp - b.trajectory.tcp, axis=1).max() * 1e3)
            diffs.append(abs(b.fitness - a.fitness) / a.fitness)
            fp.append(a.fitness)
            fm.append(b.fitness)
        rho = spearman(np.array(fp), np.array(fm))
        print(
            f"| {name} | {np.median(gaps):.1f} mm ({max(gaps):.1f}) | "
            f"{np.median(diffs):.2%} ({max(diffs):.2%}) | {rho:.3f} |"
        )
    floors = {e: reference(demo.task.with_engine(e)) for e in PhysicsEngine}
    print(
        "floor (the reference controller): "
        + ", ".join(f"{e.value} {f.fitness:.3g} ({f.rms_mm:.6f} mm RMS)" for e, f in floors.items())
    )
    walk_cfg = load_config(DEMO.parent / "hexapod.toml")
    gaits = [r.genome for r in make_optimizer(walk_cfg).ask(8)]
    walk = WalkTask(sim=SimSettings(t_end=2.0, record_every=8), walk=WalkSpec(robots=2))
    same, gaps_m, agree = 0, [], []
    for g in gaits:
        a, b = evaluate(walk, g), evaluate(walk.with_engine(PhysicsEngine.MUJOCO), g)
        same += a.terminated == b.terminated
        if not a.terminated and not b.terminated:
            gaps_m.append(abs(a.fitness - b.fitness))
        assert a.trajectory is not None and b.trajectory is not None
        assert a.trajectory.contacts is not None and b.trajectory.contacts is not None
        k = min(len(a.trajectory.t), len(b.trajectory.t))
        agree.append(float(np.mean(a.trajectory.contacts[:k] == b.trajectory.contacts[:k])))
    up = f"{np.median(gaps_m) * 100:.1f} cm (max {max(gaps_m) * 100:.1f})" if gaps_m else "none stayed up"
    print(
        f"\nThe walker, 8 gaits, 2 robots, 2 s: the same fall or not in {same} of 8; distance difference of "
        f"those up on both: {up}; legs-down flags agreeing: {np.mean(agree):.0%}"
    )


def profiler(rounds: int, seconds: float) -> None:
    import time

    import mujoco

    from coordinator.optimizer import make_optimizer
    from farm.config import load_config
    from sim import evaluate
    from sim.mujoco_leg import profiler_off

    cases = []
    for config, n in ((DEMO, 52), (DEMO.parent / "hexapod.toml", 8)):
        cfg = load_config(config)
        cases.append((config.name, cfg.task, [r.genome for r in make_optimizer(cfg).ask(n)]))

    def set_profiler(on: bool) -> None:
        if on:
            mujoco.set_mjcb_time(None)  # the bindings' default timer
        else:
            assert profiler_off(), "MuJoCo's profiler could not be turned off here"

    print(f"\nMuJoCo's built-in profiler, in process (`benchmarks/engines.py --profiler --rounds {rounds}`)")
    print("| task | profiler on, evaluations/s | off | off against on | fitness the same to the bit |")
    print("|---|---|---|---|---|")
    for name, task, genomes in cases:
        rates: dict[bool, list[float]] = {True: [], False: []}
        fitness: dict[bool, list[float]] = {}
        for _ in range(rounds):
            for on in (True, False):
                set_profiler(on)
                fitness[on] = [evaluate(task, g).fitness for g in genomes]  # the world built, warm
                n, t0 = 0, time.perf_counter()
                while time.perf_counter() - t0 < seconds:
                    evaluate(task, genomes[n % len(genomes)])
                    n += 1
                rates[on].append(n / (time.perf_counter() - t0))
        same = fitness[True] == fitness[False]
        on_, off = (", ".join(f"{r:.3g}" for r in rates[k]) for k in (True, False))
        ratios = [b / a for a, b in zip(rates[True], rates[False], strict=True)]
        print(f"| {name} | {on_} | {off} | {min(ratios):.2f}-{max(ratios):.2f}x | {same} |")
    set_profiler(False)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="each run's wall time")
    ap.add_argument("--rounds", type=int, default=1, help="runs of each case")
    ap.add_argument("--rate-seconds", type=float, default=8.0)
    ap.add_argument("--dynamics", action="store_true", help="only the engines' dynamics side by side")
    ap.add_argument("--profiler", action="store_true", help="only MuJoCo's profiler on and off")
    args = ap.parse_args()
    if args.profiler:
        profiler(max(args.rounds, 3), args.rate_seconds / 2)
        return
    dynamics()
    if args.dynamics:
        return
    engines, optimizers = ("pybullet", "mujoco"), ("cmaes", "gp")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        one_core = {
            e: in_process_rate(args.rate_seconds, True, config_for(e, "cmaes", folder)) for e in engines
        }
        for r in range(args.rounds):
            for optimizer in optimizers:
                for engine in engines:
                    cfg = config_for(engine, optimizer, folder)
                    demo = run_demo(args.seconds, folder / f"{engine}-{optimizer}-{r}", cfg)
                    seconds, evaluations = to_target(Path(str(demo["record"])))
                    n, wall = int(demo["evaluations"]), float(demo["wall"])  # type: ignore[arg-type]
                    best, mm = demo["best"]  # type: ignore[misc]
                    rows.append(
                        (
                            engine,
                            optimizer,
                            n / wall,
                            n / wall / (2 * one_core[engine]),
                            seconds,
                            evaluations,
                            best,
                            mm,
                            n,
                        )
                    )
                    Path(str(demo["record"])).unlink()
    print(f"\nThe farm on each engine: make demo's run, {args.seconds:g} s each, 2 local workers")
    print(
        "one core in process (CMA-ES's genomes, trajectories packed): "
        + ", ".join(f"{e} {one_core[e]:.0f} evaluations/s" for e in engines)
    )
    print(
        "\n| engine | optimiser | evals/s | of two cores | time to 0.1 | evaluations to 0.1 | best (mm RMS) "
        "| evaluations |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for engine, optimizer, rate, share, seconds, evals, best, mm, n in rows:
        reach = f"{seconds:.1f} s" if seconds is not None else "not reached"
        reach_n = f"{evals:,}" if evals is not None else "-"
        # the GP's evaluations are mostly cut short: two cores' rate of complete ones does not apply
        share_text = f"{share:.0%}" if optimizer == "cmaes" else "-"
        row = f"| {engine} | {optimizer} | {rate:.0f} | {share_text} | {reach} | {reach_n} | {best} ({mm}) |"
        print(f"{row} {n:,} |")


if __name__ == "__main__":
    main()
