"""What a run's record costs, and the choices behind it, measured on a real record.

    python benchmarks/record.py [--seconds 20]

A short run of the demo's configuration, in process (``farm coordinator --inprocess``), is recorded;
its messages are then written again, chunk by chunk as the MCAP writer cuts them, under each choice:

1. **Trajectories**: packed (fixed point, third differences: record/trajectory.py) against the float32
   columns of formats 1 to 4, bytes per trajectory in the message and after the chunk's compression,
   and the cost of making one.
2. **Chunk compression**: zstd at levels 1 (ours: record/writer.py sets it), 3 (the MCAP writer's
   default), 9 and 19, lz4, none; for chunks of 256 KiB, 1 MiB (ours) and 4 MiB: bytes per
   evaluation on disk, and the CPU time to compress them, per evaluation.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# benchmarks/ holds files named like the packages (sim.py); keep it off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

import lz4.frame  # noqa: E402
import zstandard  # noqa: E402

from record.reader import scan  # noqa: E402
from record.schemas import decode_trajectory  # noqa: E402
from record.trajectory import pack, pack_floats  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def recorded_run(seconds: float, out: Path) -> Path:
    config = out / "demo.toml"
    text = (ROOT / "configs" / "demo.toml").read_text()
    config.write_text(re.sub(r"max_wall_time = \d+", f"max_wall_time = {seconds:g}", text))
    record = out / "run.mcap"
    cmd = [sys.executable, "-m", "app", "coordinator", "-c", str(config), "--inprocess", "-q"]
    cmd += ["-o", str(record)]
    subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    return record


def chunks(messages: list[bytes], size: int) -> list[bytes]:
    """The messages cut as the writer cuts chunks: once the open one holds more than ``size`` bytes."""
    out, open_chunk, held = [], [], 0
    for m in messages:
        open_chunk.append(m)
        held += len(m) + 31  # a message record's header and its fields
        if held > size:
            out.append(b"".join(open_chunk))
            open_chunk, held = [], 0
    if open_chunk:
        out.append(b"".join(open_chunk))
    return out


def per_call(f: object, number: int) -> float:
    t0 = time.process_time()
    for _ in range(number):
        f()  # type: ignore[operator]
    return (time.process_time() - t0) / number


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="the recorded run's length")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = recorded_run(args.seconds, Path(tmp))
        s = scan(path)
        on_disk = path.stat().st_size
    topic = {cid: ch.topic for cid, ch in s.channels.items()}
    messages = [m.data for m in s.messages]
    packed = [m.data for m in s.messages if topic[m.channel_id] == "/trajectory"]
    n = sum(1 for m in s.messages if topic[m.channel_id] == "/evaluation")
    columns = [{k: v for k, v in decode_trajectory(d)[1].items() if len(v)} for d in packed]
    floats = [pack_floats(i, c) for i, c in enumerate(columns)]
    print(f"\nA recorded run: {n} evaluations, {on_disk / n / 1e3:.2f} KB per evaluation on disk")
    print("\n1. Trajectories, per trajectory (`python benchmarks/record.py`)\n")
    print("| encoding | in the message | after zstd (1 MiB chunks) | to make one |")
    print("|---|---|---|---|")
    for name, blobs, make in (
        ("packed, format 5", packed, lambda: pack(1, columns[0])),
        ("float32, formats 1-4", floats, lambda: pack_floats(1, columns[0])),
    ):
        raw = sum(map(len, blobs)) / len(blobs)
        zipped = sum(len(zstandard.compress(c)) for c in chunks(blobs, 1 << 20)) / len(blobs)
        print(f"| {name} | {raw / 1e3:.2f} KB | {zipped / 1e3:.2f} KB | {per_call(make, 500) * 1e6:.0f} µs |")
    print("\n2. Chunk compression of the whole record, per evaluation\n")
    print("| compression | 256 KiB chunks | 1 MiB chunks (ours) | 4 MiB chunks | CPU, 1 MiB chunks |")
    print("|---|---|---|---|---|")
    codecs = {
        "zstd 1 (ours)": zstandard.ZstdCompressor(level=1).compress,
        "zstd 3 (mcap's default)": zstandard.ZstdCompressor(level=3).compress,
        "zstd 9": zstandard.ZstdCompressor(level=9).compress,
        "zstd 19": zstandard.ZstdCompressor(level=19).compress,
        "lz4": lz4.frame.compress,
        "none": bytes,
    }
    for name, compress in codecs.items():
        cells = []
        for size in (1 << 18, 1 << 20, 1 << 22):
            cells.append(f"{sum(len(compress(c)) for c in chunks(messages, size)) / n / 1e3:.2f} KB")
        one = chunks(messages, 1 << 20)
        cpu = per_call(lambda compress=compress, one=one: [compress(c) for c in one], 3) / n  # type: ignore[misc]
        print(f"| {name} | {' | '.join(cells)} | {cpu * 1e6:.1f} µs |")


if __name__ == "__main__":
    main()
