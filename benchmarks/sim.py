"""Simulation speed on one core, and how premature termination reorders genomes.

    python benchmarks/sim.py [--repeats 5] [--genomes 300]
    python benchmarks/sim.py --hexapod      # a walk evaluation against bare stepping of the same robot
    python benchmarks/sim.py --forces       # the force table's solved time axis, kept against not

Table 1: microseconds per integration step for a 3 s leg run at 240 Hz, side by side in this run:
bare ``stepSimulation``; the minimal torque loop (set three torques, step, read the TCP); a complete
``evaluate`` (fitness and trajectory included) of an instruction and of a B-spline genome; and
evaluations per second with the fitness channel on, for random genomes. Ratios are to the minimal loop.

Table 3 (``--engines``, also part of the default run): PyBullet against MuJoCo (``[sim] engine``) in one
run, cases interleaved: the physics alone (PyBullet's minimal torque loop; MuJoCo's ``rollout`` of the
same torques), complete evaluations of an instruction genome and of the demo's CMA-ES spline genomes,
and evaluations a second with the channel on; then MuJoCo's rollout of a batch of 8 genomes in one call
against 8 calls.

Table 4 (``--forces``): the force table of the demo's CMA-ES candidates with its time axis solved
afresh for each genome (as before farm/forces.py kept the solution of a time axis) and shared (the
candidates share their control times), and complete evaluations of the demo's task each way.

Table 2: Spearman rank correlation between complete and terminated fitness, for random genomes and for
good ones (the reference controller, sim/reference.py, with noise held over 50 ms blocks), under both exit
penalties.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

# This file is named like the ``sim`` package; keep its folder off the import path.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

import numpy as np  # noqa: E402

from farm.forces import force_table  # noqa: E402
from farm.genome import GenomeKind, instruction_genome, random_genome  # noqa: E402
from farm.task import ChannelSpec, EvalTask, PhysicsEngine  # noqa: E402
from farm.termination import ExitPenalty  # noqa: E402
from sim import evaluate, world_for  # noqa: E402
from sim._pybullet import pb  # noqa: E402
from sim.reference import reference as reference_controller  # noqa: E402


def best_of(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def speed_table(task: EvalTask, repeats: int) -> None:
    world = world_for(task)
    n = task.sim.n_steps
    cid, body, joints, tcp = world.client, world.body, world.joints, world.tcp_link
    rng = np.random.default_rng(0)
    genomes = {
        "instructions": random_genome(GenomeKind.INSTRUCTIONS, task.bounds, 30, rng),
        "B-spline": random_genome(GenomeKind.SPLINE, task.bounds, 30, rng),
    }
    complete = dataclasses.replace(task, channel=ChannelSpec(enabled=False))

    def bare() -> None:
        pb.restoreState(world.state, physicsClientId=cid)
        for _ in range(n):
            pb.stepSimulation(physicsClientId=cid)

    def minimal_with(rows: list[list[float]]):  # type: ignore[no-untyped-def]
        # The floor drives the leg with the same genome's torques as the evaluation it is compared
        # with: the physics (joint limits reached or not) then costs the same, and the ratio measures
        # only our overhead (decoding, the channel check, the trajectory, the fitness).
        def minimal() -> None:
            pb.restoreState(world.state, physicsClientId=cid)
            for k in range(n):
                pb.setJointMotorControlArray(
                    body, joints, pb.TORQUE_CONTROL, forces=rows[k], physicsClientId=cid
                )
                pb.stepSimulation(physicsClientId=cid)
                pb.getLinkState(body, tcp, 0, 1, physicsClientId=cid)

        return minimal

    cases = {"bare stepSimulation": bare}
    for label, g in genomes.items():
        rows = force_table(g, task.sim.dt, n, task.sim.t_end, task.leg.max_force).tolist()
        cases[f"minimal torque loop, {label}"] = minimal_with(rows)
        cases[f"evaluate, {label}, complete"] = lambda g=g: evaluate(complete, g)
        # the bounded loop sums the error every step; a bound never reached shows what that costs
        cases[f"evaluate, {label}, bound unreached"] = lambda g=g: evaluate(complete, g, bound=1e9)
    randoms = [random_genome(GenomeKind.INSTRUCTIONS, task.bounds, 30, rng) for _ in range(200)]
    # Interleave the cases in every round so that machine noise hits them alike.
    times = {name: float("inf") for name in cases}
    for _ in range(repeats):
        for name, fn in cases.items():
            times[name] = min(times[name], best_of(fn, 3))
    print(f"\nTable 1: one core, {n} steps of {task.sim.dt * 1e3:.3f} ms, best of {repeats}x3")
    print(f"| {'case':<42} | {'us/step':>8} | {'x minimal':>9} | {'evals/s':>8} |")
    print(f"|{'-' * 44}|{'-' * 10}|{'-' * 11}|{'-' * 10}|")
    for name, t in times.items():
        label = name.split(", ")[1] if ", " in name else "instructions"
        base = times[f"minimal torque loop, {label}"]
        print(f"| {name:<42} | {t / n * 1e6:>8.2f} | {t / base:>9.3f} | {1 / t:>8.1f} |")
    print("(x minimal: against the minimal loop driven by the same genome's torques)")
    t0 = time.perf_counter()
    steps = sum(evaluate(task, g, record=True).steps for g in randoms)
    elapsed = time.perf_counter() - t0
    print(
        f"| {'evaluate, channel on, 200 random':<42} | {elapsed / steps * 1e6:>8.2f} | {'':>9} | "
        f"{len(randoms) / elapsed:>8.1f} |  (mean {steps / len(randoms):.0f} steps, "
        f"{n * len(randoms) / steps:.1f}x fewer than complete)"
    )


def engine_table(task: EvalTask, repeats: int) -> None:
    """Table 3: the two engines, side by side in this run."""
    import mujoco
    from mujoco import rollout

    from coordinator.optimizer import make_optimizer
    from farm.config import load_config
    from sim.evaluate import mujoco_world_for

    n = task.sim.n_steps
    rng = np.random.default_rng(3)
    complete = dataclasses.replace(task, channel=ChannelSpec(enabled=False))
    instr = random_genome(GenomeKind.INSTRUCTIONS, task.bounds, 30, rng)
    demo = load_config(Path(__file__).resolve().parent.parent / "configs" / "demo.toml")
    splines = [r.genome for r in make_optimizer(demo).ask(16)]
    randoms = [random_genome(GenomeKind.INSTRUCTIONS, task.bounds, 30, rng) for _ in range(100)]
    rows = force_table(instr, task.sim.dt, n, task.sim.t_end, task.leg.max_force)
    pw = world_for(task)
    mw = mujoco_world_for(task.with_engine(PhysicsEngine.MUJOCO))
    roll = rollout.Rollout(nthread=0)
    control = rows[None].copy()

    def pybullet_physics() -> None:
        pb.restoreState(pw.state, physicsClientId=pw.client)
        for row in rows.tolist():
            pb.setJointMotorControlArray(
                pw.body, pw.joints, pb.TORQUE_CONTROL, forces=row, physicsClientId=pw.client
            )
            pb.stepSimulation(physicsClientId=pw.client)
            pb.getLinkState(pw.body, pw.tcp_link, 0, 1, physicsClientId=pw.client)

    def mujoco_physics() -> None:
        roll.rollout(mw.model, mw.data, mw.initial, control)

    tasks = {e: complete.with_engine(e) for e in PhysicsEngine}
    cases: dict[str, dict[PhysicsEngine, object]] = {
        "physics: torque loop / rollout": {
            PhysicsEngine.PYBULLET: pybullet_physics,
            PhysicsEngine.MUJOCO: mujoco_physics,
        },
        "evaluate, instructions, complete": {
            e: (lambda t=tasks[e]: evaluate(t, instr)) for e in PhysicsEngine
        },
        "evaluate, 16 CMA-ES splines, complete": {
            e: (lambda t=tasks[e]: [evaluate(t, g) for g in splines]) for e in PhysicsEngine
        },
    }
    times = {(c, e): float("inf") for c in cases for e in PhysicsEngine}
    for _ in range(repeats):
        for c, fns in cases.items():
            for e, fn in fns.items():
                times[c, e] = min(times[c, e], best_of(fn, 3))  # type: ignore[arg-type]
    per = {"evaluate, 16 CMA-ES splines, complete": 16}
    print(f"\nTable 3: the engines on one core, {n} steps, best of {repeats}x3, interleaved")
    print(
        f"| {'case':<40} | {'PyBullet us/step':>16} | {'MuJoCo us/step':>14} | {'evals/s PB':>10} | "
        f"{'evals/s MJ':>10} | {'MJ / PB':>7} |"
    )
    print(f"|{'-' * 42}|{'-' * 18}|{'-' * 16}|{'-' * 12}|{'-' * 12}|{'-' * 9}|")
    for c in cases:
        k = per.get(c, 1)
        tp, tm = times[c, PhysicsEngine.PYBULLET] / k, times[c, PhysicsEngine.MUJOCO] / k
        print(
            f"| {c:<40} | {tp / n * 1e6:>16.2f} | {tm / n * 1e6:>14.2f} | {1 / tp:>10.1f} | "
            f"{1 / tm:>10.1f} | {tp / tm:>6.2f}x |"
        )
    rates = {}
    for e in PhysicsEngine:
        t = task.with_engine(e)
        best = float("inf")
        for _ in range(max(1, repeats // 2)):
            t0 = time.perf_counter()
            steps = sum(evaluate(t, g, record=True).steps for g in randoms)
            best = min(best, time.perf_counter() - t0)
        rates[e] = (len(randoms) / best, steps / len(randoms))
    pbr, mjr = rates[PhysicsEngine.PYBULLET], rates[PhysicsEngine.MUJOCO]
    print(
        f"| {'evaluate, channel on, 100 random':<40} | {'':>16} | {'':>14} | {pbr[0]:>10.1f} | "
        f"{mjr[0]:>10.1f} | {mjr[0] / pbr[0]:>6.2f}x |  (mean {pbr[1]:.0f} and {mjr[1]:.0f} steps)"
    )
    # a batch of genomes in one rollout call against one call each (the physics only)
    batch = np.stack(
        [force_table(g, task.sim.dt, n, task.sim.t_end, task.leg.max_force) for g in splines[:8]]
    )
    one = best_of(
        lambda: [roll.rollout(mw.model, mw.data, mw.initial, batch[i : i + 1]) for i in range(8)], repeats
    )
    together = best_of(lambda: roll.rollout(mw.model, mw.data, mw.initial, batch), repeats)
    walk_rates = walk_engines(repeats)
    print(
        f"| {'walk: 3 fuzzy robots, 10 s, 4 gaits':<40} | {'':>16} | {'':>14} | "
        f"{walk_rates[PhysicsEngine.PYBULLET]:>10.2f} | {walk_rates[PhysicsEngine.MUJOCO]:>10.2f} | "
        f"{walk_rates[PhysicsEngine.MUJOCO] / walk_rates[PhysicsEngine.PYBULLET]:>6.2f}x |"
    )
    evaluate_ms = times["evaluate, 16 CMA-ES splines, complete", PhysicsEngine.MUJOCO] / 16 * 1e3
    print(
        f"MuJoCo rollout of 8 genomes: {one / 8 * 1e3:.3f} ms each in 8 calls, {together / 8 * 1e3:.3f} ms "
        f"each in one call ({one / together:.2f}x); one evaluate of a spline genome: {evaluate_ms:.3f} ms"
    )
    del mujoco


def walk_engines(repeats: int) -> dict[PhysicsEngine, float]:
    """Walk evaluations a second on one core, each engine: configs/hexapod.toml's task (3 robots,
    10 s) and the first gaits its optimiser asks for, the engines interleaved."""
    from coordinator.optimizer import make_optimizer
    from farm.config import load_config
    from farm.task import WalkTask

    cfg = load_config(Path(__file__).resolve().parent.parent / "configs" / "hexapod.toml")
    assert isinstance(cfg.task, WalkTask)
    gaits = [r.genome for r in make_optimizer(cfg).ask(4)]
    tasks = {e: cfg.task.with_engine(e) for e in PhysicsEngine}
    for t in tasks.values():
        evaluate(t, gaits[0])  # the worlds are built once
    best = dict.fromkeys(PhysicsEngine, float("inf"))
    for _ in range(max(1, repeats // 2)):
        for e, t in tasks.items():
            t0 = time.perf_counter()
            for g in gaits:
                evaluate(t, g)
            best[e] = min(best[e], time.perf_counter() - t0)
    return {e: len(gaits) / best[e] for e in PhysicsEngine}


def ranks(x: np.ndarray) -> np.ndarray:
    order = np.argsort(x, kind="stable")
    r = np.empty(len(x))
    r[order] = np.arange(len(x))
    # average the ranks of ties (many terminated genomes share a score)
    _, inverse = np.unique(x, return_inverse=True)
    sums = np.bincount(inverse, weights=r)
    counts = np.bincount(inverse)
    return (sums / counts)[inverse]


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(ranks(a), ranks(b))[0, 1])


def correlation_table(task: EvalTask, count: int) -> None:
    rng = np.random.default_rng(1)
    complete_task = dataclasses.replace(task, channel=ChannelSpec(enabled=False))
    reference = reference_controller(task).genome
    idle = evaluate(complete_task, instruction_genome([]), record=False).fitness
    good = evaluate(complete_task, reference, record=False).fitness
    print(f"\nReference controller: complete fitness {good:.3g}; a leg that does nothing: {idle:.3f}")
    block = np.floor(reference.values[:, 0] / 0.05).astype(int)  # noise held over 50 ms
    families = {
        "random": [
            random_genome(GenomeKind.INSTRUCTIONS, task.bounds, int(rng.integers(5, 60)), rng)
            for _ in range(count)
        ],
        "good": [],
    }
    for _ in range(count):
        noise = rng.normal(0.0, rng.uniform(0.01, 0.3), size=(block.max() + 1, 3))[block, reference.joints]
        v = reference.values.copy()
        lim = np.asarray(task.leg.max_force)[reference.joints]
        v[:, 2] = np.clip(v[:, 2] + noise, -lim, lim)
        families["good"].append(instruction_genome(zip(reference.joints, *v.T, strict=True)))
    print(
        f"\nTable 2: rank correlation complete vs terminated fitness, channel {task.channel.width} m, "
        f"checked every {task.channel_check_steps} step(s)"
    )
    print(f"| {'genomes':<8} | {'n':>4} | {'terminated':>10} | {'rho hold':>8} | {'rho channel':>11} |")
    print(f"|{'-' * 10}|{'-' * 6}|{'-' * 12}|{'-' * 10}|{'-' * 13}|")
    for name, genomes in families.items():
        full = np.array([evaluate(complete_task, g, record=False).fitness for g in genomes])
        rho = {}
        term = 0
        for penalty in ExitPenalty:
            t = dataclasses.replace(task, channel=dataclasses.replace(task.channel, penalty=penalty))
            results = [evaluate(t, g, record=False) for g in genomes]
            term = sum(r.terminated for r in results)
            rho[penalty] = spearman(full, np.array([r.fitness for r in results]))
        hold, chan = rho[ExitPenalty.HOLD], rho[ExitPenalty.CHANNEL]
        share = term / len(genomes)
        print(f"| {name:<8} | {len(genomes):>4} | {share:>10.0%} | {hold:>8.3f} | {chan:>11.3f} |")


def forces_table(repeats: int) -> None:
    """Table 4: the demo's candidates, their time axis solved afresh for each or kept, interleaved."""
    import farm.forces
    from coordinator.optimizer import make_optimizer
    from farm.config import load_config

    demo = load_config(Path(__file__).resolve().parent.parent / "configs" / "demo.toml")
    task, sim = demo.task, demo.task.sim
    genomes = [r.genome for r in make_optimizer(demo).ask(52)]
    kept = farm.forces._solved

    def afresh() -> None:
        kept.cache_clear()  # every genome solves its axis, as before the cache

    def table(clear: bool) -> None:
        for g in genomes:
            if clear:
                afresh()
            force_table(g, sim.dt, sim.n_steps, sim.t_end, task.leg.max_force)

    def evaluations(clear: bool) -> None:
        for g in genomes:
            if clear:
                afresh()
            evaluate(task, g, record=True, check=False)

    evaluations(False)  # the world is built once
    print("\n| the demo's 52 CMA-ES candidates | time axis solved afresh | kept | ratio |")
    print("|---|---|---|---|")
    for name, fn, unit in (("force table", table, 1e6), ("evaluate, complete, MuJoCo", evaluations, 1e3)):
        a = b = float("inf")
        for _ in range(repeats):  # interleaved: the machine's speed moves between seconds
            a = min(a, best_of(lambda fn=fn: fn(True), 1))
            b = min(b, best_of(lambda fn=fn: fn(False), 1))
        label = "µs" if unit == 1e6 else "ms"
        each = [f"{x / len(genomes) * unit:.3f} {label}" for x in (a, b)]
        print(f"| {name} | {each[0]} | {each[1]} | {a / b:.2f}x |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--genomes", type=int, default=300, help="genomes per family in table 2")
    ap.add_argument("--width", type=float, default=None, help="channel width for table 2 (default: config)")
    ap.add_argument("--hexapod", action="store_true", help="the walk instead (walk.py --cost)")
    ap.add_argument("--engines", action="store_true", help="table 3 only: PyBullet against MuJoCo")
    ap.add_argument("--forces", action="store_true", help="table 4 only: the force table's kept time axis")
    args = ap.parse_args()
    if args.forces:
        forces_table(args.repeats)
        return
    if args.engines:
        engine_table(EvalTask(), args.repeats)
        return
    if args.hexapod:
        sys.path.insert(0, str(Path(__file__).parent))
        from walk import cost

        cost(args.repeats)
        return
    task = EvalTask()
    speed_table(task, args.repeats)
    engine_table(task, args.repeats)
    if args.width is not None:
        task = dataclasses.replace(task, channel=dataclasses.replace(task.channel, width=args.width))
    correlation_table(task, args.genomes)


if __name__ == "__main__":
    main()
