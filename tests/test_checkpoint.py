"""Checkpoints and resume (coordinator/checkpoint.py, app/resume.py): the encoding refuses damaged and
crafted files; a seeded in-process run interrupted and resumed is the run left alone; a farm whose
coordinator is SIGKILLed mid-run is resumed and completes, each evaluation recorded once."""

import contextlib
import dataclasses
import json
import os
import pickle
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zstandard
from farmkit import small_config, wait_until

from coordinator import checkpoint
from coordinator.checkpoint import Checkpoint, CheckpointError, decode, encode, last_in, take
from coordinator.inprocess import run_inprocess
from coordinator.optimizer import make_optimizer
from record.reader import iter_messages, metadata, scan
from record.schemas import CHECKPOINT_MAGIC, seal_checkpoint

ROOT = Path(__file__).parent.parent


def smoke(tournaments=300):
    return small_config(tournaments)


def a_checkpoint(cfg):
    engine = make_optimizer(cfg)
    engine.ask(10)
    return Checkpoint("run-1", cfg.task.content_hash(), checkpoint.settings_of(cfg), 1.5, 7, engine, {}, {})


def test_a_checkpoint_round_trips_and_damage_is_named():
    cfg = smoke()
    cp = a_checkpoint(cfg)
    back = decode(encode(cp))
    assert back.engine.digest() == cp.engine.digest() and back.messages == 7 and back.elapsed == 1.5
    blob = bytearray(encode(cp))
    blob[-10] ^= 0xFF
    with pytest.raises(CheckpointError, match="damaged"):
        decode(bytes(blob))
    with pytest.raises(CheckpointError, match="not a legfarm checkpoint"):
        decode(b"PK\x03\x04 a zip file")
    with pytest.raises(CheckpointError, match="cut short"):
        decode(CHECKPOINT_MAGIC + b"\x01")


def _signed(payload: bytes) -> bytes:
    return seal_checkpoint(zstandard.ZstdCompressor().compress(payload), 0)


class _Exploit:  # unpickling this would run a shell command
    def __reduce__(self):
        return (os.system, ("touch /tmp/legfarm-pwned",))


def test_a_crafted_checkpoint_cannot_run_code():
    with pytest.raises(CheckpointError, match="may not contain"):
        decode(_signed(pickle.dumps(_Exploit())))
    with pytest.raises(CheckpointError, match="may not contain"):  # a class of ours that opens files
        from coordinator.listener import RecordListener

        decode(_signed(pickle.dumps(RecordListener)))
    assert not Path("/tmp/legfarm-pwned").exists()
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        decode(_signed(pickle.dumps({"engine": 1})))


def test_a_checkpoint_of_another_configuration_is_refused_naming_the_difference():
    cfg = smoke()
    cp = a_checkpoint(cfg)
    checkpoint.check_matches(cp, cfg, "run.mcap")
    other = dataclasses.replace(cfg, engine=dataclasses.replace(cfg.engine, population=61))
    with pytest.raises(CheckpointError, match=r"other settings \(engine.population\)"):
        checkpoint.check_matches(cp, other, "run.mcap")
    moved = dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, channel=cfg.task.channel.__class__()))
    if moved.task.content_hash() != cfg.task.content_hash():
        with pytest.raises(CheckpointError, match="task"):
            checkpoint.check_matches(cp, moved, "run.mcap")


def test_a_checkpoint_of_a_build_without_a_newer_setting_resumes_where_that_setting_is_at_its_default():
    """Issue 13 added [engine] step-size keys: a checkpoint written before them knows nothing of
    them, and did what their defaults do, so it resumes; a config that sets one does not match it."""
    import json

    cfg = smoke()
    cp = a_checkpoint(cfg)
    old = json.loads(cp.settings)
    for key in ("mutation_scale", "sigma_adaptation", "sigma_window", "init_force", "insertion"):
        del old["engine"][key]
    cp = dataclasses.replace(cp, settings=json.dumps(old, sort_keys=True))
    checkpoint.check_matches(cp, cfg, "run.mcap")
    tuned = dataclasses.replace(cfg, engine=dataclasses.replace(cfg.engine, insertion="split"))
    with pytest.raises(CheckpointError, match=r"other settings \(engine.insertion\)"):
        checkpoint.check_matches(cp, tuned, "run.mcap")


