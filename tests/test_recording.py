"""The run's MCAP file, from real farm runs: complete, valid against its schemas, crash-safe, usable."""

import functools
import itertools
import json
import os
import re
import signal
import subprocess
import sys

import jsonschema
import numpy as np
import pytest
from farmkit import ROOT, record_farm_run, small_config, wait_until
from foxglove_schemas_protobuf.Log_pb2 import Log
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.exceptions import McapError
from mcap.reader import make_reader

from coordinator.listener import RecordListener
from record.feed import check_trajectory
from record.reader import iter_messages, load_run, metadata, recover, scan, summary
from record.schemas import JSON_SCHEMAS, TOPICS, decode_trajectory, encode_trajectory, schema_data
from record.trajectory import DELTA_ORDER, QUANTA, layout, pack, unpack


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    """One small real run: coordinator, two worker processes, Zenoh, the recorder; read back."""
    tmp = tmp_path_factory.mktemp("run")
    cfg = small_config(250)
    path = tmp / "run.mcap"
    summary = record_farm_run(cfg, path, flush_every=50)
    return path, summary, cfg


def test_every_evaluation_is_recorded_exactly_once_with_its_trajectory(recorded_run):
    path, summary, cfg = recorded_run
    run = load_run(path, trajectories=True)
    ids = run.evaluations["eval_id"].tolist()
    st = summary.engine.stats
    assert len(ids) == len(set(ids)) == st.results  # as many as the engine counted, simulated or cached
    cached = run.evaluations["cached"]
    assert cached.sum() == st.cache_hits > 0 and (~cached).sum() == summary.evaluations
    simulated = set(run.evaluations["eval_id"][~cached].tolist())
    assert run.trajectory_count == len(simulated) and set(run.trajectories) == simulated
    # a cached result names the evaluation it reused, which was recorded with the same genome
    records = {r["eval_id"]: r for _, _, data in _evaluation_rows(path) for r in [json.loads(data)]}
    for r in records.values():
        if r["cached"]:
            source = records[r["cached_from"]]
            assert (
                r["worker"] == "cache" and source["genome"] == r["genome"] and source["eval_id"] in simulated
            )
    assert run.tournaments == cfg.engine.max_tournaments
    assert run.complete_file and run.problem is None
    # a trajectory has one sample per step simulated (record_every = 1), and fits its record
    by_id = dict(zip(ids, run.evaluations["steps"].tolist(), strict=True))
    for eval_id, cols in list(run.trajectories.items())[:50]:
        assert len(cols["t"]) == by_id[eval_id]
    best = run.best
    assert best is not None and best["fitness"] == summary.best_fitness


def test_some_trajectories_of_a_run_are_those_of_the_whole_load_and_no_others(recorded_run):
    """load_run(trajectories=ids) and load_trajectories read an id before decoding a message (a
    report wants one trajectory of thousands): the same columns as a whole load, for those ids only."""
    from record.reader import load_trajectories

    path, _, _ = recorded_run
    whole = load_run(path, trajectories=True).trajectories
    some = sorted(whole)[::7][:5]
    for got in (load_run(path, trajectories=some).trajectories, load_trajectories(path, [*some, 10**9])):
        assert sorted(got) == some
        for eval_id in some:
            assert got[eval_id].keys() == whole[eval_id].keys()
            assert all(np.array_equal(got[eval_id][k], whole[eval_id][k]) for k in got[eval_id])


def test_a_trajectory_message_names_its_evaluation_in_its_first_bytes_or_is_decoded_whole():
    from record.trajectory import leading_eval_id, pack, pack_floats, unpack, unpack_floats

    columns = {"t": np.linspace(0.0, 1.0, 11), "tcp_x": np.linspace(-0.1, 0.1, 11)}
    for eval_id in (1, 127, 128, 300_000, 2**40):
        assert leading_eval_id(pack(eval_id, columns)) == unpack(pack(eval_id, columns))[0] == eval_id
        floats = pack_floats(eval_id, columns)
        assert leading_eval_id(floats) == unpack_floats(floats)[0] == eval_id
    assert leading_eval_id(pack(0, columns)) is None  # eval id 0 is left out: decode it whole
    assert leading_eval_id(b"") is None and leading_eval_id(b"\x08\xff") is None  # cut off
    assert leading_eval_id(b"\x10\x05") is None  # another field first


