"""Islands (issue 12, docs/algorithm.md "Islands"): several coordinators in one run, each with its own
population and file, exchanging their best over the bus; workers serve all of them; a peer that
sends bad migrants is counted and ignored; an island that dies leaves the others going."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from farmkit import TEST_RUN_KEY, free_port, wait_until

from farm.auth import Session, island_key
from farm.bus import Keys, island_base, island_index, island_run_id, session_config
from farm.config import load_config
from farm.genome import Genome, GenomeKind, random_genes
from farm.wire import PROTOCOL_VERSION, encode_migrants
from record.reader import scan

ROOT = Path(__file__).resolve().parents[1]


def _config(tmp_path: Path, tournaments: int, seconds: float | None = None) -> Path:
    """The smoke run as two islands, each ending after ``tournaments``, or ``seconds`` of run time."""
    cfg = tmp_path / "islands.toml"
    text = (ROOT / "configs/smoke.toml").read_text()
    ending = f"max_tournaments = {tournaments}"
    if seconds is not None:
        ending += f"\nmax_wall_time = {seconds}"
    text = text.replace("max_tournaments = 1000", ending)
    cfg.write_text(text + "\n[islands]\ncount = 2\nmigration_interval = 40\nmigrants = 2\n")
    return cfg


def _records(path: Path) -> tuple[list[dict], list[dict], dict[str, dict[str, str]]]:
    s = scan(path)
    topics = {cid: ch.topic for cid, ch in s.channels.items()}
    evaluations = [json.loads(m.data) for m in s.messages if topics[m.channel_id] == "/evaluation"]
    events = [json.loads(m.data) for m in s.messages if topics[m.channel_id] == "/farm/event"]
    return evaluations, events, {m.name: dict(m.metadata) for m in s.metadata}


def _island_pid(cfg: Path, k: int) -> int | None:
    """Island ``k`` of the run of ``cfg``, not of a run another test has going at the same time."""
    pattern = re.escape(f"--config {cfg} --island {k} --run-base")
    got = subprocess.run(["pgrep", "-f", "--", pattern], capture_output=True, text=True)
    pids = [int(x) for x in got.stdout.split()]
    return pids[0] if pids else None


def test_island_run_ids_name_their_run():
    run = island_run_id("20261215T011650-d818df", 3)
    assert island_base(run) == island_base(run + "-r1") == "20261215T011650-d818df"
    assert (
        island_index(run) == island_index(run + "-r2") == 3 and island_index("20261215T011650-d818df") is None
    )


@pytest.mark.long
def test_two_islands_exchange_migrants_and_a_liar_on_the_migrant_key_is_ignored(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "run.mcap"
    # 6 s of run time, not a number of tournaments: each worker must live to serve both islands (it
    # moves on every 2 s), and on a fast day 400 tournaments on MuJoCo were over before one had moved
    log = tmp_path / "run.log"
    with log.open("w") as f:
        p = subprocess.Popen(
            [sys.executable, "-m", "app", "coordinator", "-c", str(_config(tmp_path, 10**6, 6)),
             "--listen", endpoint, "--local-workers", "2", "-o", str(out), "-q"],
            stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT,
        )  # fmt: skip
    keys = Keys()
    liar = None
    sent = 0
    try:
        deadline = time.monotonic() + 60
        while liar is None:
            try:
                liar = zenoh.open(session_config("client", connect=[endpoint]))
            except zenoh.ZError:
                assert time.monotonic() < deadline, log.read_text()
                time.sleep(0.2)

        def islands():
            got = liar.liveliness().get(keys.coordinators, timeout=1.0)
            return sorted(keys.run_of(str(r.ok.key_expr)) for r in got if r.ok is not None)

        wait_until(lambda: len(islands()) == 2, timeout=60, what="both islands' tokens")
        first = islands()[0]
        bounds = load_config(ROOT / "configs/smoke.toml").task.bounds
        rng = np.random.default_rng(1)
        joints, values = random_genes(GenomeKind.SPLINE, bounds, 3, rng)
        genes = random_genes(GenomeKind.INSTRUCTIONS, bounds, 3, rng)
        key = island_key(TEST_RUN_KEY, island_base(first))
        insider = Session(key, first, "island", sent=time.time_ns() // 1000)  # holds the run key
        stranger = Session(island_key(bytes(32), island_base(first)), first, "island", sent=insider.sent)
        spline = encode_migrants(first, [Genome(GenomeKind.SPLINE, joints, values)])  # valid, wrong kind
        poor = encode_migrants(first, [Genome(GenomeKind.INSTRUCTIONS, *genes)])  # valid, poor
        bad = [
            b"\xc1 not msgpack",
            insider.seal(
                "migrants", msgpack.packb({"v": PROTOCOL_VERSION, "run": first, "genomes": [{"kind": "x"}]})
            ),
            encode_migrants(first, [Genome(GenomeKind.INSTRUCTIONS, *genes)]),  # not sealed
            stranger.seal("migrants", poor),  # sealed without the run key
            insider.seal("migrants", spline),  # would crash the variation operators of instruction genomes
        ]
        while p.poll() is None and sent < 60:
            # island 1 listens to island 0 (a ring); between the bad ones, a flood of valid poor migrants
            liar.put(keys.migrants(first), bad[sent % 5] if sent % 2 else insider.seal("migrants", poor))
            sent += 1
            time.sleep(0.05)
    finally:
        if liar is not None:
            liar.close()
    assert p.wait(timeout=240) == 0, log.read_text()
    text = log.read_text()
    assert "2 of 2 islands ended cleanly" in text
    files = [tmp_path / "run-i0.mcap", tmp_path / "run-i1.mcap"]
    runs = set()
    for k, path in enumerate(files):
        evaluations, events, meta = _records(path)
        assert meta["run"]["island"] == str(k) and meta["run"]["islands"] == "2"
        runs.add(island_base(meta["run"]["run_id"]))
        assert max(Counter(e["eval_id"] for e in evaluations).values()) == 1
        summary = meta["summary"]
        assert int(summary["migrants_out"]) > 0 and int(summary["migrants_in"]) > 0, summary
        # the run's local workers, whose identities its router made, go unchecked on every island
        assert int(summary["trusted"]) > 0 and int(summary["checks"]) == 0, summary
        assert any(e["kind"] == "immigrated" for e in events) and any(
            e["kind"] == "emigrated" for e in events
        )
        workers = {e["worker"] for e in evaluations if not e["cached"]}
        assert len(workers) == 2  # both workers served both islands
    assert len(runs) == 1  # one run
    whole = subprocess.run(
        [sys.executable, "-m", "app", "inspect", *map(str, files), "--json"], capture_output=True, text=True
    )
    run = json.loads(whole.stdout)["run"]
    per_island = [json.loads(whole.stdout)["files"][k] for k in range(2)]
    assert run["files"] == 2 and run["evaluations"] == sum(i["evaluations"] for i in per_island)
    assert run["best_fitness"] == min(i["best_fitness"] for i in per_island) and run["run"] == runs.pop()
    report = subprocess.run(
        [sys.executable, "-m", "app", "report", *map(str, files), "-o", str(tmp_path / "report")],
        capture_output=True, text=True,
    )  # fmt: skip
    assert report.returncode == 0, report.stderr
    index = (tmp_path / "report" / "index.md").read_text()
    assert "2 islands" in index and "(run-i0/index.md)" in index and "(run-i1/index.md)" in index
    assert (tmp_path / "report" / "islands.png").stat().st_size > 10_000
    assert (tmp_path / "report" / "run-i1" / "convergence.png").exists()
    _, _, meta1 = _records(files[1])
    assert sent >= 10 and int(meta1["summary"]["bad_messages"]) >= 5  # the liar's, counted and ignored
    assert int(meta1["summary"]["migrants_dropped"]) > 0  # the flood: more than the interval lets in
    assert "Traceback" not in text


@pytest.mark.long
def test_an_island_that_dies_leaves_the_others_going(tmp_path):
    # 5 s of run time: a budget of tournaments was once over on a fast day before island 1 was killed.
    # One local worker: it serves both islands in turn, and the survivor after the loss
    cfg = _config(tmp_path, 10**6, 5)
    log = tmp_path / "run.log"
    with log.open("w") as f:
        p = subprocess.Popen(
            [sys.executable, "-m", "app", "coordinator", "-c", str(cfg),
             "--local-workers", "1", "-o", str(tmp_path / "run.mcap"), "-q"],
            stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT,
        )  # fmt: skip

    def island_one() -> int | None:
        return _island_pid(cfg, 1)

    wait_until(
        lambda: island_one() is not None and (tmp_path / "run-i1.mcap").exists(), timeout=60, what="island 1"
    )
    time.sleep(1.0)
    pid = island_one()
    assert pid is not None
    subprocess.run(["kill", "-KILL", str(pid)], check=True)
    killed_at = time.time()
    assert p.wait(timeout=240) == 1, log.read_text()
    text = log.read_text()
    assert "island 1 ended with exit code -9; the run went on without it" in text
    assert "1 of 2 islands ended cleanly" in text
    evaluations, _, meta = _records(tmp_path / "run-i0.mcap")
    assert max(Counter(e["eval_id"] for e in evaluations).values()) == 1
    s = scan(tmp_path / "run-i0.mcap")
    assert s.complete and float(meta["summary"]["wall_time"]) >= 5  # the survivor ran to its end
    assert sum(e["received_at"] > killed_at + 1 for e in evaluations) > 10  # and was served after the loss
    assert scan(tmp_path / "run-i1.mcap").messages  # the dead one's recorder closed what came


@pytest.mark.long
def test_a_dead_island_resumed_from_its_checkpoint_rejoins_the_ring(tmp_path):
    """SIGKILL of island 1, then `farm coordinator --resume` of its file through the run's router:
    it goes on as island 1 (run id RUN-i1-r1), the run's workers serve it, it takes migrants again,
    and the run's router waits for it before closing."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    # 12 s of run time (a resumed island goes on with the time its checkpoint had left): island 0 must
    # still run when the resumed island 1 comes, for migrants both ways; tournaments were once all over.
    # One local worker, serving both islands in turn: the run's workers are not what is tested here
    cfg = _config(tmp_path, 10**6, 12)
    cfg.write_text(cfg.read_text() + "\n[record]\ncheckpoint_seconds = 1\n")
    log = tmp_path / "run.log"
    with log.open("w") as f:
        parent = subprocess.Popen(
            [sys.executable, "-m", "app", "coordinator", "-c", str(cfg), "--listen", endpoint,
             "--local-workers", "1", "-o", str(tmp_path / "run.mcap"), "-q"],
            stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT,
        )  # fmt: skip
    crashed = tmp_path / "run-i1.mcap"

    def island_one() -> int | None:
        return _island_pid(cfg, 1)

    wait_until(lambda: island_one() is not None and crashed.exists(), timeout=60, what="island 1")
    time.sleep(2.5)  # a few checkpoints into its file
    pid = island_one()  # (the test of the death itself, above, kills the same way)
    assert pid is not None
    subprocess.run(["kill", "-KILL", str(pid)], check=True)
    killed_at = time.time()
    wait_until(lambda: "island 1 ended with exit code -9" in log.read_text(), timeout=30, what="the loss")
    resumed = subprocess.run(  # at once: the run's local workers stay only while an island runs
        [sys.executable, "-m", "app", "coordinator", "--resume", str(crashed), "--connect", endpoint,
         "--listen", "tcp/127.0.0.1:0", "-q"],
        stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert parent.wait(timeout=120) == 1, log.read_text()
    segment = tmp_path / "run-i1-resume1.mcap"
    evaluations, _, meta = _records(segment)
    assert meta["run"]["run_id"].endswith("-i1-r1") and meta["run"]["island"] == "1"
    assert float(meta["summary"]["wall_time"]) >= 12  # the run's time, its first segment's included
    assert sum(e["received_at"] > killed_at for e in evaluations if not e["cached"]) > 10  # served
    assert max(Counter(e["eval_id"] for e in evaluations).values()) == 1
    s = scan(segment)
    topics = {cid: ch.topic for cid, ch in s.channels.items()}
    later = [
        json.loads(m.data)
        for m in s.messages
        if topics[m.channel_id] == "/farm/event" and m.log_time > killed_at * 1e9
    ]
    assert any(e["kind"] == "immigrated" for e in later)  # island 0's migrants reach the resumed one
    assert any(e["kind"] == "emigrated" for e in later)
