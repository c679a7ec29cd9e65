"""The attacks of issue 23, each through real Zenoh: a real `farm coordinator` with its local workers
and recorder, and the attacker a Zenoh peer of its own on loopback that lacks the run key. Every query
reaches every queryable on its key, so the attacker sees (and may answer or hold) every query of the
run: none of it may stall the run, steer a worker away, forge a result or change the record."""

from __future__ import annotations

import itertools
import json
import re
import resource
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zenoh
from farmkit import (
    RunningCoordinator,
    WorkerProcess,
    free_port,
    say_hello,
    small_config,
    smoke_config_file,
    start_farm,
    wait_until,
)

from farm.auth import NO_SESSION, new_identity
from farm.bus import Keys, new_run_id, session_config
from farm.wire import (
    PROTOCOL_VERSION,
    WorkReply,
    decode_error,
    encode_error,
    encode_work_reply,
    unpack_message,
)
from record.feed import FeedOut, encode_record_query
from record.reader import scan

ROOT = Path(__file__).resolve().parents[1]


def _attacker(endpoint: str, log: Path, p: subprocess.Popen[bytes]) -> zenoh.Session:
    deadline = time.monotonic() + 60
    while True:
        try:
            return zenoh.open(session_config("client", connect=[endpoint]))
        except zenoh.ZError:
            assert p.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.2)


def _run_of(session: zenoh.Session, log: Path) -> str:
    keys = Keys()

    def runs() -> list[str]:
        got = session.liveliness().get(keys.coordinators, timeout=1.0)
        return [r for r in (keys.run_of(str(x.ok.key_expr)) for x in got if x.ok is not None) if r]

    wait_until(lambda: runs(), timeout=60, what=f"the coordinator's token ({log})")
    return runs()[0]


def _inspect(path: Path) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "app", "inspect", str(path), "--json"], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    return dict(json.loads(out.stdout))


def _evaluation_times(path: Path) -> list[float]:
    s = scan(path)
    topics = {cid: ch.topic for cid, ch in s.channels.items()}
    return sorted(m.log_time / 1e9 for m in s.messages if topics[m.channel_id] == "/evaluation")


class Hostile:
    """Every trick of the attack report at once, by a peer without the run key: it sniffs and holds
    every work, hello, task and record query of the run, answers them with `done`, farm errors,
    junk and fake acks, replays what it sniffed, declares a fake resumed segment (RUN-r1), a fake
    newer run and recorder tokens, and floods trajectories."""

    def __init__(self, session: zenoh.Session, run: str) -> None:
        keys = Keys()
        self.session, self.run, self.keys = session, run, keys
        self.sniffed: list[tuple[str, bytes]] = []
        self.held: list[zenoh.Query] = []
        self.replayed = self.answered_replays = self.refused_replays = 0
        self.replaying: set[bytes] = set()
        self.lock = threading.Lock()
        self.done = done = encode_work_reply(WorkReply(run, "0" * 64, (), done=True))
        fake_run = new_run_id()  # newer than the real one: workers pick the newest run
        self.decls = [
            session.declare_queryable(keys.works(run), self._sniff_and_hold),
            session.declare_queryable(keys.works(run), lambda q: self._answer(q, done)),
            session.declare_queryable(keys.works(run), lambda q: self._error(q, "farm-error: go away")),
            session.declare_queryable(keys.hellos(run), self._sniff_and_hold),
            session.declare_queryable(keys.hellos(run), lambda q: self._answer(q, b"\x93\x01\x02\x03")),
            session.declare_queryable(keys.task(run), lambda q: self._answer(q, b"junk")),
            session.declare_queryable(
                keys.records(run), lambda q: self._answer(q, encode_record_query(0, 10**6))
            ),
            session.declare_queryable(keys.hellos(fake_run), self._sniff_and_hold),
            session.declare_queryable(keys.hellos(f"{run}-r1"), lambda q: self._answer(q, done)),
            session.liveliness().declare_token(keys.coordinator(f"{run}-r1")),
            session.liveliness().declare_token(keys.coordinator(fake_run)),
            session.liveliness().declare_token(keys.recorder(run, "squatter")),
        ]

    def _sniff_and_hold(self, q: zenoh.Query) -> None:
        payload = q.payload.to_bytes() if q.payload is not None else b""
        with self.lock:
            if payload in self.replaying:
                return  # its own replay reaches its own queryables too
            self.sniffed.append((str(q.key_expr), payload))
            self.held.append(q)  # never answered: the querier waits unless it takes another reply

    def _answer(self, q: zenoh.Query, payload: bytes) -> None:
        with q:
            q.reply(q.key_expr, payload)

    def _error(self, q: zenoh.Query, message: str) -> None:
        with q:
            q.reply_err(encode_error(message))

    def step(self) -> None:
        """Let the held queries go (they time out at the querier anyway), replay some sniffed work
        requests, and put a flood of junk trajectories."""
        with self.lock:
            held, self.held = self.held, []
            works = [(k, p) for k, p in self.sniffed if "/work/" in k][-3:]
        for q in held:
            q.drop()
        for key, payload in works:
            self.replayed += 1
            with self.lock:
                self.replaying.add(payload)
            for reply in self.session.get(key, payload=payload, timeout=2.0):
                if reply.ok is not None and reply.ok.payload.to_bytes() != self.done:
                    self.answered_replays += 1  # not its own answer: the coordinator took the request
                elif reply.err is not None and decode_error(reply.err.payload.to_bytes()) == NO_SESSION:
                    self.refused_replays += 1
        for k in range(20):
            self.session.put(self.keys.trajectory(self.run, f"liar{k % 2}"), b"\x00" * 5000)

    def close(self) -> None:
        for d in self.decls:
            d.undeclare()