def test_json_messages_that_orjson_refuses_are_read_as_json_reads_them():
    """Records written by json.dumps hold Infinity and NaN, which orjson refuses."""
    from record.reader import message_json

    assert message_json(b'{"fitness": Infinity, "e": NaN, "n": [1, 2.5]}')["fitness"] == float("inf")
    assert message_json(b'{"a": 1.0000000000000002}') == json.loads(b'{"a": 1.0000000000000002}')


def _evaluation_rows(path):
    from record.reader import iter_messages

    return iter_messages(path, ["/evaluation"])


def _protobuf_class(schema_name, data):
    fds = descriptor_pb2.FileDescriptorSet.FromString(data)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def test_every_message_validates_against_its_channel_schema(recorded_run):
    path, _, _ = recorded_run
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert {ch.topic for ch in summary.channels.values()} == set(TOPICS)
        seen = set()
        classes = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert channel.schema_id != 0, "every channel has a schema"
            seen.add(channel.topic)
            if channel.message_encoding == "json":
                assert schema.encoding == "jsonschema"
                _validator(schema.data).validate(json.loads(message.data))
            else:
                assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf"
                cls = classes.setdefault(schema.name, _protobuf_class(schema.name, schema.data))
                decoded = cls.FromString(message.data)
                if schema.name == "legfarm.PackedTrajectory":  # our decoder reads what protobuf reads
                    eval_id, cols = unpack(message.data)
                    assert decoded.eval_id == eval_id and list(decoded.columns) == list(cols)
                    assert decoded.samples == len(cols["t"]) and decoded.delta_order == DELTA_ORDER
    assert {"/evaluation", "/trajectory", "/tournament", "/best", "/replay/tf", "/replay/scene"} <= seen


def test_replays_never_overlap_and_the_timeline_is_the_run_and_at_most_one_replay(recorded_run):
    path, _, cfg = recorded_run
    windows, last_of_run = [], 0
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if channel.topic == "/replay/scene":
                windows.append([message.log_time, message.log_time])
            elif channel.topic == "/replay/tf":
                windows[-1][1] = max(windows[-1][1], message.log_time)
            else:
                last_of_run = max(last_of_run, message.log_time)
    assert len(windows) >= 2  # the leg at rest from the first instant, then the bests
    for (_, end), (start, _) in itertools.pairwise(windows):
        assert start > end  # a newer best cuts the replay before it short
    assert windows[-1][1] - last_of_run <= cfg.task.sim.t_end * 1e9


@settings(max_examples=30)
@given(st.integers(0, 2**40), st.integers(0, 50))
def test_a_packed_trajectory_is_byte_identical_to_protobuf_and_exact_to_a_quantum(eval_id, n):
    rng = np.random.default_rng(n)
    t, tcp, q, tau = rng.random(n), rng.random((n, 3)) - 0.5, rng.random((n, 3)) * 6, rng.random((n, 3)) * 3
    data = encode_trajectory(eval_id, t, tcp, q, tau)
    cls = _protobuf_class("legfarm.PackedTrajectory", schema_data("legfarm.PackedTrajectory"))
    decoded = cls.FromString(data)
    assert decoded.SerializeToString() == data  # the library writes what we write
    back_id, cols = decode_trajectory(data)
    assert back_id == eval_id and decoded.samples == n and len(decoded.values) == 10 * n
    want = {"t": t, "tcp_x": tcp[:, 0], "q2": q[:, 2], "tau1": tau[:, 1]}
    for name, values in want.items():  # within half a quantum, and float32's rounding of that
        assert np.allclose(
            cols[name], values, rtol=0, atol=QUANTA[name] / 2 + 6e-8 * np.abs(values).max(initial=0)
        )


