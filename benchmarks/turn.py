"""The turn at each CMA-ES generation's end in ``make demo``, as its coordinator sees it: every worker
waits through it (docs/benchmarks.md, "The generation's turn").

    python benchmarks/turn.py [--seconds 30]                       # this tree, one run
    python benchmarks/turn.py --trees /tmp/before,. --rounds 2     # builds side by side, alternating

The demo as ``make demo`` runs it (configs/demo.toml, two local workers, the recorder process), for
``--seconds`` of run time, with the coordinator's methods wrapped in this process to time each
generation's turn: from the start of handling the work request whose results end a generation to
the moment two workers have been sent tasks of the next one (their replies returned from Zenoh),
and its parts: the request's decoding to cma's tell (the results told), the tell (coordinator/
leancma.py), from it to the end of the next generation's ask, from there to the first reply with
tasks, and from the first to the second. Medians and means in milliseconds. ``--trees`` runs this
script in each git worktree given (its code first on PYTHONPATH, its compiled twins copied in by
whoever made it), round after round, and prints the rows side by side.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
# not this folder: benchmarks/record.py would stand for the record package (the tree on PYTHONPATH,
# or the installed one, is imported instead)
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]
PARTS = ("turn", "decode to tell", "tell", "tell to ask", "ask to first reply", "first to second reply")


def _instrument(events: list[tuple[Any, ...]], seen: dict[str, Any]) -> None:
    """Wrap the coordinator's request handling, its replies and LeanCma's tell and ask to log times
    (``seen`` gets the coordinator)."""
    import coordinator.coordinator as cc

    coordinator = cc.Coordinator
    on_work, reply, decode = coordinator._on_work, coordinator._reply, cc.decode_work_request

    def timed_on_work(self: Any, q: Any) -> None:
        seen["coordinator"] = self
        before, t = self.engine.stats.tournaments, time.perf_counter()
        on_work(self, q)
        if self.engine.stats.tournaments > before:  # this request's results ended a generation
            events.append(("end", t))

    def timed_reply(self: Any, q: Any, r: Any, session: Any, seq: int) -> None:
        reply(self, q, r, session, seq)
        if r.tasks:
            events.append(("reply", time.perf_counter(), session.member))

    def timed_decode(*args: Any, **kwargs: Any) -> Any:
        events.append(("decode", time.perf_counter()))
        return decode(*args, **kwargs)

    coordinator._on_work, coordinator._reply = timed_on_work, timed_reply  # type: ignore[method-assign]
    cc.decode_work_request = timed_decode  # type: ignore[assignment]
    try:
        from coordinator.leancma import LeanCma
    except ImportError:  # a build before LeanCma: cma's own object, not timed apart
        return
    tell, ask = LeanCma.tell, LeanCma.ask

    def timed_tell(self: Any, *args: Any, **kwargs: Any) -> Any:
        events.append(("tell", time.perf_counter()))
        out = tell(self, *args, **kwargs)
        events.append(("told", time.perf_counter()))
        return out

    def timed_ask(self: Any, *args: Any, **kwargs: Any) -> Any:
        out = ask(self, *args, **kwargs)
        events.append(("asked", time.perf_counter()))
        return out

    LeanCma.tell, LeanCma.ask = timed_tell, timed_ask  # type: ignore[method-assign]


def turns(events: list[tuple[Any, ...]]) -> dict[str, list[float]]:
    """Each generation's turn and its parts (seconds), from the logged times."""
    ordered = sorted(events, key=lambda e: e[1])
    out: dict[str, list[float]] = {p: [] for p in PARTS}
    for i, e in enumerate(ordered):
        if e[0] != "end":
            continue
        t: dict[str, float] = {"end": e[1]}
        workers: list[str] = []
        for f in ordered[i + 1 :]:
            if f[0] == "end":
                break
            if f[0] == "reply" and f[2] not in workers:
                workers.append(f[2])
                t[f"reply{len(workers)}"] = f[1]
                if len(workers) == 2:
                    break
            elif f[0] in ("decode", "tell", "told", "asked") and f[0] not in t:
                t[f[0]] = f[1]
        if "reply2" not in t:
            continue  # one worker only had work at this generation's start
        out["turn"].append(t["reply2"] - t["end"])
        out["first to second reply"].append(t["reply2"] - t["reply1"])
        if all(k in t for k in ("decode", "tell", "told", "asked")):
            out["decode to tell"].append(t["tell"] - t["decode"])
            out["tell"].append(t["told"] - t["tell"])
            out["tell to ask"].append(t["asked"] - t["told"])
            out["ask to first reply"].append(t["reply1"] - t["asked"])
    return out


