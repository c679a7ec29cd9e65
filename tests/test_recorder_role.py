"""The recorder role (issue 12, record/feed.py): the MCAP written by a `farm recorder` process from
the bus, exactly once per evaluation, with trajectories taken only by digest; a recorder that dies is
replaced and the record goes on; no recorder means no new work (back-pressure)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from coordinator.checkpoint import last_in
from farm.bus import Keys, direct_link_config, session_config
from farm.wire import WireError
from record.feed import FeedOut, TrajectoryMatcher, digest, encode_record_query, encode_trajectories
from record.reader import scan
from record.recorder import PULL_INTERVAL
from record.schemas import decode_trajectory, encode_trajectory
from tests.farmkit import free_port, smoke_config_file, start_farm, wait_until
from worker.worker import _has_subscriber

ROOT = Path(__file__).resolve().parents[1]


# -- pure parts -------------------------------------------------------------------------------------
def _feed(max_backlog: int = 10_000) -> FeedOut:
    return FeedOut("run-1", {"run": {"run_id": "run-1"}, "config": {}}, "x.mcap", "zstd", max_backlog)


def _answer(feed: FeedOut, nxt: int | None, ack: int) -> dict:
    return msgpack.unpackb(feed.answer(encode_record_query(nxt, ack), "rec"), raw=False)


def test_a_batch_item_the_recorder_cannot_write_costs_only_itself(tmp_path, caplog):
    """The feed's JSON messages are their bytes (protocol 7): a map where the bytes belong (what a
    coordinator of protocol 6 sent), an unknown item, an unreadable batch are each dropped and
    counted; the good items around them are written."""
    from farm.config import FarmConfig
    from record.recorder import Recorder
    from record.writer import McapOut

    session = zenoh.open(session_config("peer", listen=["tcp/127.0.0.1:0"]))
    try:
        rec = Recorder(session, Keys())
        path = tmp_path / "r.mcap"
        rec.out = McapOut(path, FarmConfig(), {"run": {}, "config": {}})
        good = ["j", 0, b'{"eval_id":1}', 1.0]
        as_map = ["j", 0, {"eval_id": 2}, 2.0]
        code = next(i for i, t in enumerate(rec_topics()) if t == "/evaluation")
        good[1] = as_map[1] = code
        with caplog.at_level("WARNING", logger="farm.recorder"):
            rec._apply_batch(0, msgpack.packb([good, as_map, ["zz"], good], use_bin_type=True))
            rec._apply_batch(1, b"\xc1 not msgpack")
        rec.out.close(None)
    finally:
        session.close()
    assert rec.evaluations == 2 and rec.bad_items == 3 and rec.batches == 2
    # the first of a kind is named (the log says one of a kind every few seconds; the count has all)
    assert "must be JSON bytes, not dict" in caplog.text and "record batch 1 cannot be read" in caplog.text
    written = [json.loads(m.data) for m in _messages(path, "/evaluation")]
    assert written == [{"eval_id": 1}, {"eval_id": 1}]


def rec_topics() -> tuple[str, ...]:
    from record.feed import JSON_TOPICS

    return JSON_TOPICS


def _messages(path: Path, topic: str) -> list:
    from mcap.reader import make_reader

    with path.open("rb") as f:
        return [m for _, ch, m in make_reader(f).iter_messages() if ch.topic == topic]


def test_the_feed_keeps_every_batch_until_the_recorder_has_flushed_it():
    feed = _feed()
    feed.json("/evaluation", {"eval_id": 1}, 1.0)
    feed.flush()  # batch 0
    feed.json("/evaluation", {"eval_id": 2}, 2.0)  # open: sealed by the next query
    first = _answer(feed, None, 0)
    assert first["start"]["path"] == "x.mcap" and [b[0] for b in first["batches"]] == [0, 1]
    items = msgpack.unpackb(first["batches"][0][1], raw=False)
    assert items[0][0] == "j" and items[0][2] == b'{"eval_id":1}' and items[-1] == ["f"]
    # a recorder that died before flushing batch 1: its successor starts at the first unacknowledged
    again = _answer(feed, None, 1)
    assert [b[0] for b in again["batches"]] == [1] and feed.backlog() == 1
    assert _answer(feed, 2, 2)["batches"] == [] and feed.backlog() == 0
    feed.close({"evaluations": "2"})
    assert not feed.drained()
    assert [b[0] for b in _answer(feed, 2, 2)["batches"]] == [2]
    _answer(feed, 3, 3)
    assert feed.drained()


def test_the_feed_refuses_queries_that_make_no_sense():
    feed = _feed()
    with pytest.raises(WireError, match="beyond the last batch"):
        feed.answer(encode_record_query(0, 5), "rec")
    with pytest.raises(WireError, match="ack = -1"):
        feed.answer(encode_record_query(0, -1), "rec")
    with pytest.raises(WireError, match="protocol version"):
        feed.answer(msgpack.packb({"v": 1, "next": 0, "ack": 0}), "rec")
    with pytest.raises(WireError, match="not valid msgpack"):
        feed.answer(b"\xc1garbage", "rec")


def test_past_the_backlog_limit_no_new_work_goes_out():
    feed = _feed(max_backlog=3)
    assert not feed.may_dispatch()  # no recorder has come yet
    feed.stats.recorders_seen.add("rec")
    assert feed.may_dispatch()
    for i in range(4):
        feed.json("/evaluation", {"eval_id": i}, float(i))
    assert not feed.may_dispatch()
    _answer(feed, 0, 0)  # sealed, not yet acknowledged: still waiting
    assert not feed.may_dispatch()
    _answer(feed, 1, 1)
    assert feed.may_dispatch()


def _payload(eval_id: int, n: int = 50, value: float = 0.0) -> bytes:
    t = np.linspace(0, 1, n, dtype=np.float32)
    cols = np.full((n, 3), value, dtype=np.float32)
    return encode_trajectory(eval_id, t, cols, cols, cols)


def test_a_trajectory_is_written_only_under_the_digest_an_accepted_evaluation_claims():
    written: list[int] = []
    now = [0.0]
    m = TrajectoryMatcher(lambda e, p, t, r: written.append(e), wait=10.0, clock=lambda: now[0])
    real_1, real_2 = _payload(1), _payload(2)
    m.arrive(real_1)
    m.expect(1, digest(real_1), 1.0, None)  # arrived first
    m.expect(2, digest(real_2), 2.0, None)
    m.arrive(_payload(2, value=9.0))  # a liar's trajectory for evaluation 2: another digest
    m.arrive(real_2)  # claimed second
    m.arrive(real_2)  # and again: nobody claims it twice
    assert written == [1, 2]
    m.expect(3, digest(_payload(3)), 3.0, None)  # never comes
    now[0] = 11.0
    m.expire()
    st = m.stats
    assert (st.expected, st.written, st.missing) == (3, 2, 1)
    assert st.unclaimed == 2  # the liar's, and the repeat


def test_bytes_that_match_a_claimed_digest_but_are_no_trajectory_are_dropped_not_fatal():
    """A buggy or lying worker reports the digest of garbage (or of another evaluation's trajectory)."""
    written: list[int] = []
    m = TrajectoryMatcher(lambda e, p, t, r: written.append(e))
    for eval_id, payload in ((1, b"\xff\xfe garbage"), (2, _payload(3)), (4, _payload(4, n=0))):
        m.expect(eval_id, digest(payload), 1.0, 0.5)  # a new best: it would be replayed
        m.arrive(payload)
    m.expect(5, digest(_payload(5)), 1.0, None)
    m.arrive(_payload(5))
    assert written == [5] and m.stats.bad == 3


def test_the_matcher_drops_the_oldest_unclaimed_trajectories_past_its_memory():
    m = TrajectoryMatcher(lambda *a: None, max_bytes=3 * len(_payload(1)))
    for i in range(5):
        m.arrive(_payload(i + 1))
    assert m.stats.dropped == 2


# -- through the real parts -------------------------------------------------------------------------
def _records(path: Path) -> tuple[list[dict], list[bytes], dict[str, dict[str, str]]]:
    s = scan(path)
    topics = {cid: ch.topic for cid, ch in s.channels.items()}
    evaluations = [json.loads(m.data) for m in s.messages if topics[m.channel_id] == "/evaluation"]
    trajectories = [bytes(m.data) for m in s.messages if topics[m.channel_id] == "/trajectory"]
    return evaluations, trajectories, {m.name: dict(m.metadata) for m in s.metadata}


def test_a_run_recorded_by_the_local_recorder_process_has_each_evaluation_and_trajectory_once(tmp_path):
    out = tmp_path / "run.mcap"
    cfg = smoke_config_file(tmp_path, 400)
    log = tmp_path / "coordinator.log"
    p = start_farm("coordinator", "-c", str(cfg), "--local-workers", "2", "-o", str(out), "-q", log=log)
    assert p.wait(timeout=180) == 0, log.read_text()
    evaluations, trajectories, meta = _records(out)
    ids = Counter(e["eval_id"] for e in evaluations)
    assert ids and max(ids.values()) == 1
    simulated = {e["eval_id"] for e in evaluations if not e["cached"]}
    traj_ids = Counter(decode_trajectory(t)[0] for t in trajectories)
    assert max(traj_ids.values()) == 1 and set(traj_ids) == simulated  # none missing, none extra
    rec = meta["recording"]
    assert rec["ended"] == "true" and rec["trajectories_missing"] == "0" and rec["bad_items"] == "0"
    assert int(meta["summary"]["evaluations"]) == len(simulated)
    # a recorder that keeps up pulls the feed every PULL_INTERVAL, not as soon as it has written
    pulls, seconds = int(rec["pulls"]), float(rec["pulling_seconds"])
    assert 1 <= pulls <= seconds / PULL_INTERVAL + 3, (pulls, seconds)
    cp, _ = last_in(out)  # the checkpoint sealed by the recorder covers what precedes it
    assert cp.engine.stats.evaluations == len(simulated)
    assert "recorded" in log.read_text()


def _local_processes(parent: int) -> dict[str, int]:
    """The roles of ``parent``'s `farm` children (worker, recorder) with each one's nice value."""
    found: dict[str, int] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:  # ended meanwhile
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        if int(fields[1]) == parent and b"app" in argv:
            role = argv[argv.index(b"app") + 1].decode()
            if role != "coordinator":  # a child forked but not yet exec'd still has the parent's argv
                found[role] = int(fields[16])
    return found


def test_the_local_recorder_runs_below_the_local_workers_so_that_it_takes_only_the_gaps(tmp_path):
    """Its work can wait (the feed's batches, the trajectories' 30 s), the workers' cannot: on cores
    they share, it must not take theirs (app/local_processes.py)."""
    cfg = smoke_config_file(tmp_path, 300)
    log = tmp_path / "coordinator.log"
    out = tmp_path / "run.mcap"
    p = start_farm("coordinator", "-c", str(cfg), "--local-workers", "1", "-o", str(out), "-q", log=log)
    try:
        seen: dict[str, int] = {}
        wait_until(
            lambda: bool(seen.update(_local_processes(p.pid)) or {"worker", "recorder"} <= set(seen)),
            timeout=60,
            what="the local worker and recorder processes",
        )
        base = os.getpriority(os.PRIO_PROCESS, 0)  # os.nice adds to the caller's (CI may run niced)
        assert seen == {"worker": min(19, base + 5), "recorder": 19}
    finally:
        assert p.wait(timeout=180) == 0, log.read_text()


def _local_argv(parent: int) -> dict[str, list[str]]:
    """The command lines of ``parent``'s `farm` children, by role (worker, recorder)."""
    found: dict[str, list[str]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            argv = [a.decode() for a in (entry / "cmdline").read_bytes().split(b"\0") if a]
        except OSError:  # ended meanwhile
            continue
        if int(stat[stat.rindex(")") + 2 :].split()[1]) != parent or "app" not in argv:
            continue
        role = argv[argv.index("app") + 1]
        if role != "coordinator":  # a child forked but not yet exec'd still has the parent's argv
            found[role] = argv
    return found


def _option(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv else None


def test_the_local_workers_send_their_trajectories_straight_to_the_local_recorder(tmp_path):
    """The default topology keeps trajectories out of the coordinator's process: its local recorder
    listens on a loopback port of its own, and its local workers publish there (issue 25)."""
    cfg = smoke_config_file(tmp_path, 300)
    log = tmp_path / "coordinator.log"
    out = tmp_path / "run.mcap"
    p = start_farm("coordinator", "-c", str(cfg), "--local-workers", "1", "-o", str(out), "-q", log=log)
    try:
        seen: dict[str, list[str]] = {}
        wait_until(
            lambda: bool(seen.update(_local_argv(p.pid)) or {"worker", "recorder"} <= set(seen)),
            timeout=60,
            what="the local worker and recorder processes",
        )
        listen = _option(seen["recorder"], "--listen")
        assert listen is not None and listen.startswith("tcp/127.0.0.1:")
        assert _option(seen["worker"], "--recorder-connect") == listen
        assert _option(seen["worker"], "--connect") != listen  # the work itself still goes to the coordinator
    finally:
        assert p.wait(timeout=180) == 0, log.read_text()
    assert scan(out).complete
    _, _, meta = _records(out)
    assert meta["recording"]["trajectories_missing"] == "0"


def _worker_trajectory_counts(log: Path) -> tuple[int, int]:
    """(straight to the recorder, through the router) from a `farm worker` log's last line."""
    line = next(x for x in reversed(log.read_text().splitlines()) if "trajectories published" in x)
    words = line.split("trajectories published: ", 1)[1].split()
    return int(words[0]), int(words[words.index("recorder,") + 1])


def test_a_direct_link_to_a_port_that_never_answers_closes_within_its_handshake_timeout():
    """A worker's link to the recorder's port, held by something that accepts TCP and never speaks
    Zenoh: the handshake is given up after DIRECT_LINK_OPEN_TIMEOUT_MS, so the session closes (a
    worker's exit). On Zenoh's own 10-s handshake timeout its close gave up with an error instead."""
    from farm.bus import DIRECT_LINK_OPEN_TIMEOUT_MS

    assert DIRECT_LINK_OPEN_TIMEOUT_MS < 10_000  # under Zenoh's close timeout, with room
    squatter = socket.socket()
    squatter.bind(("127.0.0.1", 0))
    squatter.listen()
    try:
        session = zenoh.open(direct_link_config([], [f"tcp/127.0.0.1:{squatter.getsockname()[1]}"]))
        time.sleep(0.2)  # its handshake under way
        closing = threading.Thread(target=session.close, daemon=True)
        closing.start()
        # a liveness bound, not a speed target: the handshake's 2 s against Zenoh's 10, which held
        # the close for all of them (and sometimes ended it with "close operation timed out!")
        closing.join(timeout=7.0)
        assert not closing.is_alive(), "the session's close waited out Zenoh's own handshake timeout"
    finally:
        squatter.close()


@pytest.mark.long
@pytest.mark.parametrize("case", ["straight", "nobody there", "port taken"])
def test_a_worker_publishes_to_the_recorders_own_port_and_through_the_router_while_nobody_is_there(
    tmp_path, case
):
    """`farm worker --recorder-connect E` with a recorder listening on E: its trajectories go there,
    past the router; with nothing on E, through the router as before; with E taken by something else
    before the recorder could listen there, the recorder says so and records through the router.
    Either way none is lost."""
    recorder_listens = case != "nobody there"
    port = free_port()
    endpoint, direct = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{port}"
    squatter = socket.socket()
    if case == "port taken":  # a plain TCP listener, no Zenoh: the recorder cannot bind, the worker not link
        squatter.bind(("127.0.0.1", port))
        squatter.listen()
    cfg = smoke_config_file(tmp_path, 300)
    out = tmp_path / "run.mcap"
    log = tmp_path / "coordinator.log"
    p = start_farm(
        "coordinator", "-c", str(cfg), "--listen", endpoint, "--recorder", "remote", "-o", str(out), "-q",
        log=log,
    )  # fmt: skip
    r = w = None
    try:
        wait_until(lambda: "waiting for a recorder" in log.read_text(), timeout=60, what="the coordinator")
        listen = ["--listen", direct] if recorder_listens else []
        r = start_farm("recorder", "--connect", endpoint, *listen, "-o", str(out), log=tmp_path / "r.log")
        wait_until(lambda: "records run" in (tmp_path / "r.log").read_text(), timeout=60, what="the recorder")
        w = start_farm(
            "worker", "--connect", endpoint, "--recorder-connect", direct, "--procs", "1", "--exit-after-run",
            log=tmp_path / "w.log",
        )  # fmt: skip
        assert w.wait(timeout=180) == 0, (tmp_path / "w.log").read_text()
        assert p.wait(timeout=60) == 0, log.read_text()
        assert r.wait(timeout=60) == 0, (tmp_path / "r.log").read_text()
    finally:
        squatter.close()
        for proc in (p, r, w):
            if proc is not None and proc.poll() is None:
                proc.kill()
    straight, routed = _worker_trajectory_counts(tmp_path / "w.log")
    evaluations, trajectories, meta = _records(out)
    simulated = {e["eval_id"] for e in evaluations if not e["cached"]}
    assert {decode_trajectory(t)[0] for t in trajectories} == simulated  # none missing, none extra
    assert meta["recording"]["trajectories_missing"] == "0"
    assert straight + routed >= len(simulated) > 100
    if case == "straight":  # a few may go the router's way while the link comes up
        assert straight >= 0.9 * (straight + routed), (straight, routed)
    else:
        assert straight == 0 and routed >= len(simulated)
    if case == "port taken":
        assert "cannot listen on" in (tmp_path / "r.log").read_text()


@pytest.mark.long
def test_a_peer_that_only_listens_on_the_recorders_port_hears_no_trajectory(tmp_path):
    """Anyone on this host can link to the local recorder's trajectory port; what the workers put
    there goes to the recorder alone (Zenoh peers do not pass on what a neighbour sends), so a
    listener there hears none of it, while the record gets every one."""
    cfg = smoke_config_file(tmp_path, 0, seconds=4)  # most of it with the listener there
    log = tmp_path / "coordinator.log"
    out = tmp_path / "run.mcap"
    p = start_farm("coordinator", "-c", str(cfg), "--local-workers", "1", "-o", str(out), "-q", log=log)
    heard: list[int] = []
    listener = None
    try:
        seen: dict[str, list[str]] = {}
        wait_until(
            lambda: bool(seen.update(_local_argv(p.pid)) or "recorder" in seen),
            timeout=60,
            what="the local recorder",
        )
        port = _option(seen["recorder"], "--listen")
        assert port is not None
        listener = zenoh.open(direct_link_config([], [port]))
        listener.declare_subscriber(f"{Keys().prefix}/**", lambda s: heard.append(len(s.payload.to_bytes())))
        assert p.wait(timeout=180) == 0, log.read_text()
    finally:
        if listener is not None:
            listener.close()
        if p.poll() is None:
            p.kill()
    _, trajectories, meta = _records(out)
    assert len(trajectories) > 500 and meta["recording"]["trajectories_missing"] == "0"
    assert heard == []


@pytest.mark.parametrize(("given", "nice"), [(None, 19), ("0", 0), ("7", 7), ("19", 19)])
def test_the_environment_may_set_the_local_recorders_nice_value(monkeypatch, given, nice):
    from app.local_processes import RECORDER_NICE_ENV, local_recorder_nice

    if given is None:
        monkeypatch.delenv(RECORDER_NICE_ENV, raising=False)
    else:
        monkeypatch.setenv(RECORDER_NICE_ENV, given)
    assert local_recorder_nice() == nice


@pytest.mark.parametrize("given", ["-1", "20", "low", "", "1.5"])
def test_a_bad_nice_value_in_the_environment_is_named_and_the_default_kept(monkeypatch, caplog, given):
    from app.local_processes import LOCAL_RECORDER_NICE, RECORDER_NICE_ENV, local_recorder_nice

    monkeypatch.setenv(RECORDER_NICE_ENV, given)
    assert local_recorder_nice() == LOCAL_RECORDER_NICE
    assert f"{RECORDER_NICE_ENV}={given!r} is no nice value" in caplog.text


@pytest.mark.long
@pytest.mark.parametrize("way", ["router", "recorder's port"])
def test_trajectories_from_a_lying_peer_never_reach_the_file(tmp_path, way):
    """A peer publishes trajectories for the evaluation ids of the run, under its own key and under a
    real worker's, through the router or on the local recorder's own trajectory port (which anyone on
    this host can reach): none is written, each is counted unclaimed."""
    port = free_port()
    out = tmp_path / "run.mcap"
    cfg = smoke_config_file(tmp_path, 0, seconds=6)  # long enough to find the port and lie
    log = tmp_path / "coordinator.log"
    endpoint = f"tcp/127.0.0.1:{port}"
    p = start_farm(  # one real worker is enough to lie about, and a second would only burn a core
        "coordinator", "-c", str(cfg), "--listen", endpoint, "--local-workers", "1", "-o", str(out), "-q",
        log=log,
    )  # fmt: skip
    liar = _client(endpoint)
    keys = Keys()
    forged = 0
    try:

        def run_id():
            got = liar.liveliness().get(keys.coordinators, timeout=1.0)
            runs = [keys.run_of(str(r.ok.key_expr)) for r in got if r.ok is not None]
            return runs[0] if runs else None

        wait_until(lambda: run_id() is not None, timeout=60, what="the run's token")
        run = run_id()
        assert run is not None

        def recording():
            got = liar.liveliness().get(keys.recorders(run), timeout=1.0)
            return any(r.ok is not None for r in got)

        wait_until(recording, timeout=60, what="the recorder's token")
        time.sleep(0.5)  # its subscriber is declared just before its token
        if way == "recorder's port":
            port = _option(_local_argv(p.pid)["recorder"], "--listen")
            assert port is not None
            liar.close()
            liar = zenoh.open(direct_link_config([], [port]))
        block = zenoh.CongestionControl.BLOCK
        publishers = {
            who: liar.declare_publisher(keys.trajectory(run, who), congestion_control=block)
            for who in ("liar", "vm-0000000000000000")
        }
        # declarations travel on their own: a put before the recorder's subscriber is known here goes
        # nowhere (a loaded CI once lost 924 of 1,000 that way), so wait until both keys match
        wait_until(
            lambda: all(_has_subscriber(pub) for pub in publishers.values()),
            timeout=30,
            what="the recorder's subscriber, seen from the liar",
        )
        while p.poll() is None and forged < 1000:
            batch = [_payload(eval_id, value=123.0) for eval_id in range(forged, forged + 20)]
            for who, pub in publishers.items():
                pub.put(encode_trajectories(run, who, batch))
            forged += 40
            time.sleep(0.005)
    finally:
        liar.close()
    assert p.wait(timeout=180) == 0, log.read_text()
    evaluations, trajectories, meta = _records(out)
    assert forged >= 100
    for t in trajectories:
        _, cols = decode_trajectory(t)
        assert not np.any(cols["tcp_x"] == 123.0)
    simulated = {e["eval_id"] for e in evaluations if not e["cached"]}
    assert {decode_trajectory(t)[0] for t in trajectories} == simulated
    assert int(meta["recording"]["trajectories_unclaimed"]) >= forged


@pytest.mark.long
def test_no_recorder_no_work_and_a_killed_recorder_is_replaced_without_losing_an_evaluation(tmp_path):
    """--recorder remote: nothing is dispatched until a recorder comes; SIGKILL of the recorder
    mid-run: a second one takes over from the first batch not flushed; the run completes, the first
    part is readable, and every evaluation is in one part or the other."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = smoke_config_file(tmp_path, 1000, "\n[record]\nflush_every = 20\nflush_seconds = 0.2\n")
    log = tmp_path / "coordinator.log"
    p = start_farm(
        "coordinator", "-c", str(cfg), "--listen", endpoint, "--local-workers", "2", "--recorder", "remote",
        "-o", str(tmp_path / "suggested.mcap"), log=log,
    )  # fmt: skip
    first, second = tmp_path / "part1.mcap", tmp_path / "part2.mcap"
    r1 = r2 = None
    try:
        wait_until(lambda: "waiting for a recorder" in log.read_text(), timeout=60, what="the coordinator")
        time.sleep(2.0)  # the local workers are up by now, and ask for work
        came = time.time()
        r1 = start_farm("recorder", "--connect", endpoint, "-o", str(first), log=tmp_path / "r1.log")
        wait_until(lambda: first.exists() and first.stat().st_size > 300_000, timeout=90, what="part 1")
        r1.send_signal(signal.SIGKILL)
        r1.wait()
        r2 = start_farm("recorder", "--connect", endpoint, "-o", str(second), log=tmp_path / "r2.log")
        assert p.wait(timeout=240) == 0, log.read_text()
        assert r2.wait(timeout=60) == 0, (tmp_path / "r2.log").read_text()
    finally:
        for proc in (p, r1, r2):
            if proc is not None and proc.poll() is None:
                proc.kill()
    crashed = scan(first)
    assert not crashed.complete and crashed.messages  # readable up to its last whole chunk
    ev1, _, _ = _records(first)
    ev2, _, meta2 = _records(second)
    assert ev1 and min(e["dispatched_at"] for e in ev1) >= came - 0.5  # nothing went out before
    assert int(meta2["run"]["continues_at_batch"]) > 0
    assert max(Counter(e["eval_id"] for e in ev2).values()) == 1
    told = int(meta2["summary"]["evaluations"]) + int(meta2["summary"]["cache_hits"])
    assert len({e["eval_id"] for e in ev1} | {e["eval_id"] for e in ev2}) == told


def test_a_run_waiting_for_its_recorder_spends_none_of_its_wall_time_budget(tmp_path):
    """--recorder remote with a wall-time budget: a recorder that comes after the budget's length
    still gets the whole run. The clock starts when it comes (it once ran from the coordinator's
    start: the run spent its budget idle, its workers were told it was done and left, and it ended
    with no evaluation, "stalled")."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    budget = 2.0
    cfg = smoke_config_file(tmp_path, 10**6)
    cfg.write_text(
        cfg.read_text().replace(
            "max_tournaments = 1000000", f"max_tournaments = 1000000\nmax_wall_time = {budget}"
        )
    )
    log, out = tmp_path / "coordinator.log", tmp_path / "run.mcap"
    p = start_farm(
        "coordinator", "-c", str(cfg), "--listen", endpoint, "--local-workers", "2", "--recorder", "remote",
        "-o", str(out), log=log,
    )  # fmt: skip
    r = None
    try:
        wait_until(lambda: "waiting for a recorder" in log.read_text(), timeout=60, what="the coordinator")
        time.sleep(budget + 1.5)  # longer than the whole budget, the local workers up and asking
        came = time.time()
        r = start_farm("recorder", "--connect", endpoint, "-o", str(out), log=tmp_path / "r.log")
        assert p.wait(timeout=120) == 0, log.read_text()
        assert r.wait(timeout=60) == 0, (tmp_path / "r.log").read_text()
    finally:
        for proc in (p, r):
            if proc is not None and proc.poll() is None:
                proc.kill()
    evaluations, _, meta = _records(out)
    assert evaluations and min(e["dispatched_at"] for e in evaluations) >= came - 0.5
    summary = meta["summary"]
    told = int(summary["evaluations"]) + int(summary["cache_hits"])
    assert told == len(evaluations) and "stalled" not in summary
    assert budget <= float(summary["wall_time"]) < budget + 1.5  # from the recorder's coming on
    assert "the run's clock starts: its recorder has come" in log.read_text()


def test_a_killed_coordinator_leaves_a_complete_file_written_by_its_recorder(tmp_path):
    """SIGKILL of the coordinator: its recorder process sees the run's token go, writes what came and
    closes the file with its footer, marked as a run that did not end."""
    out = tmp_path / "killed.mcap"
    cfg = smoke_config_file(tmp_path, 100_000, "\n[record]\nflush_every = 50\nflush_seconds = 0.5\n")
    p = subprocess.Popen(
        [sys.executable, "-m", "app", "coordinator", "-c", str(cfg), "--local-workers", "2",
         "-o", str(out), "-q"],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True,
    )  # fmt: skip
    try:
        wait_until(lambda: out.exists() and out.stat().st_size > 400_000, timeout=90, what="a growing file")
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=10)
        wait_until(lambda: _group_gone(p.pid), timeout=40, what="the recorder and workers to exit")
    finally:
        if not _group_gone(p.pid):
            os.killpg(p.pid, signal.SIGKILL)
    s = scan(out)
    assert s.complete
    evaluations, _, meta = _records(out)
    assert len(evaluations) > 50 and max(Counter(e["eval_id"] for e in evaluations).values()) == 1
    assert meta["recording"]["ended"] == "false" and "summary" not in meta


def _client(endpoint: str, timeout: float = 60.0) -> zenoh.Session:
    """A client of a coordinator that is starting: it cannot connect before the router listens."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(session_config("client", connect=[endpoint]))
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def _group_gone(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return True
    return False