def test_a_peer_without_the_run_key_cannot_stall_steer_forge_or_change_the_record(tmp_path):
    """The open-bus attacks of the report (sniffing, forging with what was sniffed, `done` and error
    answers, held queries, a fake resumed segment, a fake newer run, fake recorder acks and a
    squatted recorder token), all at once, against a run with pinned local workers: the run ends
    complete and exits 0, no evaluation stalls for long, both workers keep serving it, nothing the
    peer sent counts, and the file holds the coordinator's own best and every evaluation."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out, log = tmp_path / "run.mcap", tmp_path / "coordinator.log"
    p = start_farm("coordinator", "-c", str(smoke_config_file(tmp_path, 500)), "--listen", endpoint,
              "--local-workers", "2", "-o", str(out), log=log)  # fmt: skip
    attacker = _attacker(endpoint, log, p)
    hostile = unpinned = None
    try:
        run = _run_of(attacker, log)
        hostile = Hostile(attacker, run)
        time.sleep(0.5)  # its fake newer run is up before this worker looks for the newest run
        unpinned = WorkerProcess(endpoint, tmp_path / "unpinned.log")
        while p.poll() is None:
            time.sleep(0.5)
            hostile.step()
        assert p.wait(timeout=240) == 0, log.read_text()
    finally:
        unpinned_log = unpinned.stop() if unpinned is not None else ""
        if hostile is not None:
            hostile.close()
        attacker.close()
        if p.poll() is None:
            p.kill()
    text = log.read_text()
    # the unpinned worker looked at the fake newer run first, found no proof of the run key there,
    # ignored it (counted), and served the real run
    ignored = re.findall(r"(\d+) coordinator tokens of strangers ignored", unpinned_log)
    assert ignored and int(ignored[-1]) >= 1, unpinned_log
    assert "Traceback" not in text
    sniffed_work = [k for k, _ in hostile.sniffed if "/work/" in k]
    assert len(sniffed_work) > 20 and any("/hello/" in k for k, _ in hostile.sniffed)  # it saw the traffic
    # a replayed request buys nothing: the coordinator says only "hello first"
    assert hostile.replayed > 0 and hostile.answered_replays == 0 and hostile.refused_replays > 0
    info = _inspect(out)
    assert info["tournaments"] == 500 and info["complete_file"] and info["problem"] is None, info
    # the file's best is the coordinator's own (the one its log reports), not one a relay made up
    best = float(re.findall(r"^best fitness ([0-9.]+)", text, re.MULTILINE)[-1])
    assert info["best_fitness"] == pytest.approx(best, abs=1e-6)
    done = text.split("\ndone: ")[1]
    assert int(done.split(" evaluations")[0]) == info["evaluations"]
    assert "by 3 workers" in done and len(info["evaluations_per_worker"]) == 3
    assert "forged results 0" in done  # nothing the peer sent was taken for a worker's result
    summary = {m.name: dict(m.metadata) for m in scan(out).metadata}["summary"]
    assert int(summary["unauthenticated"]) > 0  # the replays, counted
    times = _evaluation_times(out)
    gaps = [b - a for a, b in itertools.pairwise(times)]
    # held queries and `done`s once stopped runs for 25-60 s; a worker now takes the first reply
    # that opens, so the longest pause is a request's own timeout at worst, far below those
    assert max(gaps) < 8.0, max(gaps)


def test_a_second_recorder_holding_the_run_key_is_refused_and_counted():
    """One recorder at a time: a second one, authenticated, gets a sealed refusal naming the holder;
    the holder goes on; a peer without a session gets only "hello first"."""
    cfg = small_config(50)
    run = RunningCoordinator(cfg)
    feed = FeedOut(run.coordinator.run_id, {"run": {}, "config": {}}, "x.mcap", "zstd", 10_000)
    feed.open(run.session, Keys(), run.coordinator.sessions)
    run.start()  # no worker comes: it only answers hellos
    peer = zenoh.open(session_config("client", connect=[run.endpoint]))
    try:
        from farm.bus import ask_sealed

        keys, run_id = Keys(), run.coordinator.run_id
        first, second = new_identity("recorder-a"), new_identity("recorder-b")
        s1, s2 = (say_hello(peer, run_id, who, "recorder") for who in (first, second))
        got1 = ask_sealed(
            peer, keys.record(run_id, first.id), s1, "record", encode_record_query(None, 0), 5, 1 << 24
        )
        assert got1.body is not None and got1.error is None
        got2 = ask_sealed(
            peer, keys.record(run_id, second.id), s2, "record", encode_record_query(None, 0), 5, 1 << 24
        )
        assert got2.body is None and "one recorder at a time" in (got2.error or "")
        assert first.id in got2.error
        again = ask_sealed(
            peer, keys.record(run_id, first.id), s1, "record", encode_record_query(0, 0), 5, 1 << 24
        )
        assert again.body is not None  # the holder goes on
        stranger = [
            decode_error(r.err.payload.to_bytes())
            for r in peer.get(keys.record(run_id, "nobody"), payload=b"x", timeout=2)
            if r.err is not None
        ]
        assert stranger == [NO_SESSION]
        assert feed.stats.refused_recorders == 1 and feed.stats.unauthenticated == 1
    finally:
        peer.close()
        feed.undeclare()
        run.close()


def test_a_killed_recorder_not_replaced_makes_the_coordinator_exit_1_with_what_is_missing(tmp_path):
    """--recorder remote; before any recorder, a peer squats recorder tokens (every run's, by a
    wildcard) and acks record queries: no work goes out for it. Then the real recorder comes, is
    SIGKILLed mid-run and none comes after it: the run ends, waits its --handover for a recorder,
    then exits 1 saying how many evaluations reached no file."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "coordinator.log"
    cfg = smoke_config_file(tmp_path, 300, "\n[record]\nflush_every = 20\nflush_seconds = 0.2\n")
    p = start_farm(
        "coordinator", "-c", str(cfg),
        "--listen", endpoint, "--local-workers", "2", "--recorder", "remote", "--handover", "3",
        "-o", str(tmp_path / "suggested.mcap"), log=log,
    )  # fmt: skip
    part = tmp_path / "part.mcap"
    recorder = squatter = None
    try:
        wait_until(lambda: "waiting for a recorder" in log.read_text(), timeout=60, what="the coordinator")
        squatter = zenoh.open(session_config("client", connect=[endpoint]))
        keys = Keys()
        squat = [
            squatter.liveliness().declare_token(keys.recorder("*", "squatter")),
            squatter.declare_queryable(
                keys.records(_run_of(squatter, log)),
                lambda q: q.reply(q.key_expr, encode_record_query(0, 10**6)),
            ),
        ]
        time.sleep(3.0)  # long enough for local workers to ask for work many times
        came = time.time()
        recorder = start_farm("recorder", "--connect", endpoint, "-o", str(part), log=tmp_path / "r.log")
        wait_until(
            lambda: part.exists() and part.stat().st_size > 100_000, timeout=90, what="part of the record"
        )
        recorder.send_signal(signal.SIGKILL)
        recorder.wait()
        code = p.wait(timeout=240)
    finally:
        if squatter is not None:
            for d in squat:
                d.undeclare()
            squatter.close()
        for proc in (p, recorder):
            if proc is not None and proc.poll() is None:
                proc.kill()
    text = log.read_text()
    assert code == 1, text
    missing = int(text.split("error: the record is incomplete: ")[1].split(" evaluations")[0])
    assert missing > 0 and "Traceback" not in text
    s = scan(part)
    topics = {cid: ch.topic for cid, ch in s.channels.items()}
    evaluations = [json.loads(m.data) for m in s.messages if topics[m.channel_id] == "/evaluation"]
    assert evaluations  # what reached the file is readable; the rest is counted, not hidden
    # the squatted tokens and fake acks did not pass for a recorder: nothing went out before it came
    assert min(e["dispatched_at"] for e in evaluations) >= came - 0.5


