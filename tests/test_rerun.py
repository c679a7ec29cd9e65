"""farm rerun: a recorded run, in process or through the real farm, driven again call by call."""

import json
import subprocess
import sys

import pytest
from farmkit import record_farm_run, small_config, smoke_config_file
from mcap.writer import Writer
from typer.testing import CliRunner

from app.cli import app
from app.rerun import RerunError, rerun
from record.reader import scan


def tampered_copy(src, dst, eval_id, factor):
    """The same record with one simulated evaluation's errors scaled by ``factor``."""
    s = scan(src)
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start(profile="legfarm", library="test")
        schemas = {sid: w.register_schema(sc.name, sc.encoding, sc.data) for sid, sc in s.schemas.items()}
        channels = {
            cid: w.register_channel(ch.topic, ch.message_encoding, schemas[ch.schema_id], ch.metadata)
            for cid, ch in s.channels.items()
        }
        for m in s.messages:
            data = m.data
            if s.channels[m.channel_id].topic == "/evaluation":
                rec = json.loads(data)
                if rec["eval_id"] == eval_id:
                    rec["error"] *= factor
                    rec["records_e"] = [e * factor for e in rec["records_e"]]
                    rec["records_d2"] = [d * factor for d in rec["records_d2"]]
                    data = json.dumps(rec).encode()
            w.add_message(channels[m.channel_id], m.log_time, data, m.publish_time)
        for md in s.metadata:
            w.add_metadata(md.name, md.metadata)
        w.finish()


@pytest.fixture(scope="module")
def smoke_record(tmp_path_factory):
    """configs/smoke.toml, 500 tournaments, run in process by the command and recorded (the tests read,
    never change it). Half the smoke run: rerunning is call by call, its length checks nothing more."""
    folder = tmp_path_factory.mktemp("rerun")
    path = folder / "run.mcap"
    done = subprocess.run(
        [sys.executable, "-m", "app", "coordinator", "-c", str(smoke_config_file(folder, 500)), "--inprocess",
         "-o", str(path), "-q"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    return path


def test_an_inprocess_run_is_driven_again_to_the_same_state_bit_for_bit(tmp_path, smoke_record):
    path = smoke_record
    recorded = rerun(path)
    assert recorded.same and recorded.tells > 700 and recorded.calls > recorded.tells
    out = CliRunner().invoke(app, ["rerun", str(path), "--simulate"])
    assert out.exit_code == 0, out.output
    assert "the same run, bit for bit" in out.output and f"{recorded.tells} simulated again" in out.output
    bad = tmp_path / "tampered.mcap"
    tampered_copy(path, bad, eval_id=300, factor=1 + 1e-15)  # the last digit: simulating again sees it
    with pytest.raises(RerunError, match="evaluation 300 simulated again gives"):
        rerun(bad, simulate=True)
    tampered_copy(path, bad, eval_id=300, factor=0.01)  # a result that would have changed the run
    out = CliRunner().invoke(app, ["rerun", str(bad)])
    assert out.exit_code == 1 and (
        "DIFFERENT from the recorded run" in out.output or "handed out" in out.output
    )


def test_a_farm_run_with_real_workers_is_driven_again_in_process(tmp_path):
    cfg = small_config(300)
    path = tmp_path / "farm.mcap"
    summary = record_farm_run(cfg, path)
    assert len(summary.stats.per_worker) == 2  # both workers took part: the order is theirs
    for simulate in (False, True):
        r = rerun(path, simulate=simulate)
        assert r.same, r
        assert r.best_fitness == summary.best_fitness and r.digest == summary.engine.digest()


def test_a_record_without_the_order_is_refused_clearly(tmp_path, smoke_record):
    from record.reader import recover

    old = tmp_path / "old.mcap"
    recover(smoke_record, old)  # then claim an older format
    s = scan(old)
    with open(tmp_path / "v2.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        for md in s.metadata:
            w.add_metadata(
                md.name, {**md.metadata, "legfarm_format": "2"} if md.name == "run" else md.metadata
            )
        w.finish()
    out = CliRunner().invoke(app, ["rerun", str(tmp_path / "v2.mcap")])
    assert out.exit_code == 1 and "before runs kept their order" in out.output
