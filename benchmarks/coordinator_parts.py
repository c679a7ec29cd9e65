"""Where the demo's coordinator spends its main thread's CPU, part by part, in a real ``make demo``.

    python benchmarks/coordinator_parts.py [--seconds 20] [--config configs/demo.toml]

1. **The parts.** ``farm coordinator --config CONFIG --local-workers 2`` runs in this process for
   ``--seconds`` of run time, its methods on the per-result path wrapped in ``time.thread_time()``
   (the main thread's CPU only: Zenoh's threads and the workers are not in it). Each row is inclusive
   (a part's own parts are in it too), per evaluation, with its calls per evaluation. The wrapping
   costs about a microsecond a call, so the total is a little above an unwrapped run's.
2. **CMA-ES alone**, on the same config in this process, no farm around it: its ask and tell per
   evaluation, against the same calls inside the demo. The demo's coordinator runs in bursts, one a
   work request, on cores the simulations have just had; the ratio says what that costs the same code
   (nearly: in the demo its tell also calls the record's listener, the ``on_engine`` row).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import re
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

# benchmarks/ holds files named like the packages (sim.py); keep it off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import coordinator.checks as checks_module  # noqa: E402
import coordinator.cmaes as cmaes_module  # noqa: E402
import coordinator.coordinator as coordinator_module  # noqa: E402
import coordinator.listener as listener_module  # noqa: E402
import farm.auth as auth_module  # noqa: E402

PARTS: list[tuple[Any, str]] = [
    (coordinator_module.Coordinator, "_on_work"),
    (coordinator_module.Coordinator, "_opened"),
    (coordinator_module, "decode_work_request"),
    (coordinator_module.Coordinator, "_on_result"),
    (coordinator_module.Coordinator, "_tell"),
    (coordinator_module.Coordinator, "_take"),
    (coordinator_module.Coordinator, "_reply"),
    (coordinator_module, "encode_work_reply"),
    (coordinator_module.Coordinator, "_serve_held"),
    (coordinator_module.Coordinator, "_emit"),
    (coordinator_module.Coordinator, "call_guarded"),
    (cmaes_module.CmaEs, "ask"),
    (cmaes_module.CmaEs, "tell"),
    (listener_module.RecordListener, "on_engine"),
    (listener_module.RecordListener, "on_farm"),
    (checks_module.Checks, "open"),
    (auth_module.Session, "seal"),
    (auth_module.Session, "open"),
]


class Parts:
    """CPU seconds and calls of each wrapped part, on the main thread only."""

    def __init__(self) -> None:
        self.seconds: collections.Counter[str] = collections.Counter()
        self.calls: collections.Counter[str] = collections.Counter()
        self.main = threading.main_thread().ident
        self.originals: list[tuple[Any, str, Callable[..., Any]]] = []

    def unwrap(self) -> None:
        for owner, name, original in reversed(self.originals):
            setattr(owner, name, original)
        self.originals.clear()

    def wrap(self, owner: Any, name: str) -> None:
        original: Callable[..., Any] = getattr(owner, name)
        self.originals.append((owner, name, original))
        label = f"{getattr(owner, '__name__', str(owner)).rsplit('.', 1)[-1]}.{name}"
        clock, seconds, calls, main = time.thread_time, self.seconds, self.calls, self.main

        def timed(*args: Any, **kwargs: Any) -> Any:
            if threading.get_ident() != main:
                return original(*args, **kwargs)
            t0 = clock()
            try:
                return original(*args, **kwargs)
            finally:
                seconds[label] += clock() - t0
                calls[label] += 1

        setattr(owner, name, timed)


def demo_parts(config: Path, seconds: float) -> tuple[int, float, Parts]:
    """Evaluations, the main thread's CPU seconds over the run, and its parts."""
    from app.cli import app

    parts = Parts()
    for owner, name in PARTS:
        parts.wrap(owner, name)
    totals: dict[str, float] = {}
    run = coordinator_module.Coordinator.run

    def run_timed(self: Any, *args: Any, **kwargs: Any) -> Any:
        t0 = time.thread_time()
        try:
            return run(self, *args, **kwargs)
        finally:
            totals["cpu"] = time.thread_time() - t0
            totals["evaluations"] = self.engine.stats.evaluations

    coordinator_module.Coordinator.run = run_timed  # type: ignore[method-assign]
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "demo.toml"
        cfg.write_text(re.sub(r"max_wall_time = \d+", f"max_wall_time = {seconds:g}", config.read_text()))
        args = ["coordinator", "--config", str(cfg), "--local-workers", "2", "-q"]
        args += ["-o", str(Path(tmp) / "demo.mcap"), "--overwrite"]
        try:
            app(prog_name="farm", args=args)
        except SystemExit as exc:
            if exc.code not in (0, None):
                raise
        finally:
            coordinator_module.Coordinator.run = run  # type: ignore[method-assign]
            parts.unwrap()
    return int(totals["evaluations"]), totals["cpu"], parts