@settings(max_examples=40)
@given(st.integers(0, 2**40), st.integers(0, 50), st.sampled_from(["none", "cut", "quantum", "column"]))
def test_the_recorder_takes_a_packed_trajectory_only_whole_and_its_own(eval_id, n, damage):
    """check_trajectory (the recorder, on bytes from the bus) refuses a message cut short, a quantum
    that would make values not finite, a column of neither the leg nor the walk, another evaluation's."""
    rng = np.random.default_rng(n)
    data = encode_trajectory(
        eval_id, rng.random(n), rng.random((n, 3)), rng.random((n, 3)), rng.random((n, 3))
    )
    if damage == "cut":
        data = data[: len(data) - 1 - n % 3]
    elif damage == "quantum":
        data = data.replace(np.float64(QUANTA["tau2"]).tobytes(), np.float64(1e300).tobytes())
    elif damage == "column":
        data = data.replace(b"tau2", b"tau9")
    if damage == "none" and n:
        check_trajectory(data, eval_id)
        with pytest.raises(ValueError, match="of evaluation"):
            check_trajectory(data, eval_id + 1)
    else:
        with pytest.raises(ValueError):
            check_trajectory(data, eval_id)


def test_a_value_that_cannot_be_packed_is_refused_by_name():
    with pytest.raises(ValueError, match="not finite"):
        encode_trajectory(1, [0.1, 0.2], np.zeros((2, 3)), [[0, 0, np.nan], [0, 0, 0]], np.zeros((2, 3)))
    with pytest.raises(ValueError, match="too large"):
        encode_trajectory(1, [0.1], [[1e12, 0, 0]], np.zeros((1, 3)), np.zeros((1, 3)))


def test_json_schemas_are_valid_schemas():
    for schema in JSON_SCHEMAS.values():
        jsonschema.Draft202012Validator.check_schema(schema)


