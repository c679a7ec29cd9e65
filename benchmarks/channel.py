"""How the fitness channel settings change a run: best complete fitness and simulation cost.

    python benchmarks/channel.py [--evaluations 3000 | --seconds 8] [--seeds 3]

Each setting runs configs/smoke.toml in process (sequential evaluations, one core) for the same
number of evaluations, or the same wall time (the fair test of premature termination, which buys
more evaluations per second), and seeds; the table shows the honest best (complete evaluation)
reached, the evaluations done, the steps simulated per evaluation and the wall time.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

from coordinator.inprocess import run_inprocess  # noqa: E402
from farm.config import FarmConfig, load_config  # noqa: E402
from farm.task import ChannelSpec, ExitPenalty  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def settings(base: FarmConfig) -> dict[str, FarmConfig]:
    def with_(channel: ChannelSpec, adaptive: bool = False) -> FarmConfig:
        engine = dataclasses.replace(base.engine, adaptive_channel=adaptive)
        return dataclasses.replace(base, task=dataclasses.replace(base.task, channel=channel), engine=engine)

    return {
        "off (complete evaluations)": with_(ChannelSpec(enabled=False)),
        "5 cm, every step, hold": with_(ChannelSpec(width=0.05)),
        "10 cm, every step, hold": with_(ChannelSpec(width=0.10)),
        "10 cm, every step, channel": with_(ChannelSpec(width=0.10, penalty=ExitPenalty.CHANNEL)),
        "10 cm, every 1/15 s, hold": with_(ChannelSpec(width=0.10, check_interval=1 / 15)),
        "adaptive from 10 cm, target 50 %": with_(ChannelSpec(width=0.10), adaptive=True),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--evaluations", type=int, default=3000)
    ap.add_argument("--seconds", type=float, default=None, help="equal wall time per run instead")
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    base = load_config(ROOT / "configs" / "smoke.toml")
    if args.seconds is not None:
        limit = {"max_wall_time": args.seconds}
        what = f"{args.seconds:g} s per run"
    else:
        limit = {"max_evaluations": args.evaluations}
        what = f"{args.evaluations} evaluations per run"
    base = dataclasses.replace(base, engine=dataclasses.replace(base.engine, max_tournaments=10**9, **limit))
    print(f"\nChannel settings, configs/smoke.toml, {what}, seeds 1..{args.seeds}")
    print("| setting | best complete fitness (mean, per seed) | evaluations | steps / evaluation | s / run |")
    print("|---|---|---|---|---|")
    for label, cfg in settings(base).items():
        bests, steps, walls, counts = [], [], [], []
        for seed in range(1, args.seeds + 1):
            simulated: list[int] = []  # steps of every evaluation
            t0 = time.perf_counter()
            summary = run_inprocess(cfg.with_seed(seed), evaluate=_counting_evaluate(simulated))
            walls.append(time.perf_counter() - t0)
            bests.append(summary.best_fitness)
            counts.append(summary.evaluations)
            steps.append(sum(simulated) / max(1, len(simulated)))
        per_seed = ", ".join(f"{b:.3f}" for b in bests)
        print(
            f"| {label} | {statistics.mean(bests):.3f} ({per_seed}) | {statistics.mean(counts):.0f} | "
            f"{statistics.mean(steps):.0f} | {statistics.mean(walls):.1f} |"
        )


def _counting_evaluate(simulated: list[int]):  # type: ignore[no-untyped-def]
    from sim import evaluate

    def run(task, req):  # type: ignore[no-untyped-def]
        r = evaluate(task, req.genome, record=False, check=not req.complete)
        simulated.append(r.steps)
        return r

    return run


if __name__ == "__main__":
    main()