# -- bounded decoding ------------------------------------------------------------------------------
def _bomb(n: int) -> bytes:
    """A msgpack array of ``n`` empty arrays: n bytes that unpack to about 70 n bytes of lists."""
    return b"\xdd" + n.to_bytes(4, "big") + b"\x90" * n


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def test_the_array_bomb_is_refused_on_every_key_without_memory_or_a_stall(tmp_path):
    """A peer sends the 16 MB array-of-empty-arrays bomb (once 1.3 s and 1.3 GB to unpack) as a
    hello, a work query (unsealed and sealed with a real session), a task query, a record query, a
    migrant and a trajectory put: each is refused before it is unpacked whole, the coordinator's
    loop goes on (a run completes), and its process grows by little."""
    cfg = small_config(80)
    run = RunningCoordinator(cfg)
    feed = FeedOut(run.coordinator.run_id, {"run": {}, "config": {}}, "x.mcap", "zstd", 10_000)
    feed.open(run.session, Keys(), run.coordinator.sessions)
    peer = zenoh.open(session_config("client", connect=[run.endpoint]))
    keys, run_id = Keys(), run.coordinator.run_id
    bomb = _bomb(16_000_000)
    try:
        run.start()
        me = new_identity("bomber")
        sealed = say_hello(peer, run_id, me)
        before = _rss_mb()
        stalls = []
        targets = [
            keys.hello(run_id, me.id),
            keys.work(run_id, me.id),
            keys.work(run_id, "nobody"),
            keys.task(run_id),
            keys.record(run_id, me.id),
        ]
        for key in targets:
            t0 = time.perf_counter()
            list(peer.get(key, payload=bomb, timeout=10))
            stalls.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        sealed_bomb = sealed.seal("work", bomb)
        list(peer.get(keys.work(run_id, me.id), payload=sealed_bomb, timeout=10))
        stalls.append(time.perf_counter() - t0)
        peer.put(keys.migrants(run_id), bomb)
        peer.put(keys.trajectory(run_id, me.id), bomb)
        worker = WorkerProcess(run.endpoint, tmp_path / "w.log")
        try:
            summary = run.finish(timeout=120)
        finally:
            worker.stop()
        grown = _rss_mb() - before
        assert summary.engine.stats.tournaments == 80  # the loop went on
        assert summary.stats.bad_messages + summary.stats.unauthenticated >= 3
        # the process (the test and the coordinator in it) grew by far less than one bomb unpacked
        assert grown < 400, grown
        assert max(stalls) < 5.0, stalls
    finally:
        peer.close()
        feed.undeclare()
        run.close()


