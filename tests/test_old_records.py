"""Files of earlier formats stay readable: nested gene tables, nulls and 1.8e308 placeholders."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer
from typer.testing import CliRunner

from app.cli import app
from coordinator.checkpoint import last_in
from farm.codec import genome_rows
from farm.config import FarmConfig
from farm.genome import instruction_genome
from farm.task import EvalTask
from record.reader import iter_messages, load_run, metadata
from sim import evaluate

FARM = "app"  # the package whose __main__ is the farm command
TASK = EvalTask()
GENOME = instruction_genome([(1, 0.0, 0.4, 1.5), (2, 0.2, 0.5, -1.0), (0, 0.1, 1.0, 0.3)])


def write_format_2(path):
    """What a format 2 recorder wrote, message for message (the fields readers use)."""
    complete = evaluate(TASK.with_channel_width(0.05), GENOME, check=False)
    nested = {"kind": "instructions", "joints": GENOME.joints.tolist(), "values": GENOME.values.tolist()}
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="legfarm", library="legfarm")
        ids = {}
        for topic in ("/evaluation", "/best", "/population", "/farm/event"):
            sid = w.register_schema(topic, "jsonschema", b"{}")
            ids[topic] = w.register_channel(topic, "json", sid)

        def put(topic, obj, t):
            w.add_message(
                ids[topic], log_time=int(t * 1e9), data=json.dumps(obj).encode(), publish_time=int(t * 1e9)
            )

        put("/population", {"evaluations": 0, "tournaments": 0, "best": sys.float_info.max,
                            "median": sys.float_info.max, "terminated_fraction": 0.0}, 1.0)  # fmt: skip
        for i in range(3):  # a channel of 10 m: the runs stay in it, complete
            record = {
                "eval_id": i,
                "individual": i,
                "attempt": 0,
                "worker": "w1",
                "fitness": complete.fitness,
            }
            record |= {"complete": i == 2, "terminated": False, "terminated_at": None, "steps": 720}
            record |= {
                "channel_width": 10.0,
                "wall_time": 0.01,
                "dispatched_at": 1.0 + i,
                "received_at": 1.5 + i,
            }
            put("/evaluation", {**record, "genes": 3, "genome": nested}, 1.5 + i)
        put(
            "/best",
            {"eval_id": 2, "individual": 2, "fitness": complete.fitness, "evaluations": 3, "genome": nested},
            4,
        )
        put("/population", {"evaluations": 3, "tournaments": 0, "best": complete.fitness, "median": 2.0,
                            "terminated_fraction": 0.0}, 5.0)  # fmt: skip
        put("/farm/event", {"kind": "worker_joined", "eval_id": None, "worker": "w1", "reason": ""}, 0.5)
        w.add_metadata("run", {"run_id": "old", "name": "old", "seed": "1", "genome": "instructions",
                               "legfarm_format": "2"})  # fmt: skip
        w.add_metadata("config", {"task": json.dumps(TASK.to_dict())})
        w.add_metadata("summary", {"evaluations": "3"})
        w.finish()
    return complete.fitness


def test_a_format_2_file_is_read_inspected_reported_and_replayed(tmp_path):
    path = tmp_path / "old.mcap"
    fitness = write_format_2(path)
    run = load_run(path)
    assert len(run) == 3 and not run.evaluations["cached"].any() and run.best["fitness"] == fitness
    assert genome_rows(run.best["genome"]) == GENOME.values.tolist()
    info = CliRunner().invoke(app, ["inspect", str(path), "--json"])
    assert info.exit_code == 0 and json.loads(info.output)["evaluations"] == 3
    text = CliRunner().invoke(app, ["inspect", str(path)])
    assert "joint 1: 0, 0.4, 1.5" in text.output
    report = CliRunner().invoke(app, ["report", str(path), "-o", str(tmp_path / "report")])
    assert report.exit_code == 0, report.output
    replay = CliRunner().invoke(app, ["replay", str(path), "--best", "--gif", str(tmp_path / "best.gif")])
    assert replay.exit_code == 0 and "matches the recorded" in replay.output
    rerun = CliRunner().invoke(app, ["rerun", str(path)])
    assert rerun.exit_code == 1 and "before runs kept their order" in rerun.output


# Records made by the build before the layout of issue 21 (tests/fixtures/README.md): killed mid-run
# after a checkpoint, so they hold the pickled state of that build's classes under its module paths.
FIXTURES = Path(__file__).parent / "fixtures"


@pytest.mark.parametrize("name", ["gp-farm-killed.mcap", "cmaes-inprocess-killed.mcap"])
def test_a_record_and_checkpoint_of_the_build_before_the_move_load_inspect_and_resume(tmp_path, name):
    old = FIXTURES / name
    info = CliRunner().invoke(app, ["inspect", str(old), "--json"])
    assert info.exit_code == 0, info.output
    recorded = json.loads(info.output)
    assert recorded["evaluations"] > 0 and not recorded["complete_file"]
    cp, _ = last_in(old)  # every class it pickled is found under today's names
    assert cp.engine.stats.evaluations > 0
    resumed = tmp_path / "resumed.mcap"
    done = subprocess.run(
        [sys.executable, "-m", FARM, "coordinator", "-q", "--resume", str(old), "--inprocess", "-o",
         str(resumed)],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    summary = metadata(resumed)["summary"]
    assert int(summary["evaluations"]) == 600 > cp.engine.stats.evaluations  # the run's budget, reached
    ids = [json.loads(d)["eval_id"] for _, _, d in iter_messages(resumed, ["/evaluation"])]
    assert len(ids) == len(set(ids))  # the old segment's evaluations and the new ones, each once
    assert len(load_run(resumed)) == len(ids)


def test_float32_trajectories_of_format_4_are_read_and_repacked_by_a_resumed_segment(tmp_path):
    """A format 4 record kept legfarm.Trajectory float32 columns: load_run reads them as they are, and
    a resumed segment that copies them writes them packed (record/trajectory.py), within a quantum."""
    from record.schemas import schema_data
    from record.trajectory import QUANTA, pack_floats
    from record.writer import McapOut, run_metadata

    cfg = FarmConfig()
    rng = np.random.default_rng(4)
    n = 40
    cols = {"t": np.arange(1, n + 1) / 240, "tcp_x": rng.random(n), "tcp_y": rng.random(n) - 0.5}
    cols |= {"tcp_z": rng.random(n), "q0": rng.random(n), "q1": rng.random(n), "q2": rng.random(n)}
    cols |= {"tau0": rng.random(n), "tau1": rng.random(n), "tau2": rng.random(n)}
    old = tmp_path / "format4.mcap"
    with open(old, "wb") as f:
        w = Writer(f)
        w.start(profile="legfarm", library="legfarm")
        sid = w.register_schema("legfarm.Trajectory", "protobuf", schema_data("legfarm.Trajectory"))
        channel = w.register_channel("/trajectory", "protobuf", sid)
        w.add_message(channel, log_time=10**9, data=pack_floats(7, cols), publish_time=10**9)
        w.finish()
    as_float32 = load_run(old, trajectories=True).trajectories[7]
    assert all(np.array_equal(as_float32[c], np.float32(v)) for c, v in cols.items())
    new = tmp_path / "resumed.mcap"
    out = McapOut(new, cfg, run_metadata(cfg, "r-r1", None))
    out.resume_from(old, 1)
    out.close(None)
    packed = load_run(new, trajectories=True).trajectories[7]
    for c, v in cols.items():
        assert np.allclose(packed[c], v, rtol=0, atol=QUANTA[c] / 2 + 1e-7), c
