"""The compiled twins (farm/compiled.py) against their pure-Python originals, side by side in one run.

    python benchmarks/twins.py [--rounds 5]

Each row times the original and the twin alternately (``--rounds`` times each, the best kept): the
spline force table of the demo's CMA-ES candidates (their time axis solved once and cached) and of
random spline genomes (solved every time), the packing of a leg's trajectory, the recorder's check
of one (its fields and varints, before it writes it), a genome's bounds check, the coordinator's
decoding and check of a work request's results, and a whole worker's
evaluation (simulation, force table and the packed trajectory it sends) on each engine. The twins
are swapped in place (the module attributes the evaluation calls), so both sides run in this process.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

# benchmarks/ holds files named like the packages (sim.py); keep it off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

import numpy as np  # noqa: E402

from coordinator.optimizer import make_optimizer  # noqa: E402
from farm import forces, genome, wire  # noqa: E402
from farm.compiled import twins  # noqa: E402
from farm.config import load_config  # noqa: E402
from farm.genome import GenomeKind, random_genome  # noqa: E402
from farm.task import PhysicsEngine  # noqa: E402
from farm.termination import Cut, profile_of  # noqa: E402
from farm.wire import WireTrajectory  # noqa: E402
from record import trajectory  # noqa: E402
from record.feed import check_trajectory  # noqa: E402
from record.schemas import encode_wire_trajectory  # noqa: E402
from sim import evaluate  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent

PURE = {
    (forces, "solve_time"): forces._solve_time,
    (forces, "spline_coefficients"): forces.spline_coefficients_numpy,
    (forces, "spline_values"): forces.spline_values_numpy,
    (trajectory, "packed_values"): trajectory.packed_values_numpy,
    (trajectory, "protobuf_fields"): trajectory.protobuf_fields_python,
    (trajectory, "varint_count"): trajectory.varint_count_numpy,
    (trajectory, "layout_fields"): trajectory.layout_fields_python,
    (genome, "first_bad_gene"): genome.first_bad_gene_numpy,
    (wire, "decoded_result"): wire.decoded_result_python,
}


@contextmanager
def originals():
    kept = {(m, name): getattr(m, name) for m, name in PURE}
    for (m, name), fn in PURE.items():
        setattr(m, name, fn)
    try:
        yield
    finally:
        for (m, name), fn in kept.items():
            setattr(m, name, fn)


def best_of(fn: Callable[[], int], rounds: int) -> tuple[float, float]:
    """(original, twin) seconds a call, the best of ``rounds`` alternating runs of each."""
    pure, fast = [], []
    for _ in range(rounds):
        for side, out in ((True, pure), (False, fast)):
            with originals() if side else _nothing():
                forces._solved.cache_clear()  # solved by the side timed
                t0 = time.perf_counter()
                n = fn()
                out.append((time.perf_counter() - t0) / n)
    return min(pure), min(fast)


@contextmanager
def _nothing():
    yield


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--evaluations", type=int, default=40, help="a round's evaluations on each engine")
    args = ap.parse_args()
    if set(twins().values()) != {"compiled"}:
        raise SystemExit(f"the twins are not all compiled here: {twins()}")
    cfg = load_config(ROOT / "configs" / "demo.toml")
    task, sim = cfg.task, cfg.task.sim
    candidates = [r.genome for r in make_optimizer(cfg).ask(52)]
    rng = np.random.default_rng(0)
    randoms = [
        random_genome(GenomeKind.SPLINE, task.bounds, int(rng.integers(3, 20)), rng) for _ in range(52)
    ]
    leg = WireTrajectory.of(evaluate(task, candidates[0], record=True, check=False).trajectory)  # type: ignore[arg-type]

    def tables(genomes: list) -> Callable[[], int]:
        def run() -> int:
            for _ in range(5):
                for g in genomes:
                    forces.force_table(g, sim.dt, sim.n_steps, sim.t_end, task.leg.max_force)
            return 5 * len(genomes)

        return run

    def packing() -> int:
        for i in range(200):
            encode_wire_trajectory(i + 1, leg)
        return 200

    packed = encode_wire_trajectory(1, leg)

    def checking() -> int:  # what the recorder does to each trajectory before it writes it
        for _ in range(200):
            check_trajectory(packed, 1, False)
        return 200

    def validating() -> int:  # what a worker does to each genome it is sent, twice
        for _ in range(20):
            for g in candidates:
                genome.validate(g, task.bounds)
        return 20 * len(candidates)

    # a work request of 13 results as a demo worker sends them (complete runs, trajectories by digest)
    profile = profile_of(np.full(sim.n_steps, 1e-4), sim.n_steps, Cut.COMPLETE, np.inf, np.inf, 0)
    results = [wire.WireResult(i, 0, profile, 0.001, None, None, bytes(16), "", bytes(32)) for i in range(13)]
    request = wire.encode_work_request(wire.WorkRequest("run", "worker", 13, 2, tuple(results), "linux"))

    def decoding() -> int:  # what the coordinator does to each work request
        for _ in range(200):
            wire.decode_work_request(request, sim.n_steps, 0)
        return 200 * len(results)

    def evaluations(engine: PhysicsEngine) -> Callable[[], int]:
        t = task.with_engine(engine)
        evaluate(t, candidates[0], record=True, check=False)  # the world is built once

        def run() -> int:
            for i in range(args.evaluations):
                r = evaluate(t, candidates[i % len(candidates)], record=True, check=False)
                encode_wire_trajectory(i + 1, WireTrajectory.of(r.trajectory))  # type: ignore[arg-type]
            return args.evaluations

        return run

    rows = [
        ("force table, the demo's CMA-ES candidates (time axis cached)", tables(candidates)),
        ("force table, random spline genomes (time axis solved)", tables(randoms)),
        (f"packing a leg's trajectory ({len(leg)} samples, 10 columns)", packing),
        ("the recorder's check of a packed trajectory (its fields and varints)", checking),
        ("a genome's bounds checked (validate), the demo's CMA-ES candidates", validating),
        ("a result decoded and checked (the coordinator's), a request of 13", decoding),
        ("an evaluation with its packed trajectory, MuJoCo", evaluations(PhysicsEngine.MUJOCO)),
        ("an evaluation with its packed trajectory, PyBullet", evaluations(PhysicsEngine.PYBULLET)),
    ]
    print(f"\nCompiled twins against the originals, best of {args.rounds} (`python benchmarks/twins.py`)\n")
    print("| what | original | twin | original / twin |")
    print("|---|---|---|---|")
    for what, fn in rows:
        pure, fast = best_of(fn, args.rounds)
        print(f"| {what} | {pure * 1e6:.0f} us | {fast * 1e6:.0f} us | {pure / fast:.2f}x |")


if __name__ == "__main__":
    main()