def test_an_existing_file_is_never_overwritten_unless_asked(tmp_path):
    path = tmp_path / "run.mcap"
    path.write_bytes(b"precious")
    with pytest.raises(FileExistsError, match="pass --overwrite"):
        RecordListener(path, small_config(), "r")
    assert path.read_bytes() == b"precious"
    out = subprocess.run(
        [sys.executable, "-m", "app", "coordinator", "-c", str(ROOT / "configs/smoke.toml"), "-o", path],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2 and "exists" in out.stderr and path.read_bytes() == b"precious"


def test_a_record_cut_at_any_byte_scans_to_a_reason_never_an_exception(recorded_run, tmp_path):
    """A file read while its writer writes, or left by a crash, ends anywhere: inside a chunk, a
    message index (a CI run once met the 8 bytes of an offset half written: struct.error), the
    summary. scan keeps what came before and says why it stopped."""
    path, _, _ = recorded_run
    data = path.read_bytes()
    whole = scan(path)
    assert whole.complete and whole.problem is None
    rng = np.random.default_rng(0)
    # the summary at the end (its indexes, many small records), and anywhere before it
    cuts = sorted({*range(len(data) - 200, len(data)), *rng.integers(8, len(data), 150).tolist()})
    cut_file = tmp_path / "cut.mcap"
    for cut in cuts:
        cut_file.write_bytes(data[:cut])
        got = scan(cut_file)
        assert got.problem, cut
        times = [m.log_time for m in got.messages]
        assert times == [m.log_time for m in whole.messages[: len(times)]], cut
        assert not got.complete or len(times) == len(whole.messages), cut  # a footer read is the end


def test_killed_coordinator_with_its_own_writer_leaves_a_readable_file_that_recovers(tmp_path):
    """--recorder inline: the file is written by the coordinator itself, so a SIGKILL leaves it
    without a footer (with a recorder process, tests/test_recorder_role.py, the recorder closes it)."""
    cfg = tmp_path / "long.toml"
    cfg.write_text(
        (ROOT / "configs/smoke.toml")
        .read_text()
        .replace("max_tournaments = 1000", "max_tournaments = 100000")
        + "\n[record]\nflush_every = 50\nflush_seconds = 0.5\n"
    )
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "coordinator", "-c", cfg, "--local-workers", "2", "-o", path, "-q",
         "--recorder", "inline"],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True,
    )  # fmt: skip
    try:
        wait_until(
            lambda: path.exists() and path.stat().st_size > 400_000, timeout=90, what="a growing run file"
        )
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        proc.stderr.close()
    # its local workers (same process group) notice that their run is gone and leave by themselves; if
    # the token's deletion does not reach them that takes a query's 10 s timeout, another query, the
    # 5 s of silence and a 1 s token check, and on a loaded machine once more than 30 s
    wait_until(lambda: not _group_alive(proc.pid), timeout=60, what="the local workers to exit")
    with open(path, "rb") as f, pytest.raises(McapError):  # no footer: the indexed reader cannot open it
        make_reader(f, validate_crcs=True).get_summary()
    broken = scan(path)
    assert not broken.complete and len(broken.messages) > 100
    fixed = tmp_path / "fixed.mcap"
    out = subprocess.run([sys.executable, "-m", "app", "log", "recover", str(path), str(fixed)],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert re.search(r"was incomplete .* wrote \d+ messages", out.stdout)
    with open(fixed, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_summary() is not None
        assert sum(1 for _ in reader.iter_messages()) == len(broken.messages)
    run = load_run(fixed)
    assert len(run) > 50 and len(set(run.evaluations["eval_id"].tolist())) == len(run)
    assert recover(fixed, tmp_path / "again.mcap").was_complete


def _group_alive(pgid):
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def test_report_writes_its_plots(recorded_run, tmp_path):
    path, _, _ = recorded_run
    out = subprocess.run([sys.executable, "-m", "app", "report", str(path), "-o", str(tmp_path / "rep")],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    names = {"convergence.png", "termination.png", "throughput.png", "best_trajectory.png", "forces.png"}
    for name in names:
        data = (tmp_path / "rep" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    index = (tmp_path / "rep" / "index.md").read_text()
    assert all(f"({n})" in index for n in names)


def test_replay_reproduces_the_recorded_fitness_and_writes_a_gif(recorded_run, tmp_path):
    path, summary, _ = recorded_run
    gif = tmp_path / "best.gif"
    out = subprocess.run([sys.executable, "-m", "app", "replay", str(path), "--best", "--gif", str(gif)],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    assert f"matches the recorded {summary.best_fitness!r}" in out.stdout
    assert gif.read_bytes()[:6] == b"GIF89a"


def test_inspect_json_has_the_promised_keys(recorded_run):
    path, summary, _ = recorded_run
    out = subprocess.run([sys.executable, "-m", "app", "inspect", str(path), "--json"],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    assert info["evaluations"] == summary.evaluations == info["trajectories"]
    assert info["best_fitness"] == summary.best_fitness and info["workers"] == 2
    for key in ("tournaments", "terminated_fraction", "lost", "redispatched", "duplicates"):
        assert key in info


def test_rest_tcp_from_geometry_equals_pybullet():
    from farm.geometry import rest_tcp
    from farm.task import EvalTask
    from sim import world_for

    task = EvalTask()
    assert np.allclose(rest_tcp(task.leg), world_for(task).rest_tcp, atol=1e-6)


def test_the_coordinator_does_not_load_pybullet():
    # its stdout is for people and scripts: PyBullet prints a banner once loaded
    modules = "app.run_bus, coordinator.listener, record.writer, record.reader"
    code = f"import sys, {modules}; print('pybullet' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "False", out.stdout + out.stderr


def test_an_inprocess_run_is_recorded_the_same_way(tmp_path):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(
        (ROOT / "configs/smoke.toml").read_text().replace("max_tournaments = 1000", "max_tournaments = 60")
    )
    path = tmp_path / "inprocess.mcap"
    out = subprocess.run(
        [sys.executable, "-m", "app", "coordinator", "-c", cfg, "--inprocess", "-o", path, "-q"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    found = re.search(r"done: (\d+) evaluations \(and (\d+) answered from the cache", out.stdout)
    n, hits = int(found.group(1)), int(found.group(2))
    run = load_run(path)
    assert len(run) == n + hits and n == run.trajectory_count and run.tournaments == 60
    assert set(run.workers) <= {"inprocess", "cache"} and run.population
    assert run.metadata["summary"]["evaluations"] == str(n)
    assert run.metadata["summary"]["cache_hits"] == str(hits) == str(int(run.evaluations["cached"].sum()))


def test_every_log_line_of_a_quiet_run_with_local_workers_lands_in_the_log_channel(tmp_path):
    from foxglove_schemas_protobuf.Log_pb2 import Log

    from record.reader import iter_messages

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(
        (ROOT / "configs/smoke.toml").read_text().replace("max_tournaments = 1000", "max_tournaments = 60")
    )
    path = tmp_path / "quiet.mcap"
    out = subprocess.run(
        [sys.executable, "-m", "app", "coordinator", "-c", cfg, "--local-workers", "2", "-o", path, "-q"],
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "INFO" not in out.stdout + out.stderr  # quiet on the console
    lines = [Log.FromString(data) for _, _, data in iter_messages(path, ["/log"])]
    joined = [m for m in lines if m.message.startswith("worker ") and m.message.endswith(" joined")]
    assert len(joined) == 2 and all(m.level == 2 and m.name == "farm.coordinator" for m in joined)
    run = load_run(path)
    assert run.events["worker_joined"] == 2  # the same two, as farm events


@pytest.mark.parametrize("payload", [b"\x12\x80", b"\x08\x05\x12\x80\x80", b"\x08", b"\x12"])
def test_a_truncated_trajectory_is_refused_with_a_reason_not_a_crash(payload):
    with pytest.raises(ValueError, match=r"not a trajectory message|empty"):
        check_trajectory(payload, 5 if payload.startswith(b"\x08\x05") else 0)


def _with_values(data: bytes, values: bytes) -> bytes:
    """``data``, a packed trajectory, with its packed values (the last field) replaced by ``values``."""
    from record.trajectory import _length_delimited

    old = bytes(layout(data).values)
    return data[: len(data) - len(_length_delimited(6, old))] + _length_delimited(6, values)


def test_a_packed_trajectory_whose_values_are_cut_or_overlong_is_refused_by_name():
    """The varints of the values are checked without decoding them: the last one must end, none may
    pass 10 bytes (the viewer's protobuf reader refuses such a message), and a valid one passes."""
    n = 50
    cols = {c: np.linspace(0.0, 0.1, n) for c in ("t", "tcp_x", "tcp_y", "tcp_z", "q0", "q1", "q2")}
    cols.update({c: np.full(n, 0.5) for c in ("tau0", "tau1", "tau2")})
    data = pack(5, cols)
    check_trajectory(data, 5)
    values = bytes(layout(data).values)
    first_end = next(i for i, b in enumerate(values) if b < 0x80)
    overlong = b"\x80" * 10 + b"\x00"  # an 11-byte varint (of 0): one value still
    middle = len(values) // 2
    middle_end = next(i for i in range(middle, len(values)) if values[i] < 0x80)
    for bad in (
        values[:-1] + bytes([values[-1] | 0x80]),  # the last value cut off
        overlong + values[first_end + 1 :],  # the first value too long
        values[: middle_end + 1] + overlong + values[middle_end + 1 :][_next_end(values, middle_end) :],
        b"\x80" * len(values),  # no value ends at all
    ):
        with pytest.raises(ValueError, match=r"cut off or longer than 10 bytes"):
            layout(_with_values(data, bad))
        with pytest.raises(ValueError, match=r"not a trajectory message"):
            check_trajectory(_with_values(data, bad), 5)
    ten = b"\x80" * 9 + b"\x00"  # 10 bytes: the longest a varint may be
    assert layout(_with_values(data, ten + values[first_end + 1 :])).samples == n


def _next_end(values: bytes, end: int) -> int:
    """How many bytes after ``end`` the next value takes (through its last byte)."""
    return next(i for i in range(end + 1, len(values)) if values[i] < 0x80) - end


BUDGETS = {  # a short run of each optimiser, through the default path (make demo's)
    # the GP's: its first complete runs are rare, and a new best is told once another worker has
    # checked it; 150 tournaments on a fast day's MuJoCo once ended with no best told
    "gp": "[engine]\npopulation = 60\ninit_length_min = 3\ninit_length_max = 20\nmax_tournaments = 300\n",
    "cmaes": '[run]\noptimizer = "cmaes"\n[channel]\nenabled = false\n[engine]\nmax_evaluations = 300\n',
}


@pytest.mark.parametrize("engine", ["pybullet", "mujoco"])
@pytest.mark.parametrize("optimizer", sorted(BUDGETS))
def test_a_best_is_a_strict_improvement_of_the_runs_best_for_every_optimizer(tmp_path, optimizer, engine):
    """/best holds exactly the run's improvements: strictly decreasing, one for each complete result
    below every complete result told before it (a bug once made every CMA-ES result a "new best"),
    for each optimiser on each engine (make demo runs MuJoCo)."""
    if engine == "mujoco":
        pytest.importorskip("mujoco")
    cfg, path = tmp_path / "run.toml", tmp_path / "run.mcap"
    body = BUDGETS[optimizer].replace("[run]\n", "") + f'[sim]\nengine = "{engine}"\n'
    cfg.write_text(f'[run]\nname = "{optimizer}"\nseed = 5\n' + body)
    done = subprocess.run(
        [sys.executable, "-m", "app", "coordinator", "-c", cfg, "--local-workers", "2", "-o", path, "-q"],
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    bests = [json.loads(d) for _, _, d in iter_messages(path, ["/best"])]
    fitness = [b["fitness"] for b in bests]
    assert fitness and all(b < a for a, b in itertools.pairwise(fitness))
    improvements, lowest = 0, float("inf")
    for _, _, data in iter_messages(path, ["/evaluation"]):  # in the order they were told
        r = json.loads(data)
        if r["cut"] == "complete" and r["error"] < lowest:
            improvements, lowest = improvements + 1, r["error"]
    assert len(bests) == improvements
    meta = metadata(path)
    assert fitness[-1] == float(meta["summary"]["best_fitness"])
    assert meta["run"]["physics"] == engine and (engine != "mujoco" or meta["run"]["mujoco"] != "unknown")
    assert summary(load_run(path))["physics"] == engine  # farm inspect's, from the recorded task
    _every_json_message_fits_its_own_schema(path)
    lines = [Log.FromString(d).message for _, _, d in iter_messages(path, ["/log"])]
    assert lines[-1].startswith("run ended: ") and f"best fitness {fitness[-1]:.6g}" in lines[-1]


@functools.cache
def _validator(schema: bytes):
    """The schema's validator, made once: jsonschema.validate compiles the schema for every message."""
    spec = json.loads(schema)
    return jsonschema.validators.validator_for(spec)(spec)


def _every_json_message_fits_its_own_schema(path):
    """Each json message validates against the jsonschema its own channel carries in the file."""
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f, validate_crcs=True).iter_messages(
            log_time_order=False
        ):
            if channel.message_encoding == "json":
                _validator(schema.data).validate(json.loads(message.data))


def test_the_log_channel_has_a_progress_line_every_ten_seconds_and_the_runs_end(tmp_path):
    """The listener on a clock of the test's own, ticked for 25 s, writes a real file: its /log has a
    progress line at 10 and 20 s, and the run's end after them."""
    from coordinator.inprocess import InProcessView
    from coordinator.optimizer import make_optimizer

    now = [1000.0]
    cfg = small_config(10)
    listener = RecordListener(tmp_path / "run.mcap", cfg, "r", clock=lambda: now[0])
    view = InProcessView(make_optimizer(cfg))
    for _ in range(26):
        listener.tick(view)
        now[0] += 1.0
    listener.close({"evaluations": "0", "best_fitness": "inf", "wall_time": "25.0"})
    logs = [(t, Log.FromString(d).message) for _, t, d in iter_messages(tmp_path / "run.mcap", ["/log"])]
    progress = [t for t, m in logs if m.startswith("progress: ")]
    assert progress == [1010e9, 1020e9]
    assert logs[-1][1].startswith("run ended: 0 evaluations")


@given(
    st.integers(1, 800),
    st.sampled_from([0.0, -0.0, 1e-300, 0.25, -3.5]),
    st.integers(0, 2**32 - 1),
)
@settings(max_examples=60, deadline=None)
def test_a_drawn_path_encodes_to_the_bytes_protobuf_makes_point_by_point(n, special, seed):
    """record/scene.py writes a path's points with numpy; the message is the one appending Point3
    messages makes, to the byte (zeros and negative zeros included), and every drawn point is a
    sample of the path, its last among them."""
    from foxglove_schemas_protobuf.Color_pb2 import Color
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
    from foxglove_schemas_protobuf.Point3_pb2 import Point3

    from record.scene import PATH_POINTS, _line

    xyz = np.random.default_rng(seed).normal(size=(n, 3))
    xyz[::3, 1] = special
    color = Color(r=1.0, g=0.5, b=0.1, a=1.0)
    line = _line(xyz, color, 3.0)
    drawn = np.array([(p.x, p.y, p.z) for p in line.points])
    if n <= PATH_POINTS:
        assert np.array_equal(drawn, xyz)  # bit for bit: the doubles went through unchanged
    else:
        assert len(drawn) <= PATH_POINTS + 1
    assert np.array_equal(drawn[-1], xyz[-1]) and all(any((row == xyz).all(1)) for row in drawn)
    reference = LinePrimitive(type=LinePrimitive.LINE_STRIP, thickness=3.0, scale_invariant=True, color=color)
    reference.pose.orientation.w = 1.0
    for x, y, z in drawn:
        reference.points.append(Point3(x=x, y=y, z=z))
    assert line.SerializeToString() == reference.SerializeToString()


def test_each_chunk_is_zstd_at_the_writers_level(recorded_run):
    """mcap's writer compresses at zstd's default (3); the record's chunks are at ours (1), chosen for
    the recorder's CPU (record/writer.py): each decompresses to its data and is that data at level 1."""
    import zstandard
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    from record.writer import ZSTD_LEVEL

    path, _, _ = recorded_run
    with path.open("rb") as f:
        records = StreamReader(f, skip_magic=False, emit_chunks=True).records
        chunks = [r for r in records if isinstance(r, Chunk)]
    assert chunks and ZSTD_LEVEL == 1
    for c in chunks:
        data = zstandard.ZstdDecompressor().decompress(c.data, max_output_size=c.uncompressed_size)
        assert c.compression == "zstd" and len(data) == c.uncompressed_size
        assert c.data == zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress(data)


def test_a_chunk_read_short_while_its_writer_writes_it_ends_the_scan_there(recorded_run, monkeypatch):
    """A file read while its writer is in the middle of a chunk: mcap's stream reader takes a short
    read of the chunk's bytes as the chunk, and the read after it gets the bytes written since, so a
    chunk with half its zstd frame comes out. scan keeps what came before it and says why it stopped
    (a ZstdError, "did not decompress full frame", once escaped it in the kill test's wait)."""
    path, _, _ = recorded_run
    real_open = open

    class HalfReadOnce:  # the first large read returns half, as at the end of a file being written
        def __init__(self, f):
            self.f, self.done = f, False

        def read(self, n=-1):
            if n > 10_000 and not self.done:
                self.done = True
                return self.f.read(n // 2)
            return self.f.read(n)

        def __getattr__(self, name):
            return getattr(self.f, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

    whole = scan(path)
    monkeypatch.setattr(
        "record.reader.open", lambda p, mode="r": HalfReadOnce(real_open(p, mode)), raising=False
    )
    s = scan(path)
    assert s.problem is not None and not s.complete
    assert len(s.messages) < len(whole.messages)


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_the_records_mcap_writer_writes_the_bytes_mcaps_own_writer_does(compression):
    """record/writer.py's _Writer does add_message's work in fewer steps, reaching into mcap's
    private state: a file written through it is the library's own, byte for byte (several chunks,
    three channels, times out of order, attachments and flushes between the messages)."""
    import io

    from mcap.writer import CompressionType, Writer

    from record.writer import _Writer

    def written(cls: type) -> bytes:
        rng = np.random.default_rng(5)
        out = io.BytesIO()
        kind = CompressionType.ZSTD if compression == "zstd" else CompressionType.NONE
        w = cls(out, chunk_size=1 << 14, compression=kind)
        w.start(profile="legfarm", library="legfarm")
        sid = w.register_schema("s", "jsonschema", b"{}")
        channels = [w.register_channel(f"/t{i}", "json", sid) for i in range(3)]
        w.add_metadata("run", {"a": "b"})
        t = 10**18
        for i in range(3000):
            t += int(rng.integers(-1000, 10**6))
            channel = channels[int(rng.integers(0, 3))]
            w.add_message(channel, log_time=t, data=rng.bytes(int(rng.integers(0, 300))), publish_time=t + 5)
            if i % 700 == 0:
                w.add_attachment(t, t, "checkpoint", "application/octet-stream", rng.bytes(100))
                w.flush()
        w.finish()
        return out.getvalue()

    mine, theirs = written(_Writer), written(Writer)
    assert len(mine) > 100_000 and mine == theirs


def test_the_records_summary_counts_the_work_requests_the_results_came_in(recorded_run):
    """benchmarks/demo.py reads results a request from it (the batching the workers reach)."""
    from record.reader import metadata

    path, summary, _ = recorded_run
    queries = int(metadata(path)["summary"]["queries"])
    assert queries == summary.stats.queries
    assert queries >= summary.evaluations / 64 > 0  # a request carries at most 64 results
