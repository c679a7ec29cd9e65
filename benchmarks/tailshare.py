"""A CMA-ES generation shared out so that the workers end it together (coordinator/tailshare.py).

    python benchmarks/tailshare.py [--rounds 2] [--generations 25] [--demo-seconds 20]
    python benchmarks/tailshare.py --rounds 0 --demo-seconds 0 --turn-generations 0 --turn-cost-seconds 20

1. **The model.** Two workers in virtual time against a real coordinator and its real CMA-ES (the
   demo's config, checks off), asking for batches at a low water of 2 tasks as farm workers do: each
   generation's tail, from the first worker's running dry to the generation's last result, with the
   share and without it (the last batch to whoever asks). Deterministic: every machine prints the same.
2. **Two real workers, one eight times slower** (stand-in evaluations of 5 and 40 ms, real Zenoh,
   real processes; ``--hogs N`` runs N busy loops beside them, a machine as loaded as CI's), share
   on and off in alternation: the slow one's part of the evaluations, the run's time for 20
   generations, and how long the fast one waited for work (the test's run, tests/test_tailshare.py).
3. **The demo's workers' waiting** (``--demo-seconds`` > 0): configs/demo.toml with two `farm worker`
   processes beside the coordinator (the local workers are quiet; these print their last line): the
   share of their time each waited for work, with this build.
4. **A generation's end, timed** (``--demo-seconds`` > 0): the same config with the coordinator in
   this process (no record) and two `farm worker` processes; its queries are timed as they come: per
   generation, its length, the tail (from the first worker's running dry to the generation's last
   result) and the turn (from that last result's query to the answer of the worker that waited).
5. **The optimiser's part of a turn** (``--turn-generations``): the demo's CMA-ES asking a
   generation and told its last result (cma's update), in this process; the generation bounded at
   once (coordinator/cmaes.py's IntoBounds) against cma bounding its asks itself, candidate by
   candidate (its "bounds" option, as a checkpoint of the builds before runs), against cma
   keeping its archive of the candidates it handed out (as the builds before 2026-12-24's seventh
   session did), and against cma's own update in place of LeanCma's (coordinator/leancma.py; the
   builds before 2026-12-25's fourteenth session), in alternation. The state after (a digest of the
   distribution and the random state) is the same in every row: the same search, four costs.
6. **What a millisecond of the turn costs** (``--turn-cost-seconds`` > 0): the demo's config with the
   coordinator in this process (no record) and two `farm worker` processes, a busy wait of 0 and of
   5 ms added to the tell that completes each generation, in alternation: the evaluations a second
   that every worker's waiting through the turn costs.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).parent.parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]
sys.path.insert(0, str(ROOT))
from tests.test_tailshare import FAST_TASK, SLOW_TASK, _generation_tails, _slow_workers_share  # noqa: E402

MS = 1e-3


def model(generations: int) -> None:
    print("\n1. The model: a generation's tail (first worker dry -> last result), mean over generations\n")
    print("| workers' paces | shared | not shared |")
    print("|---|---|---|")
    for paces in ({"a": 1.3 * MS, "b": 1.3 * MS}, {"fast": 1.0 * MS, "slow": 3.0 * MS}):
        shared = _generation_tails(True, paces, generations)
        unshared = _generation_tails(False, paces, generations)
        label = ", ".join(f"{v / MS:.1f} ms" for v in paces.values())
        on, off = (sum(t) / len(t) / MS for t in (shared, unshared))
        print(f"| {label} | {on:.2f} ms | {off:.2f} ms |")


def heterogeneous(rounds: int, hogs: int) -> None:
    fast, slow = (float(t) / MS for t in (FAST_TASK, SLOW_TASK))
    beside = f", {hogs} CPU hogs beside them" if hogs else ""
    print(f"\n2. Two real workers, {fast:g} ms and {slow:g} ms a task, 20 CMA-ES generations of 52{beside}\n")
    print("| round | share | slow worker's part | run | fast worker waited | waited, on against off |")
    print("|---|---|---|---|---|---|")
    # a loaded machine, as CI's (pytest-xdist beside the test that runs this): busy loops at nice 0
    burn = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(hogs)]
    try:
        for r in range(1, rounds + 1):
            waits = {}
            for share in (False, True):
                with tempfile.TemporaryDirectory() as d:
                    t0 = time.monotonic()
                    part, waits[share] = _slow_workers_share(Path(d), share)
                    took = time.monotonic() - t0
                ratio = f"{waits[True] / waits[False]:.2f}" if share and waits[False] > 0 else ""
                on = "on" if share else "off"
                print(f"| {r} | {on} | {part:.1%} | {took:.2f} s | {waits[share]:.2f} s | {ratio} |")
    finally:
        for p in burn:
            p.kill()
            p.wait()


def demo_waits(seconds: float) -> None:
    print(f"\n3. The demo's config, two `farm worker` processes, {seconds:g} s: time waited for work\n")
    with tempfile.TemporaryDirectory() as d:
        cfg = Path(d) / "demo.toml"
        text = (ROOT / "configs/demo.toml").read_text()
        text = re.sub(r"max_wall_time = \d+", f"max_wall_time = {seconds:g}", text)
        cfg.write_text(re.sub(r'output = ".*"', f'output = "{d}/demo-{{run}}.mcap"', text))
        farm = [sys.executable, "-m", "app"]
        coordinator = subprocess.Popen(
            [*farm, "coordinator", "--config", str(cfg), "--listen", "tcp/127.0.0.1:7598"],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=ROOT,
        )
        workers = [
            subprocess.Popen(
                [*farm, "worker", "--connect", "tcp/127.0.0.1:7598", "--procs", "1", "--exit-after-run"],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
                cwd=ROOT,
            )
            for _ in range(2)
        ]
        out, _ = coordinator.communicate(timeout=seconds + 120)
        done = re.search(r"^done: (\d+) evaluations.*?\((\d+)/s\)", out, re.M)
        print("| worker | evaluations | waited for work | of the run |")
        print("|---|---|---|---|")
        for i, w in enumerate(workers):
            _, err = w.communicate(timeout=60)
            m = re.search(r"worker stopping: (\d+) evaluations.*; ([\d.]+) s waited for work", err)
            if m is None:
                print(f"| {i} | ? | (no last line: {err.strip().splitlines()[-1:]}) | |")
                continue
            print(f"| {i} | {m.group(1)} | {float(m.group(2)):.1f} s | {float(m.group(2)) / seconds:.0%} |")
        if done is not None:
            print(f"\nthe run: {done.group(1)} evaluations, {done.group(2)}/s")


def _with_two_workers(cfg: object, seconds: float) -> Any:
    """A run of ``cfg`` with its coordinator in this process (no record) and two `farm worker`
    processes; its summary."""
    from tests.farmkit import RunningCoordinator, WorkerProcess

    run = RunningCoordinator(cfg).start()  # type: ignore[arg-type]
    with tempfile.TemporaryDirectory() as d:
        workers = [WorkerProcess(run.endpoint, Path(d) / f"w{i}.log") for i in range(2)]
        try:
            return run.finish(timeout=seconds + 120)
        finally:
            run.close()
            for w in workers:
                w.stop()


def generation_ends(seconds: float) -> None:
    from coordinator.coordinator import Coordinator
    from coordinator.tailshare import TailShare
    from farm.config import load_config

    print(f"\n4. A generation's end, the demo's config, coordinator in process (no record), {seconds:g} s\n")
    cfg = load_config(ROOT / "configs/demo.toml")
    cfg = dataclasses.replace(cfg, engine=dataclasses.replace(cfg.engine, max_wall_time=seconds))
    queries: list[tuple[float, int]] = []  # (when, tasks held) of every query, as it came
    takes: list[tuple[float, int, int]] = []  # (when, tasks given, generations told) of every hand-out
    queried, take = TailShare.queried, Coordinator._take

    def timed_queried(self: TailShare, worker: str, now: float, buffered: int, *rest: float) -> None:
        queries.append((time.perf_counter(), buffered))
        queried(self, worker, now, buffered, *rest)  # type: ignore[arg-type]

    def timed_take(self: Coordinator, worker: str, want: int, now: float) -> tuple:
        got = take(self, worker, want, now)
        takes.append((time.perf_counter(), len(got), self.engine.stats.tournaments))
        return got

    TailShare.queried, Coordinator._take = timed_queried, timed_take  # type: ignore[method-assign]
    try:
        summary = _with_two_workers(cfg, seconds)
    finally:
        TailShare.queried, Coordinator._take = queried, take  # type: ignore[method-assign]
    # a generation ends at the hand-out after which one more generation is told; its tail starts at
    # the first query of a worker holding nothing that got nothing; its turn ends at the next hand-out
    lengths, tails, turns = [], [], []
    dry: float | None = None
    last_end: float | None = None
    q = 0
    for i, (t, given, told) in enumerate(takes):
        while q < len(queries) and queries[q][0] <= t:
            q += 1
        if i and told != takes[i - 1][2]:
            asked_at = queries[q - 1][0] if q else t
            nxt = next((tt for tt, g, _ in takes[i + 1 :] if g), None)
            if dry is not None and nxt is not None:
                tails.append(asked_at - dry)
                turns.append(nxt - asked_at)
            if last_end is not None:
                lengths.append(t - last_end)
            last_end, dry = t, None
        elif given == 0 and dry is None and q and queries[q - 1][1] == 0:
            dry = queries[q - 1][0]
    ms = 1e3
    print("| what | median | 90th percentile | mean share of a generation |")
    print("|---|---|---|---|")
    mean_length = sum(lengths) / max(1, len(lengths))
    for name, xs in (("a generation", lengths), ("its tail", tails), ("its turn", turns)):
        xs = sorted(xs)
        if not xs:
            print(f"| {name} | - | - | - |")
            continue
        median, p90, share = xs[len(xs) // 2], xs[int(0.9 * len(xs))], sum(xs) / len(xs) / mean_length
        print(f"| {name} | {median * ms:.2f} ms | {p90 * ms:.2f} ms | {share:.0%} |")
    rate = summary.evaluations / seconds
    print(f"\n{len(lengths)} generations, {summary.evaluations} evaluations ({rate:.0f}/s)")


def optimiser_turn(generations: int, rounds: int = 3) -> None:
    import numpy as np

    from coordinator.cmaes import CmaEs
    from coordinator.optimizer import make_optimizer
    from farm.config import load_config
    from farm.termination import complete_profile
    from tests.farmkit import as_builds_before

    cfg = load_config(ROOT / "configs/demo.toml")
    cfg = dataclasses.replace(
        cfg, engine=dataclasses.replace(cfg.engine, max_evaluations=10**12, max_wall_time=1e12)
    )
    steps = cfg.task.sim.n_steps

    def build(way: str) -> CmaEs:
        es = make_optimizer(cfg)
        assert isinstance(es, CmaEs)
        if way in ("archive", "cma-update"):  # cma itself, as the builds before 2026-12-25's
            es.es = es.new_cma()
        if way == "archive":  # the builds before: cma files each candidate, finds it again when told
            import cma  # loaded by make_optimizer (coordinator/cmaes.py, without matplotlib)

            es.es.sent_solutions = cma.evolution_strategy.get_CMASolutionDict(True)()
        return as_builds_before(es) if way == "cma" else es

    def timed(es: CmaEs) -> tuple[float, float, str]:
        ask = tell = 0.0
        for _ in range(generations):
            t0 = time.perf_counter()
            reqs = es.ask(10**6)
            ask += time.perf_counter() - t0
            fitness = [1e-4 * float(np.sum(r.genome.values[:, 1] ** 2)) for r in reqs]
            for r, f in zip(reqs[:-1], fitness, strict=False):
                es.tell(r.eval_id, complete_profile(f, steps))
            t0 = time.perf_counter()
            es.tell(reqs[-1].eval_id, complete_profile(fitness[-1], steps))
            tell += time.perf_counter() - t0
        return ask / generations, tell / generations, es.digest()

    print(
        f"\n5. The optimiser's part of a turn: CMA-ES, popsize {cfg.cmaes.popsize}, "
        f"{generations} generations\n"
    )
    print("| round | bounded | ask a generation | its last tell | ask + tell | state after |")
    print("|---|---|---|---|---|---|")
    labels = {
        "cma": "by cma, per candidate",
        "archive": "at once (IntoBounds), cma's archive",
        "cma-update": "at once, without cma's archive, cma's update",
        "own": "at once, cma's update by LeanCma (this build)",
    }
    for r in range(1, rounds + 1):
        for way, label in labels.items():
            ask, tell, digest = timed(build(way))
            print(
                f"| {r} | {label} | {ask * 1e3:.3f} ms | {tell * 1e3:.3f} ms "
                f"| {(ask + tell) * 1e3:.3f} ms | {digest[:12]} |"
            )


def turn_cost(seconds: float, delays_ms: tuple[float, ...] = (0.0, 5.0), rounds: int = 2) -> None:
    """What a millisecond of the turn costs: the demo's config, its coordinator in this process (no
    record) and two `farm worker` processes, with a busy wait of each delay added to the tell that
    completes a generation (the turn every worker waits through), delays alternating round by round."""
    from coordinator.cmaes import CmaEs
    from farm.config import load_config

    cfg = load_config(ROOT / "configs/demo.toml")
    cfg = dataclasses.replace(cfg, engine=dataclasses.replace(cfg.engine, max_wall_time=seconds))
    tell = CmaEs.tell
    delay = [0.0]

    def slow_tell(self: CmaEs, eval_id: int, profile: object) -> object:
        before = self.stats.tournaments
        told = tell(self, eval_id, profile)  # type: ignore[arg-type]
        if self.stats.tournaments != before and delay[0] > 0:
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < delay[0]:
                pass
        return told

    print(f"\n6. What a millisecond of the turn costs: the demo's config, {seconds:g} s a run (no record)\n")
    print("| round | busy wait added to a generation's last tell | evaluations/s | against none |")
    print("|---|---|---|---|")
    CmaEs.tell = slow_tell  # type: ignore[method-assign,assignment]
    try:
        for r in range(1, rounds + 1):
            rates: dict[float, float] = {}
            for ms in delays_ms:
                delay[0] = ms / 1e3
                rates[ms] = _with_two_workers(cfg, seconds).evaluations / seconds
                against = f"{rates[ms] / rates[delays_ms[0]]:.3f}x" if ms != delays_ms[0] else ""
                print(f"| {r} | {ms:g} ms | {rates[ms]:.0f} | {against} |")
    finally:
        CmaEs.tell = tell  # type: ignore[method-assign]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=2, help="rounds of part 2")
    ap.add_argument("--generations", type=int, default=12, help="generations of the model")
    ap.add_argument("--hogs", type=int, default=0, help="CPU-bound processes beside part 2 (a loaded CI)")
    ap.add_argument("--demo-seconds", type=float, default=20.0, help="part 3's run time (0: skip)")
    ap.add_argument("--turn-generations", type=int, default=300, help="generations of part 5 (0: skip)")
    ap.add_argument("--turn-cost-seconds", type=float, default=0.0, help="part 6's run time (0: skip)")
    args = ap.parse_args()
    print("A CMA-ES generation shared out (`python benchmarks/tailshare.py`)")
    model(args.generations)
    heterogeneous(args.rounds, args.hogs)
    if args.demo_seconds > 0:
        demo_waits(args.demo_seconds)
        generation_ends(args.demo_seconds)
    if args.turn_generations > 0:
        optimiser_turn(args.turn_generations)
    if args.turn_cost_seconds > 0:
        turn_cost(args.turn_cost_seconds)


if __name__ == "__main__":
    main()