def _summary(values: dict[str, list[float]], evaluations: int, wall: float) -> dict[str, Any]:
    def stats(xs: list[float]) -> tuple[float, float] | None:
        return (sorted(xs)[len(xs) // 2] * 1e3, sum(xs) / len(xs) * 1e3) if xs else None

    return {
        "parts": {p: stats(xs) for p, xs in values.items()},
        "generations": len(values["turn"]),
        "rate": evaluations / wall,
    }


def run_here(seconds: float) -> dict[str, Any]:
    """One demo in this process (the coordinator's side; its workers and recorder are processes)."""
    events: list[tuple[Any, ...]] = []
    seen: dict[str, Any] = {}
    _instrument(events, seen)
    from app.cli import app

    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "demo.toml"
        text = (Path.cwd() / "configs" / "demo.toml").read_text()
        config.write_text(re.sub(r"max_wall_time = \d+", f"max_wall_time = {seconds:g}", text))
        args = [
            "coordinator",
            "--config",
            str(config),
            "--local-workers",
            "2",
            "-o",
            f"{tmp}/demo.mcap",
            "-q",
        ]
        try:
            app(args, standalone_mode=False)
        except SystemExit as exc:
            if exc.code not in (0, None):
                raise
    c = seen["coordinator"]
    return _summary(turns(events), c.engine.stats.evaluations, c.elapsed())


def run_in(tree: Path, seconds: float) -> dict[str, Any]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--seconds", str(seconds), "--json"]
    got = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=seconds + 300)
    line = next((x for x in got.stdout.splitlines() if x.startswith("TURN ")), None)
    if line is None:
        raise SystemExit(f"the run in {tree} failed:\n{got.stdout}\n{got.stderr}")
    return json.loads(line[5:])


def print_table(rows: list[tuple[str, int, dict[str, Any]]], seconds: float) -> None:
    print(f"\nThe turn of make demo's generations (`python benchmarks/turn.py`, {seconds:g} s each)\n")
    print("| tree | round | evaluations/s | generations | " + " | ".join(PARTS) + " |")
    print("|---|---|---|---|" + "---|" * len(PARTS))
    for tree, r, got in rows:
        cells = [
            "-" if got["parts"][p] is None else "{:.2f} ({:.2f})".format(*got["parts"][p]) for p in PARTS
        ]
        print(f"| {tree} | {r} | {got['rate']:.0f} | {got['generations']} | " + " | ".join(cells) + " |")
    print("\nEach cell: median (mean), ms. The turn: from handling the request that ends a generation to")
    print("the second worker's reply with tasks of the next one.")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=30.0, help="each demo's run time")
    ap.add_argument("--trees", help="comma-separated worktrees to run side by side (default: this process)")
    ap.add_argument("--rounds", type=int, default=2, help="with --trees: rounds of them")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # one run's figures (--trees)
    args = ap.parse_args()
    if not args.trees:
        got = run_here(args.seconds)
        if args.json:
            print("TURN " + json.dumps(got))
        else:
            print_table([(".", 1, got)], args.seconds)
        return
    trees = [Path(t).resolve() for t in args.trees.split(",")]
    rows = [(str(tree), r + 1, run_in(tree, args.seconds)) for r in range(args.rounds) for tree in trees]
    print_table(rows, args.seconds)


if __name__ == "__main__":
    main()