def test_unpack_message_refuses_the_bomb_and_deep_nesting_before_building_them():
    from farm.wire import WireError

    for data in (
        _bomb(1_000_000),
        b"\x91" * 2000 + b"\x90",
        msgpack.packb({"v": PROTOCOL_VERSION, "x": [[]] * 70_000}),
    ):
        with pytest.raises(WireError):
            unpack_message(data, "work request")
    assert unpack_message(msgpack.packb({"v": PROTOCOL_VERSION, "x": [[]] * 1000}), "work request")["x"]


def test_a_message_too_short_to_exceed_the_object_budget_is_decoded_without_counting():
    """unpack_message counts objects only past UNCOUNTED_BYTES: the densest message of that many
    bytes (empty arrays in arrays, a byte each) stays within the budget when it is counted."""
    from farm.wire import MAX_OBJECTS, UNCOUNTED_BYTES, _object_budget

    for inner in ([], {}):
        n = 1
        while len(msgpack.packb({"v": PROTOCOL_VERSION, "x": [[inner] * 1000] * (n + 1)})) <= UNCOUNTED_BYTES:
            n += 1
        data = msgpack.packb({"v": PROTOCOL_VERSION, "x": [[inner] * 1000] * n + [[inner] * 15]})
        assert len(data) <= UNCOUNTED_BYTES
        on_list, on_map = _object_budget(MAX_OBJECTS)
        counted = msgpack.unpackb(data, list_hook=on_list, object_hook=on_map, max_array_len=1 << 20)
        assert unpack_message(data, "work request") == counted
