"""What authentication costs (issue 23; docs/protocol.md, "Authentication"), in one run.

    python benchmarks/auth.py [--quick] [--baseline COMMIT]

1. Per message: sealing and opening a work request and its reply (keyed BLAKE2b over the body),
   for batches of 1, 8 and 64 results, and the handshake (one X25519 exchange on each side). The
   coordinator's cost per result is (open the request + seal the reply) / results in it.
2. The coordinator's capacity with no-op workers (benchmarks/throughput.py section 2: the case where
   the coordinator's own CPU is the limit, so authentication would show most): this build against
   ``--baseline`` (default 56e9c7e, protocol v5, before sessions), checked out in a temporary git
   worktree and run with this venv, alternating, ``--rounds`` times each.
3. Bounded decoding: the array-of-empty-arrays bomb (N empty arrays in N bytes) unpacked by
   `farm.wire.unpack_message` against plain `msgpack.unpackb`: time and peak memory of each.
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

import numpy as np  # noqa: E402
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey  # noqa: E402

from farm.auth import Session, answer_hello, hello, new_identity  # noqa: E402
from farm.config import FarmConfig  # noqa: E402
from farm.genome import Genome, GenomeKind, random_genes  # noqa: E402
from farm.termination import complete_profile  # noqa: E402
from farm.wire import (  # noqa: E402
    TOKEN_BYTES,
    WireResult,
    WireTask,
    WorkReply,
    WorkRequest,
    encode_work_reply,
    encode_work_request,
)

ROOT = Path(__file__).resolve().parents[1]
RUN = "20261222T000000-abcdef"
N_STEPS = 720


def _best_of(fn, n: int) -> float:
    """Seconds per call, the fastest of 5 repeats of ``n`` calls (the least disturbed by others)."""
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        times.append((time.perf_counter() - t0) / n)
    return min(times)


def _costs(k: int, member: Session, coordinator: Session, n: int) -> tuple[int, int, list[float]]:
    """Bytes of a request of ``k`` results and of its reply of ``k`` tasks, and the seconds to seal
    the request, open it, seal the reply and open it."""
    rng = np.random.default_rng(k)
    results = tuple(
        WireResult(i, 0, complete_profile(1.0, N_STEPS), 0.01, token=bytes(TOKEN_BYTES)) for i in range(k)
    )
    body = encode_work_request(WorkRequest(RUN, member.member, k, 0, results, "Linux x86_64 CPython 3.11"))
    genomes = [random_genes(GenomeKind.INSTRUCTIONS, FarmConfig().task.bounds, 12, rng) for _ in range(k)]
    tasks = tuple(
        WireTask(i, 0, 0.1, False, i, Genome(GenomeKind.INSTRUCTIONS, *g)) for i, g in enumerate(genomes)
    )
    reply = encode_work_reply(WorkReply(RUN, "0" * 64, tasks, False))
    sealed = member.seal("work", body)
    sealed_reply = coordinator.seal("work-reply", reply, 1)

    def open_request() -> None:
        coordinator.received = 0  # each open is of a number not seen before
        coordinator.open("work", sealed)

    times = [
        _best_of(lambda: member.seal("work", body), n),
        _best_of(open_request, n),
        _best_of(lambda: coordinator.seal("work-reply", reply, 1), n),
        _best_of(lambda: member.open("work-reply", sealed_reply, reply_to=1), n),
    ]
    return len(body), len(reply), times


def per_message(q: bool) -> None:
    print("\n1. Per message (µs; fastest of 5 repeats)")
    print("| results per request | request bytes | reply bytes | seal request | open request | seal reply "
          "| open reply | coordinator µs per result |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    me = new_identity("w")
    h = hello(RUN, "worker", me)
    coordinator, answer = answer_hello(RUN, h.payload(), X25519PrivateKey.generate(), bytes(32))
    member = h.finish(answer, bytes(32))
    n = 300 if q else 3000
    for k in (1, 8, 64):
        request_bytes, reply_bytes, t = _costs(k, member, coordinator, n)
        print(
            f"| {k} | {request_bytes:,} | {reply_bytes:,} | "
            + " | ".join(f"{x * 1e6:.1f}" for x in t)
            + f" | {(t[1] + t[2]) / k * 1e6:.2f} |"
        )
    own = X25519PrivateKey.generate()

    def handshake() -> None:
        hh = hello(RUN, "worker", me)
        _, a = answer_hello(RUN, hh.payload(), own, bytes(32))
        hh.finish(a, bytes(32))

    print(f"\nA whole handshake (both sides, in one process): {_best_of(handshake, n // 10) * 1e6:.0f} µs")


def capacity(q: bool, baseline: str, rounds: int) -> None:
    print(f"\n2. Coordinator capacity, no-op workers: this build against {baseline} (before sessions)")
    print("| build | round | 1 worker process, evals/s | 2 worker processes, evals/s |")
    print("|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        old = Path(tmp) / "baseline"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(old), baseline],
                       check=True, capture_output=True)  # fmt: skip
        try:
            rates: dict[str, list[tuple[float, float]]] = {"this": [], baseline: []}
            for r in range(rounds):
                for name, tree in (("this", ROOT), (baseline, old)):
                    args = [sys.executable, str(tree / "benchmarks" / "throughput.py"), "--only", "2"]
                    out = subprocess.run(
                        args + (["--quick"] if q else []), cwd=tree, capture_output=True, text=True,
                        env={"PYTHONPATH": str(tree), "PATH": "/usr/bin:/bin", "HOME": str(Path.home()),
                             "LEGFARM_RUN_KEY": bytes(range(32)).hex()},
                    )  # fmt: skip
                    found = dict(re.findall(r"^\| (\d) \| (\d+) \|$", out.stdout, re.MULTILINE))
                    if len(found) < 2:
                        raise SystemExit(
                            f"{name}: no rates in its output:\n{out.stdout}\n{out.stderr[-2000:]}"
                        )
                    pair = (float(found["1"]), float(found["2"]))
                    rates[name].append(pair)
                    print(f"| {name} | {r + 1} | {pair[0]:.0f} | {pair[1]:.0f} |")
            this, base = rates["this"], rates[baseline]
            for i, label in ((0, "1 process"), (1, "2 processes")):
                a, b = statistics.median(x[i] for x in this), statistics.median(x[i] for x in base)
                print(f"\nmedian, {label}: this {a:.0f}, {baseline} {b:.0f}: {a / b - 1:+.1%}")
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old)], check=False)


def bombs(q: bool) -> None:
    print("\n3. The array bomb: N empty arrays in N bytes")
    print("| N | unpack_message | its peak memory | msgpack.unpackb | its peak memory |")
    print("|---|---|---|---|---|")
    for n in (1_000_000,) if q else (1_000_000, 16_000_000):
        cells = []
        for how in ("farm", "plain"):
            probe = subprocess.run(
                [sys.executable, "-c", _PROBE, str(n), how], capture_output=True, text=True, cwd=ROOT
            )
            seconds, peak = probe.stdout.split()
            cells += [f"{float(seconds) * 1e3:.1f} ms", f"{float(peak):.0f} MB"]
        print(f"| {n:,} | " + " | ".join(cells) + " |")


# each bomb in a fresh process, so that its peak memory is its own
_PROBE = """
import resource, sys, time
import msgpack
from farm.wire import WireError, unpack_message
n = int(sys.argv[1]); bomb = b"\\xdd" + n.to_bytes(4, "big") + b"\\x90" * n
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter()
try:
    unpack_message(bomb, "work request") if sys.argv[2] == "farm" else msgpack.unpackb(bomb)
except WireError:
    pass
t = time.perf_counter() - t0
print(t, (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024)
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    ap.add_argument("--baseline", default="56e9c7e", help="the build to compare with (a commit)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--only", type=int, action="append", help="run only this section (repeatable)")
    args = ap.parse_args()
    sections = set(args.only or (1, 2, 3))
    if 1 in sections:
        per_message(args.quick)
    if 2 in sections:
        capacity(args.quick, args.baseline, 1 if args.quick else args.rounds)
    if 3 in sections:
        bombs(args.quick)


if __name__ == "__main__":
    main()
