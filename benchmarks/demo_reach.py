"""What ``make demo`` reaches, as evaluations -> fitness, which any machine reproduces.

    python benchmarks/demo_reach.py [--seeds 7 8 9] [--evaluations 24000] [--popsize 13 52]

Runs the demo's configuration (``configs/demo.toml``) in process (``farm coordinator --inprocess``,
one core each, two at a time) for a budget of evaluations instead of its minute, once per seed and
CMA-ES population (0: the config's own), and prints the best fitness, with its mm RMS, after each
number of evaluations. The record of each run gives the order of its evaluations, so the table does
not depend on this machine's speed; the seconds each run took are printed beside it as this
machine's, that day's.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

# benchmarks/ holds files named like the packages (sim.py); keep it off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

from farm.config import load_config  # noqa: E402
from record.reader import scan  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "configs" / "demo.toml"
MARKS = (1000, 2000, 4000, 8000, 12000, 16000, 20000, 24000, 32000, 48000)


def config_for(popsize: int, evaluations: int, folder: Path) -> Path:
    """The demo's config with a budget of evaluations (no wall time), and ``popsize`` if not 0."""
    text = re.sub(
        r"max_wall_time = \d+", f"max_wall_time = 0\nmax_evaluations = {evaluations}", DEMO.read_text()
    )
    if popsize:
        text = re.sub(r"^popsize = \d+", f"popsize = {popsize}", text, flags=re.M)
        if f"popsize = {popsize}" not in text:
            text += f"\n[cmaes]\npopsize = {popsize}\n"
    path = folder / f"demo-{popsize}.toml"
    path.write_text(text)
    return path


def best_after(record: Path, marks: tuple[int, ...]) -> dict[int, float]:
    """The best fitness after each of ``marks`` evaluations, in the order of their eval ids."""
    s = scan(record)
    topics = {cid: ch.topic for cid, ch in s.channels.items()}
    fitness = sorted(
        (e["eval_id"], e["fitness"])
        for e in (json.loads(m.data) for m in s.messages if topics[m.channel_id] == "/evaluation")
    )
    best, out = math.inf, {}
    for k, (_, f) in enumerate(fitness, 1):
        if f is not None and f < best:
            best = f
        if k in marks:
            out[k] = best
    return out


def run(cfg: Path, seed: int, folder: Path) -> tuple[dict[int, float], float]:
    out = folder / f"{cfg.stem}-{seed}.mcap"
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "app", "coordinator", "-c", str(cfg), "--inprocess", "--seed", str(seed),
         "-o", str(out), "-q"],
        check=True, capture_output=True, cwd=ROOT,
    )  # fmt: skip
    return best_after(out, MARKS), time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[7, 8, 9])
    ap.add_argument("--evaluations", type=int, default=24000)
    ap.add_argument(
        "--popsize", type=int, nargs="+", default=[0], help="CMA-ES populations (0: the config's)"
    )
    args = ap.parse_args()
    task = load_config(DEMO).task
    marks = [m for m in MARKS if m <= args.evaluations]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        cases = [(p, s) for p in args.popsize for s in args.seeds]
        cfgs = {p: config_for(p, args.evaluations, folder) for p in args.popsize}
        with ThreadPoolExecutor(2) as pool:
            results = list(pool.map(lambda c: run(cfgs[c[0]], c[1], folder), cases))
    print(
        "\nmake demo's optimiser, evaluations -> best fitness (mm RMS) (`python benchmarks/demo_reach.py`)\n"
    )
    print("| popsize | seed | " + " | ".join(f"{m:,}" for m in marks) + " | seconds here |")
    print("|---|---|" + "---|" * len(marks) + "---|")
    for (p, s), (best, seconds) in zip(cases, results, strict=True):
        cells = " | ".join(f"{best[m]:.4g} ({task.rms_mm(best[m]):.1f} mm)" for m in marks)
        print(f"| {p or 'config'} | {s} | {cells} | {seconds:.0f} |")


if __name__ == "__main__":
    main()