class _Crash(Exception):
    pass


def test_a_seeded_run_interrupted_at_a_checkpoint_and_resumed_is_the_run_left_alone():
    cfg = smoke()
    alone = run_inprocess(cfg)
    saved: list[bytes] = []

    def crash_at_the_fifth(engine, elapsed):
        saved.append(seal_checkpoint(take("r", cfg, engine, elapsed, {}), 0))
        if len(saved) == 5:
            raise _Crash

    with pytest.raises(_Crash):
        run_inprocess(cfg, checkpoint=crash_at_the_fifth, checkpoint_seconds=0)
    cp = decode(saved[-1])
    assert 0 < cp.engine.stats.evaluations < alone.evaluations
    resumed = run_inprocess(cfg, engine=cp.engine, elapsed=cp.elapsed)
    assert resumed.engine.digest() == alone.engine.digest()
    assert (resumed.evaluations, resumed.tournaments, resumed.best_fitness) == (
        alone.evaluations,
        alone.tournaments,
        alone.best_fitness,
    )


def _config_file(tmp_path, tournaments, checkpoint_seconds):
    text = (ROOT / "configs" / "smoke.toml").read_text()
    text = text.replace("max_tournaments = 1000", f"max_tournaments = {tournaments}")
    path = tmp_path / "run.toml"
    path.write_text(text + f"\n[record]\ncheckpoint_seconds = {checkpoint_seconds}\n")
    return path


def _farm(*args, log):
    return subprocess.Popen(
        [sys.executable, "-m", "app", "coordinator", "-q", *args],
        stdin=subprocess.DEVNULL,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,  # a SIGKILL of the coordinator leaves its local workers: ended below
    )


def _kill_after_a_checkpoint(proc, record: Path, evaluations: int = 100):
    """SIGKILL once a checkpoint covers ``evaluations`` recorded evaluations."""

    def covered():
        assert proc.poll() is None, "the run ended before it could be killed"
        if not record.exists():
            return False
        s = scan(record)
        if not s.attachments:
            return False
        topics = {cid: ch.topic for cid, ch in s.channels.items()}
        before = s.messages[: s.attachments[-1][0]]
        return sum(topics.get(m.channel_id) == "/evaluation" for m in before) >= evaluations

    try:
        wait_until(covered, timeout=120, what="a checkpoint covering some evaluations")
    finally:  # killed however the wait ended: a failed test leaves no farm running into the next
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # the coordinator and its local workers, no clean-up
        proc.wait()


def _evaluations(path):
    return [json.loads(d) for _, _, d in iter_messages(path, ["/evaluation"])]


def test_an_inprocess_run_killed_and_resumed_from_its_record_ends_as_the_run_left_alone(tmp_path):
    cfg_path = _config_file(tmp_path, 500, 0.5)
    alone_file, killed, resumed = tmp_path / "alone.mcap", tmp_path / "killed.mcap", tmp_path / "resumed.mcap"
    with (tmp_path / "log").open("w") as log:
        assert _farm("-c", str(cfg_path), "--inprocess", "-o", str(alone_file), log=log).wait() == 0
        proc = _farm("-c", str(cfg_path), "--inprocess", "-o", str(killed), log=log)
        _kill_after_a_checkpoint(proc, killed)
        assert metadata(killed).get("summary") is None  # it really died mid-run
        done = _farm("--resume", str(killed), "--inprocess", "-o", str(resumed), log=log).wait()
    assert done == 0, (tmp_path / "log").read_text()
    want, got = metadata(alone_file)["summary"], metadata(resumed)["summary"]
    assert got["digest"] == want["digest"] and got["evaluations"] == want["evaluations"]
    assert got["best_fitness"] == want["best_fitness"]
    ids = [r["eval_id"] for r in _evaluations(resumed)]
    assert len(ids) == len(set(ids)) == len(_evaluations(alone_file))  # every evaluation once
    from record.reader import load_run, summary  # what `farm inspect` reads: the run as one

    seen, whole = summary(load_run(resumed)), summary(load_run(alone_file))
    for key in ("evaluations", "cache_hits", "tournaments", "best_fitness", "trajectories"):
        assert seen[key] == whole[key], key
    run = metadata(resumed)["run"]
    assert run["segment"] == "1" and run["resumed_from"] == str(killed)
    assert run["run_id"] == run["first_run_id"] + "-r1"


