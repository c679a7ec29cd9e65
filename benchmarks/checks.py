"""What the farm does per evaluation besides the engine: checks and bytes (issue 12, docs/benchmarks.md 7).

    python benchmarks/checks.py [--record runs/demo-RUN.mcap]

Times, with timeit on this process alone: decoding and checking a result's error profile (what the
coordinator does with every result), a request's frozen dataclass built by the generated ``__init__``
and by farm/frozen.py's, a dispatch token one system call at a time and 256 at a time
(coordinator/dispatch.py), the recorder's check of a 720-sample trajectory and its SHA-256, an
evaluation's record through the feed as a map and as its JSON bytes, an evaluation through the
record's listener, and a message into the file by mcap's Writer and by the record's;
with ``--record``, chunk compression of real trajectories from that file (zstd at the mcap writer's
level and at level 1, lz4) and the chunk CRC, per trajectory.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import math
import os
import secrets
import sys
import timeit
import zlib
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

import msgpack  # noqa: E402
import numpy as np  # noqa: E402

from coordinator.dispatch import Dispatcher  # noqa: E402
from coordinator.events import EvalRequest  # noqa: E402
from farm.frozen import direct_init  # noqa: E402
from farm.termination import Cut, ErrorProfile  # noqa: E402
from farm.wire import profile_from_dict, profile_to_dict  # noqa: E402
from record.feed import check_trajectory  # noqa: E402
from record.schemas import encode_trajectory, json_message  # noqa: E402


def per_call(f: object, number: int = 5000) -> float:
    return min(timeit.repeat(f, number=number, repeat=5)) / number * 1e6  # type: ignore[arg-type]


def _evaluation_record() -> dict[str, object]:
    """An /evaluation message of the demo (CMA-ES's 24-point spline genome, a complete run, checked)."""
    from coordinator.optimizer import make_optimizer
    from farm.codec import genome_to_json
    from farm.config import load_config

    cfg = load_config(Path(__file__).resolve().parent.parent / "configs" / "demo.toml")
    genome = make_optimizer(cfg).ask(1)[0].genome
    return {
        "eval_id": 18377, "individual": 18377, "attempt": 0, "worker": "vm-22dbcc504774e382",
        "fitness": 0.0618, "error": 0.0618, "full_run": False, "terminated": False, "cut": "complete",
        "steps": 720, "channel_width": 0.05, "wall_time": 0.00083, "dispatched_at": 1766590000.123,
        "received_at": 1766590000.127, "cached": False, "genes": len(genome),
        "genome": genome_to_json(genome), "log10_fitness": -1.209, "records_k": [], "records_d2": [],
        "records_e": [], "platform": "Linux-6.8 x86_64 python 3.11.2 twins compiled", "checked": "sampled",
        "verified_by": "vm-1234",
    }  # fmt: skip


def _reply() -> float:
    """µs a task of decoding a work reply of the demo's first 13 CMA-ES candidates, as a worker does."""
    from coordinator.optimizer import make_optimizer
    from farm.config import load_config
    from farm.wire import WireTask, WorkReply, decode_work_reply, encode_work_reply

    cfg = load_config(Path(__file__).resolve().parent.parent / "configs" / "demo.toml")
    asked = make_optimizer(cfg).ask(13)
    tasks = tuple(
        WireTask(r.eval_id, 0, r.channel_width, False, r.seed, r.genome, r.bound, bytes(16)) for r in asked
    )
    data = encode_work_reply(WorkReply("run", "task", tasks, False, False, False, True, 13))
    return per_call(lambda: decode_work_reply(data, cfg.task.bounds), 2000) / len(tasks)


def _listener() -> float:
    """µs an evaluation of coordinator/listener.py's work for one result of configs/leg.toml's GP: the
    dispatch kept, the /evaluation item made and queued in a FeedOut, the engine's tell in the order."""
    from coordinator.events import Evaluated
    from coordinator.listener import RecordListener
    from coordinator.optimizer import make_optimizer
    from farm.config import load_config
    from farm.wire import WireResult
    from record.feed import FeedOut

    cfg = load_config(Path(__file__).resolve().parent.parent / "configs" / "leg.toml")
    asked = make_optimizer(cfg).ask(200)
    n = 20_000
    requests = [dataclasses.replace(asked[i % len(asked)], eval_id=i) for i in range(n)]
    profile = ErrorProfile(
        720, 300, 0.5, Cut.CHANNEL, 0.05, math.inf, (29, 59, 299), (1e-4, 2e-4, 3e-3), (0.01, 0.02, 0.5)
    )
    results = [WireResult(i, 0, profile, 0.001, None, None, bytes(16), "linux", bytes(32)) for i in range(n)]
    told = [Evaluated(r, profile, 0.5) for r in requests]
    accepted = type("Told", (), {"value": "accepted"})
    best = math.inf
    for _ in range(5):
        listener = RecordListener(None, cfg, "run", out=FeedOut("run", {}, "x.mcap", "zstd", 10**9))
        t0 = timeit.default_timer()
        for req, result, event in zip(requests, results, told, strict=True):
            listener.on_farm("dispatched", ("w1", req, 0, 0.0))
            listener.on_farm("result", ("w1", result, accepted, 0.0))
            listener.on_engine(event)
        best = min(best, (timeit.default_timer() - t0) / n * 1e6)
    return best


def _message_writes(payload: bytes) -> list[tuple[str, float]]:
    """µs a message of ``payload`` into a chunked, zstd-compressed file (level 1, record/writer.py):
    mcap's own Writer, and the record's _Writer, which writes the same bytes."""
    import io

    from mcap.writer import CompressionType, Writer

    import record.writer  # its zstd level, and its _Writer where this build has one

    def per_message(cls: type) -> float:
        def run() -> None:
            w = cls(io.BytesIO(), chunk_size=1 << 20, compression=CompressionType.ZSTD)
            w.start(profile="legfarm", library="legfarm")
            channels = [
                w.register_channel(f"/t{i}", "json", w.register_schema("s", "jsonschema", b"{}"))
                for i in range(2)
            ]
            for i in range(4000):
                w.add_message(channels[i % 2], log_time=10**18 + i, data=payload, publish_time=10**18 + i)
            w.finish()

        return per_call(run, 1) / 4000

    rows = [
        (
            f"a {len(payload):,}-byte message into the file, mcap's Writer (zstd level 1 included)",
            per_message(Writer),
        )
    ]
    if hasattr(record.writer, "_Writer"):  # not in builds before it (run with an older tree on PYTHONPATH)
        rows.append(("the same, the record's _Writer", per_message(record.writer._Writer)))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--record", default=None, help="an MCAP record whose trajectories to compress")
    args = ap.parse_args()
    steps = (9, 49, 89, 129, 169, 209, 249, 289, 329, 399)  # a run cut by its channel: ten records
    d2 = tuple((i + 1) ** 3 * 1e-5 for i in range(len(steps)))
    err = tuple(i * 1e-3 for i in range(len(steps)))
    profile = ErrorProfile(720, 400, err[-1], Cut.CHANNEL, 0.0101, float("inf"), steps, d2, err)
    wire = profile_to_dict(profile)
    rng = np.random.default_rng(0)
    traj = encode_trajectory(
        7, np.arange(720) / 240, rng.random((720, 3)), rng.random((720, 3)), rng.random((720, 3))
    )
    generated = dataclasses.dataclass(frozen=True)(
        type("Generated", (), {"__annotations__": dict(EvalRequest.__annotations__), "bound": math.inf})
    )
    direct = direct_init(
        dataclasses.dataclass(frozen=True)(
            type("Direct", (), {"__annotations__": dict(EvalRequest.__annotations__), "bound": math.inf})
        )
    )
    dispatcher = Dispatcher.__new__(Dispatcher)  # only its token pool
    dispatcher._tokens, dispatcher._token_at = b"", 0
    rows = [
        (
            "decode and check a result's error profile (ten records)",
            per_call(lambda: profile_from_dict(wire, 720, "r", 10)),
        ),
        (
            "a frozen dataclass of seven fields (EvalRequest's), the generated __init__",
            per_call(lambda: generated(1, 2, None, 0.05, False, 7), 50_000),
        ),
        (
            "the same, farm/frozen.py's direct_init",
            per_call(lambda: direct(1, 2, None, 0.05, False, 7), 50_000),
        ),
        ("a dispatch token, one getrandom call each", per_call(lambda: secrets.token_bytes(16), 50_000)),
        ("a dispatch token, 256 drawn at a time", per_call(dispatcher._token, 50_000)),
        ("(os.urandom of 16 bytes, for reference)", per_call(lambda: os.urandom(16), 50_000)),
        ("check a 720-sample trajectory (the recorder)", per_call(lambda: check_trajectory(traj, 7))),
        (f"SHA-256 of it ({len(traj):,} bytes)", per_call(lambda: hashlib.sha256(traj).digest())),
    ]
    # an evaluation's record as the feed carries it to the recorder, in batches of 100: a map, which
    # the recorder encoded as JSON itself (protocol 6), or the JSON bytes the coordinator made (7)
    evaluation = _evaluation_record()
    as_maps = [["j", 0, evaluation, 1.0]] * 100
    as_bytes = [["j", 0, json_message(evaluation), 1.0]] * 100
    packed_maps, packed_bytes = msgpack.packb(as_maps), msgpack.packb(as_bytes)
    rows += [
        (
            "an evaluation's record in the feed as a map: the coordinator packs it (protocol 6)",
            per_call(lambda: msgpack.packb(as_maps), 200) / 100,
        ),
        (
            "... the recorder unpacks it and encodes its JSON",
            per_call(lambda: [json_message(i[2]) for i in msgpack.unpackb(packed_maps)], 200) / 100,
        ),
        (
            "the same as JSON bytes: the coordinator encodes and packs it (protocol 7)",
            per_call(lambda: json_message(evaluation), 50_000)
            + per_call(lambda: msgpack.packb(as_bytes), 200) / 100,
        ),
        ("... the recorder unpacks it", per_call(lambda: msgpack.unpackb(packed_bytes), 200) / 100),
    ]
    rows += [
        ("a work reply of 13 demo tasks decoded and its genomes checked (a worker's), a task", _reply()),
        ("an evaluation through the record's listener: its dispatch, result and tell (GP leg)", _listener()),
        *_message_writes(json_message(evaluation)),
    ]
    if args.record:
        import lz4.frame
        import zstandard
        from mcap.reader import make_reader

        with open(args.record, "rb") as f:
            msgs = [
                m.data
                for _, ch, m in make_reader(f).iter_messages(topics=["/trajectory"])
                if len(m.data) > 28_000
            ]
            msgs = msgs[:36]
        chunk, n = b"".join(msgs), len(msgs)
        for name, fn in (
            ("zstd, the mcap writer's level (3)", zstandard.ZstdCompressor(level=3).compress),
            ("zstd, level 1", zstandard.ZstdCompressor(level=1).compress),
            ("lz4", lz4.frame.compress),
        ):
            rows.append(
                (
                    f"compress a real trajectory: {name}, size {len(fn(chunk)) / len(chunk):.0%}",
                    per_call(lambda fn=fn: fn(chunk), 5) / n,
                )
            )
        rows.append(("CRC-32 of a real trajectory", per_call(lambda: zlib.crc32(chunk), 20) / n))
    print("| what | µs |\n|---|---|")
    for what, us in rows:
        print(f"| {what} | {us:.2f} |" if us < 1 else f"| {what} | {us:.1f} |")


if __name__ == "__main__":
    main()