def cmaes_alone(config: Path, generations: int = 300) -> tuple[float, float]:
    """CMA-ES's ask and tell, µs an evaluation, on the config's candidates with a stand-in fitness."""
    import numpy as np

    from coordinator.cmaes import CmaEs
    from coordinator.optimizer import make_optimizer
    from farm.config import load_config
    from farm.termination import complete_profile

    cfg = load_config(config)
    cfg = dataclasses.replace(
        cfg, engine=dataclasses.replace(cfg.engine, max_evaluations=10**12, max_wall_time=1e12)
    )
    es = make_optimizer(cfg)
    if not isinstance(es, CmaEs):
        raise SystemExit(f"{config} does not run CMA-ES")
    steps = cfg.task.sim.n_steps
    ask = tell = 0.0
    n = 0
    for _ in range(generations):
        t0 = time.thread_time()
        reqs = es.ask(10**6)
        ask += time.thread_time() - t0
        profiles = [complete_profile(1e-4 * float(np.sum(r.genome.values[:, 1] ** 2)), steps) for r in reqs]
        t0 = time.thread_time()
        for r, p in zip(reqs, profiles, strict=True):
            es.tell(r.eval_id, p)
        tell += time.thread_time() - t0
        n += len(reqs)
    return ask / n * 1e6, tell / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="the demo's run time")
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "demo.toml")
    args = ap.parse_args()
    evaluations, cpu, parts = demo_parts(args.config, args.seconds)
    per = 1e6 / max(1, evaluations)
    print(f"\n1. The coordinator's main thread in a {args.seconds:g}-s demo: {evaluations:,} evaluations,")
    print(f"{cpu * per:.1f} us of CPU an evaluation (each part inclusive of its own parts)\n")
    print("| part | us an evaluation | calls an evaluation |")
    print("|---|---|---|")
    for label, seconds in parts.seconds.most_common():
        print(f"| {label} | {seconds * per:.1f} | {parts.calls[label] / max(1, evaluations):.3f} |")
    ask, tell = cmaes_alone(args.config)
    in_demo = (parts.seconds["CmaEs.ask"] + parts.seconds["CmaEs.tell"]) * per
    print("\n2. CMA-ES alone in this process, the same config (its ask and tell, us an evaluation)\n")
    print("| where | ask | tell | both |")
    print("|---|---|---|---|")
    print(f"| alone | {ask:.1f} | {tell:.1f} | {ask + tell:.1f} |")
    demo_ask, demo_tell = parts.seconds["CmaEs.ask"] * per, parts.seconds["CmaEs.tell"] * per
    print(
        f"| in the demo | {demo_ask:.1f} | {demo_tell:.1f} | {in_demo:.1f} ({in_demo / (ask + tell):.1f}x) |"
    )


if __name__ == "__main__":
    main()