@pytest.mark.long
def test_a_farm_whose_coordinator_is_killed_mid_run_resumes_and_completes(tmp_path):
    cfg_path = _config_file(tmp_path, 1200, 0.5)
    killed, resumed = tmp_path / "killed.mcap", tmp_path / "resumed.mcap"
    with (tmp_path / "log").open("w") as log:
        proc = _farm("-c", str(cfg_path), "--local-workers", "2", "-o", str(killed), log=log)
        _kill_after_a_checkpoint(proc, killed)
        done = _farm("--resume", str(killed), "--local-workers", "2", "-o", str(resumed), log=log).wait()
    assert done == 0, (tmp_path / "log").read_text()
    summary = metadata(resumed)["summary"]
    assert int(summary["tournaments"]) == 1200
    records = _evaluations(resumed)
    ids = [r["eval_id"] for r in records]
    assert len(ids) == len(set(ids))  # across the crash, every evaluation recorded once
    simulated = sum(1 for r in records if not r["cached"])
    assert simulated == int(summary["evaluations"])
    workers_before = {r["worker"] for r in _evaluations(killed)}
    assert workers_before and {r["worker"] for r in records} > workers_before  # new workers went on


def test_a_running_worker_carries_on_into_the_resumed_segment_without_a_restart(tmp_path):
    from farmkit import WorkerProcess, free_port

    cfg_path = _config_file(tmp_path, 500, 0.5)
    killed, resumed = tmp_path / "killed.mcap", tmp_path / "resumed.mcap"
    listen = f"tcp/127.0.0.1:{free_port()}"  # the resumed coordinator listens where the first did
    worker = WorkerProcess(listen, tmp_path / "worker.log")  # one worker, alive across the crash
    try:
        with (tmp_path / "log").open("w") as log:
            proc = _farm("-c", str(cfg_path), "--listen", listen, "-o", str(killed), log=log)
            _kill_after_a_checkpoint(proc, killed)
            first = {r["worker"] for r in _evaluations(killed) if not r["cached"]}
            again = _farm("--resume", str(killed), "--listen", listen, "-o", str(resumed), log=log)
            assert again.wait(timeout=300) == 0, (tmp_path / "log").read_text()
        assert worker.proc.poll() is None  # never restarted
        import calendar

        started = calendar.timegm(time.strptime(metadata(resumed)["run"]["started"], "%Y-%m-%dT%H:%M:%SZ"))
        segment = [r for r in _evaluations(resumed) if r["received_at"] >= started and not r["cached"]]
        assert segment and first and {r["worker"] for r in segment} == first  # it served the new segment
    finally:
        worker.stop()


