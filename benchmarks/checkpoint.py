"""How big a checkpoint is and how long it takes to make (coordinator/checkpoint.py), as a run grows.

    python benchmarks/checkpoint.py [--evaluations 6000] [--config configs/leg.toml]

An in-process run of the config (real PyBullet), with a checkpoint taken every ``--every`` seconds;
each row is one checkpoint: the evaluations so far, the encoded size, the time to encode it and the
time to decode it again.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

from coordinator.checkpoint import decode, take  # noqa: E402
from coordinator.inprocess import run_inprocess  # noqa: E402
from farm.config import load_config  # noqa: E402
from record.schemas import seal_checkpoint  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=Path("configs/leg.toml"))
    ap.add_argument("--evaluations", type=int, default=6000)
    ap.add_argument("--every", type=float, default=5.0, help="seconds between checkpoints")
    args = ap.parse_args()
    cfg = load_config(args.config)
    cfg = dataclasses.replace(cfg, engine=dataclasses.replace(cfg.engine, max_evaluations=args.evaluations))
    print(f"{args.config}: population {cfg.engine.population}, cache {cfg.engine.cache_size} genomes")
    print("| evaluations | cache entries | size, MB | encode, ms | decode, ms |")
    print("|---|---|---|---|---|")

    def checkpoint(engine: object, elapsed: float) -> None:
        t0 = time.perf_counter()
        blob = seal_checkpoint(take("bench", cfg, engine, elapsed, {}), 0)
        t1 = time.perf_counter()
        decode(blob)
        t2 = time.perf_counter()
        stats = engine.stats  # type: ignore[attr-defined]
        cache = len(getattr(engine, "_cache", ()))
        print(
            f"| {stats.evaluations} | {cache} | {len(blob) / 1e6:.2f} | {(t1 - t0) * 1e3:.0f} "
            f"| {(t2 - t1) * 1e3:.0f} |"
        )

    run_inprocess(cfg, checkpoint=checkpoint, checkpoint_seconds=args.every)


if __name__ == "__main__":
    main()