def test_resuming_a_damaged_or_foreign_record_is_a_clear_error(tmp_path):
    from typer.testing import CliRunner

    from app.cli import app

    runner = CliRunner()
    empty = tmp_path / "none.mcap"
    empty.write_bytes(b"\x89MCAP0\r\n")
    out = runner.invoke(app, ["coordinator", "--resume", str(empty), "--inprocess"])
    assert out.exit_code == 2 and "holds no checkpoint" in out.output
    out = runner.invoke(app, ["coordinator", "--resume", str(tmp_path / "missing.mcap"), "--inprocess"])
    assert out.exit_code == 2 and "no such file" in out.output
    out = runner.invoke(app, ["coordinator", "--inprocess"])
    assert out.exit_code == 2 and "give --config" in out.output
    # a real record, resumed with another configuration
    record = tmp_path / "run.mcap"
    cfg_path = _config_file(tmp_path, 30, 0)
    assert (
        runner.invoke(app, ["coordinator", "-c", str(cfg_path), "--inprocess", "-o", str(record)]).exit_code
        == 0
    )
    other = tmp_path / "other.toml"
    other.write_text(cfg_path.read_text().replace("population = 60", "population = 40"))
    out = runner.invoke(app, ["coordinator", "--resume", str(record), "-c", str(other), "--inprocess"])
    assert out.exit_code == 2 and "engine.population" in out.output
    assert not Path(str(record).replace(".mcap", "-resume1.mcap")).exists()


@pytest.mark.long
def test_a_demo_coordinator_killed_past_its_first_checkpoint_leaves_a_current_record_that_resumes(tmp_path):
    """make demo's path (CMA-ES, a recorder process, two local workers), its coordinator alone SIGKILLed
    as a crash would: the file on disk holds the latest checkpoint and every result more than 2 s old,
    and --resume goes on from it to the run's end. The budget is evaluations, not wall time: on a loaded
    machine the workers' start once took the whole of a 6 s run, and the resumed run had none left; on
    a fast day 1,500 evaluations were over before the kill."""
    text = re.sub(
        r"max_wall_time = \d+",
        "max_wall_time = 120\nmax_evaluations = 3000",
        (ROOT / "configs" / "demo.toml").read_text(),
    )
    cfg_path = tmp_path / "demo.toml"
    cfg_path.write_text(text.replace("[record]\n", "[record]\ncheckpoint_seconds = 1\n"))
    killed, resumed = tmp_path / "killed.mcap", tmp_path / "resumed.mcap"
    with (tmp_path / "log").open("w") as log:
        proc = _farm("-c", str(cfg_path), "--local-workers", "2", "-o", str(killed), log=log)
        try:

            def a_checkpoint_since_results() -> bool:
                # Checkpoints are taken on the clock, from the start: on a loaded machine two were once
                # in the file before the workers' first result, and the crash left a record with none.
                assert proc.poll() is None, (tmp_path / "log").read_text()
                if not killed.exists():
                    return False
                s = scan(killed)
                topics = {cid: ch.topic for cid, ch in s.channels.items()}
                first = min(
                    (m.log_time for m in s.messages if topics[m.channel_id] == "/evaluation"), default=None
                )
                return first is not None and any(a.log_time > first for _, a in s.attachments)

            wait_until(a_checkpoint_since_results, timeout=90, what="a checkpoint after the first result")
            time.sleep(1.5)
            at = time.time()
            os.kill(proc.pid, signal.SIGKILL)  # the coordinator only: its recorder closes the file
            proc.wait()
            wait_until(lambda: scan(killed).complete, timeout=60, what="the recorder to close the file")
        finally:
            with contextlib.suppress(ProcessLookupError):  # the group is gone already: keep the real error
                os.killpg(proc.pid, signal.SIGKILL)
        s = scan(killed)
        topics = {cid: ch.topic for cid, ch in s.channels.items()}
        results = [m.log_time / 1e9 for m in s.messages if topics[m.channel_id] == "/evaluation"]
        assert at - max(results) <= 2.0  # every result older than 2 s is in the file
        latest = max(a.log_time / 1e9 for _, a in s.attachments)
        assert at - latest <= 1.0 + 2.0  # the checkpoint taken last before the crash, give or take a flush
        cp, _ = last_in(killed)
        done = _farm("--resume", str(killed), "--local-workers", "2", "-o", str(resumed), log=log).wait()
    assert done == 0, (tmp_path / "log").read_text()
    summary = metadata(resumed)["summary"]
    assert int(summary["evaluations"]) > cp.engine.stats.evaluations
    ids = [r["eval_id"] for r in _evaluations(resumed)]
    assert len(ids) == len(set(ids)) == int(summary["evaluations"])
