"""The hexapod walk (issue 14): task kinds, gait genomes, the walk's fitness in real PyBullet, its
record, and bad input on both sides."""

from __future__ import annotations

import json
import math

import msgpack
import numpy as np
import pytest

from farm.config import ConfigError, config_from_dict, task_from_dict
from farm.gait import _GRID, gait_parameters, periodic_curve, walk_torques
from farm.genome import GenomeError, GenomeKind, random_genome, spline_genome, validate
from farm.task import EvalTask, FallRule, GaitMode, SimSettings, WalkSpec, WalkTask, task_of
from farm.termination import ErrorProfile, ProfileError, check_profile, complete_profile
from farm.wire import (
    WireError,
    WireResult,
    WireTask,
    WireTrajectory,
    WorkReply,
    decode_work_reply,
    encode_work_reply,
    result_from_list,
    result_to_list,
    trajectory_of_columns,
)
from record.feed import check_trajectory
from record.schemas import decode_trajectory, encode_trajectory, encode_wire_trajectory
from record.trajectory import QUANTA, TRAJECTORY_FIELDS, unpack

SHORT = WalkTask(sim=SimSettings(t_end=1.5, record_every=8), walk=WalkSpec(robots=2))


def gait(*genes: tuple[int, float, float]):
    from farm.genome import Genome

    return Genome.from_arrays(GenomeKind.GAIT, [g[0] for g in genes], [g[1:] for g in genes])


# -- task kinds ----------------------------------------------------------------------------------------
def test_the_leg_tasks_description_and_hash_are_what_they_were_before_kinds():
    d = EvalTask().to_dict()
    assert "kind" not in d
    # the hash every earlier record names the default task by (this commit must not change it)
    assert EvalTask().content_hash() == "a7cdbdf8e2dedcae"
    assert task_of(json.loads(json.dumps(d))) == EvalTask()


def test_a_walk_task_travels_by_content_hash_and_comes_back_equal():
    task = WalkTask(walk=WalkSpec(robots=2, aggregate=FallRule.MEAN, gait=GaitMode.FULL))
    back = task_from_dict(msgpack.unpackb(msgpack.packb(task.to_dict())), "bus")
    assert back == task and back.content_hash() == task.content_hash()
    assert task.content_hash() != WalkTask().content_hash() != EvalTask().content_hash()


WALK = {"task": {"kind": "hexapod-walk"}}


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (WALK | {"channel": {"width": 0.1}}, r"\[channel\]: has no meaning for a hexapod-walk"),
        (WALK | {"run": {"genome": "spline"}}, r"'spline' does not fit a hexapod-walk task"),
        ({"run": {"genome": "gait"}}, r"'gait' does not fit a leg-trajectory task"),
        ({"task": {"kind": "quadruped"}}, r"\[task\] kind: 'quadruped' is not one of"),
        (WALK | {"walk": {"robots": 0}}, r"\[walk\] robots: 0 is outside"),
        (WALK | {"walk": {"aggregate": "best"}}, r"\[walk\] aggregate: 'best'"),
        (WALK | {"walk": {"period_min": 3.0}}, r"period_min: 3.0 exceeds period_max"),
        (WALK | {"run": {"optimizer": "cmaes"}}, r"\[run\] optimizer: .* a walk needs 'gp'"),
        ({"hexapod": {"tolerance": 0.1}}, r"\[hexapod\]: has no meaning for a leg-trajectory task"),
        (WALK | {"hexapod": {"tolerance": 0.7}}, r"\[hexapod\] tolerance: 0.7 is outside"),
        (
            WALK | {"hexapod": {"body_size": [1e200, 0.36, 0.06]}},
            r"\[hexapod\] body_size: 1e\+200 is outside",
        ),
        (
            WALK | {"hexapod": {"body_size": [0.24, 0.2, 0.06]}},
            r"body_size: its length \(y\) must hold the legs",
        ),
        (WALK | {"walk": {"energy_weight": 1e308}}, r"\[walk\] energy_weight: 1e\+308 is outside"),
        (
            WALK | {"walk": {"min_height": 0.5}},
            r"\[walk\] min_height: 0.5 m: the robot stands at most 0.45 m",
        ),
        (
            WALK | {"walk": {"robots": 64}, "sim": {"t_end": 100.0}},
            r"\[walk\] robots: 64 robots x 24000 steps",
        ),
        (WALK | {"engine": {"target_fitness": 0.0}}, r"\[engine\] target_fitness: .* no target for walks"),
        ({"engine": {"init_gait": "tripod"}}, r"\[engine\] init_gait: sets phase offsets"),
        (
            WALK | {"walk": {"gait": "full"}, "engine": {"init_gait": "wave"}},
            r"\[engine\] init_gait: sets phase offsets: only a walk with \[walk\] gait = 'shared'",
        ),
        (WALK | {"engine": {"init_gait": "trot"}}, r"\[engine\] init_gait: 'trot' is not one of"),
        (
            WALK | {"genome": {"max_genes": 12}, "engine": {"init_gait": "tripod", "init_length_max": 8}},
            r"\[engine\] init_gait: adds an offset gene per leg: init_length_max 8 \+ 6 exceeds",
        ),
    ],
)
def test_bad_walk_configs_are_refused_naming_the_key(data, message):
    with pytest.raises(ConfigError, match=message):
        config_from_dict(data)


@pytest.mark.parametrize("init_gait", ["tripod", "wave"])
def test_initial_genomes_start_from_the_chosen_gait_and_are_otherwise_as_random_as_before(init_gait):
    from coordinator.optimizer import make_optimizer
    from farm.gait import INIT_GAITS

    seeded = config_from_dict(WALK | {"engine": {"init_gait": init_gait}})
    plain = config_from_dict(WALK)
    task = seeded.task
    p = task.pattern_joints
    asked = make_optimizer(seeded).ask(30)
    before = make_optimizer(plain).ask(30)
    for a, b in zip(asked, before, strict=True):
        offset_ids = a.genome.joints[a.genome.joints > p]
        assert sorted(offset_ids.tolist()) == list(range(p + 1, p + 7))  # one gene per leg
        _, offsets = gait_parameters(a.genome, task)
        assert np.allclose(offsets, INIT_GAITS[init_gait], atol=1e-12)
        mine, theirs = a.genome.joints <= p, b.genome.joints <= p  # pattern and period: untouched
        assert np.array_equal(a.genome.joints[mine], b.genome.joints[theirs])
        assert np.array_equal(a.genome.values[mine], b.genome.values[theirs])
    assert len({tuple(gait_parameters(r.genome, task)[1]) for r in before}) == len(before)  # random


def test_a_walk_config_gets_a_gait_genome_and_never_bounds():
    cfg = config_from_dict({"task": {"kind": "hexapod-walk"}, "engine": {"bound": True}})
    assert cfg.run.genome is GenomeKind.GAIT and cfg.engine.bound is False
    assert cfg.task.sim.t_end == 10.0 and cfg.task.walk.robots == 3


@pytest.mark.parametrize(
    ("d", "message"),
    [
        ({"kind": "hexapod-walk", "hexapod": {"leg": 3}}, r"\[hexapod\] leg: must be a table"),
        ({"kind": "x"}, r"task kind 'x' is unknown"),
        ({"kind": "hexapod-walk", "sim": {"t_end": 1e9}}, r"\[sim\] t_end"),
        ({"kind": "hexapod-walk", "walk": {"robots": 10**6}}, r"\[walk\] robots"),
        ({"kind": "hexapod-walk", "trajectory": {}}, r"unknown part 'trajectory'"),
    ],
)
def test_a_bad_task_description_from_the_bus_is_refused_with_a_reason(d, message):
    with pytest.raises(ConfigError, match=message):
        task_from_dict(d, "bus")


# -- gait genomes --------------------------------------------------------------------------------------
def test_a_genome_of_the_wrong_kind_or_robot_is_refused_by_validation():
    walk = WalkTask().bounds
    with pytest.raises(GenomeError, match="a spline genome does not fit this task, which takes gait"):
        validate(spline_genome([(0, 1.0, 0.5)]), walk)
    with pytest.raises(
        GenomeError, match="a gait genome does not fit this task, which takes instructions or spline"
    ):
        validate(gait((0, 0.5, 1.0)), EvalTask().bounds)
    with pytest.raises(GenomeError, match=r"joint = 10 is unknown; allowed joints are integers in \[0, 9\]"):
        validate(gait((10, 0.5, 1.0)), walk)
    with pytest.raises(GenomeError, match=r"value = 0.5 is outside \[0, 0\] \(joint 3\)"):
        validate(gait((3, 0.5, 0.5)), walk)  # the period gene carries nothing in its value column
    with pytest.raises(GenomeError, match=r"joint = 19 is unknown.*\[0, 18\]"):
        validate(gait((19, 0.5, 0.0)), WalkTask(walk=WalkSpec(gait=GaitMode.FULL)).bounds)


def test_a_periodic_curve_is_periodic_smooth_and_inside_its_points():
    rng = np.random.default_rng(3)
    for m in (2, 3, 5, 9):
        phases, values = rng.random(m), rng.uniform(-3, 3, m)
        c = periodic_curve(phases, values)
        assert c.shape == (_GRID,)
        assert values.min() - 1e-9 <= c.min() and c.max() <= values.max() + 1e-9  # convex hull
        steps = np.abs(np.diff(np.append(c, c[0])))  # across the period's end as inside it
        assert steps.max() < 6 * np.abs(np.diff(values)).max() / m + 0.2
    assert (periodic_curve([], []) == 0).all()
    assert (periodic_curve([0.3], [1.25]) == 1.25).all()
    # shifting every point's phase by a share of the period shifts the curve by as much
    a = periodic_curve([0.1, 0.4, 0.7], [1.0, -1.0, 0.5])
    b = periodic_curve([0.35, 0.65, 0.95], [1.0, -1.0, 0.5])
    assert np.allclose(np.roll(a, _GRID // 4), b, atol=0.02)


def test_gait_parameters_average_periods_and_take_the_circular_mean_of_offsets():
    task = WalkTask()
    period, offsets = gait_parameters(
        gait((3, 0.0, 0), (3, 1.0, 0), (4, 0.95, 0), (4, 0.05, 0), (6, 0.25, 0)), task
    )
    assert period == pytest.approx((task.walk.period_min + task.walk.period_max) / 2)
    assert offsets[0] == pytest.approx(0.0, abs=1e-9) or offsets[0] == pytest.approx(1.0)
    assert offsets[2] == pytest.approx(0.25) and offsets[1] == 0.0
    assert gait_parameters(gait(), task)[0] == pytest.approx(1.15)


def test_the_shared_pattern_is_copied_with_offsets_and_mirrored_on_the_left():
    task = WalkTask(sim=SimSettings(t_end=2.0))
    g = gait((0, 0.2, 1.0), (0, 0.7, -2.0), (1, 0.5, 2.5), (3, 0.0, 0), (4 + 1, 0.5, 0), (4 + 3, 0.0, 0))
    table = walk_torques(g, task)
    assert table.shape == (task.sim.n_steps, 18)
    per = round(task.walk.period_min / task.sim.dt)  # u = 0: the shortest period, 72 steps
    half = per // 2
    assert np.allclose(table[: per - half, 3], table[half:per, 0], atol=0.05)  # leg 1: half a period later
    assert np.allclose(table[:, 9], -table[:, 0])  # leg 3 (left front) turns its hip the other way
    assert np.allclose(table[:, 10], table[:, 1])  # ... but lifts as the right legs do
    assert np.abs(table).max() <= 3.0
    with pytest.raises(ValueError, match="a walk is driven by a gait genome, not spline"):
        walk_torques(spline_genome([(0, 1.0, 0.5)]), task)


# -- the walk in PyBullet ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def walked():
    from sim import evaluate

    rng = np.random.default_rng(11)
    genomes = [random_genome(GenomeKind.GAIT, SHORT.bounds, 12, rng) for _ in range(4)]
    return genomes, [evaluate(SHORT, g) for g in genomes]


def test_a_walk_is_a_pure_function_of_task_and_genome(walked):
    from sim import evaluate

    genomes, results = walked
    again = [evaluate(SHORT, g) for g in reversed(genomes)][::-1]
    assert [r.fitness for r in again] == [r.fitness for r in results]
    assert len({r.fitness for r in results}) == len(results)


def test_a_robot_that_cannot_stand_falls_ends_early_and_pays_for_it():
    from sim import evaluate

    task = WalkTask(sim=SimSettings(t_end=4.0, record_every=8), walk=WalkSpec(robots=1))
    r = evaluate(task, gait())  # no torque: the legs fold and the body sinks below min_height
    assert r.terminated and r.terminated_at is not None and r.terminated_at < task.sim.t_end
    assert r.steps < task.sim.n_steps
    share_left = (task.sim.t_end - r.terminated_at) / task.sim.t_end
    walked = float(r.trajectory.tcp[-1, 1] - r.trajectory.tcp[0, 1])
    assert r.fitness == pytest.approx(-walked + task.walk.fall_penalty * (1 + share_left), abs=0.02)
    assert r.trajectory.tcp[-1, 2] < task.walk.min_height


def test_the_worst_of_the_fuzzy_robots_scores_and_the_mean_is_no_worse(walked):
    from sim import evaluate

    genomes, results = walked
    mean_task = WalkTask(sim=SHORT.sim, walk=WalkSpec(robots=2, aggregate=FallRule.MEAN))
    one = WalkTask(sim=SHORT.sim, walk=WalkSpec(robots=1))
    for g, worst in zip(genomes, results, strict=True):
        mean = evaluate(mean_task, g).fitness
        first = evaluate(one, g).fitness
        assert mean <= worst.fitness + 1e-12 and first <= worst.fitness + 1e-12
    # the two robots are different robots: some genome walks differently on them
    assert any(evaluate(mean_task, g).fitness != r.fitness for g, r in zip(genomes, results, strict=True))


def test_an_energy_weight_charges_the_mechanical_work():
    from sim import evaluate

    g = gait((1, 0.2, 2.0), (1, 0.6, -1.0), (2, 0.5, 1.5))
    base = evaluate(SHORT, g)
    costly = evaluate(WalkTask(sim=SHORT.sim, walk=WalkSpec(robots=2, energy_weight=0.1)), g)
    assert costly.fitness > base.fitness


def test_a_walks_trajectory_has_every_joint_the_body_pose_and_the_feet(walked):
    _, results = walked
    tr = results[0].trajectory
    n = len(tr)
    assert tr.joint_angles.shape == (n, 18) and tr.torques.shape == (n, 18)
    assert tr.body_orientation.shape == (n, 4) and tr.contacts.shape == (n, 6)
    assert np.allclose(np.linalg.norm(tr.body_orientation, axis=1), 1.0, atol=1e-5)
    assert set(np.unique(tr.contacts)) <= {0.0, 1.0}
    assert np.diff(tr.t).min() > 0


# -- the wire and the record ----------------------------------------------------------------------------
def test_a_walks_result_crosses_the_wire_and_its_message_decodes(walked):
    _, results = walked
    r = results[0]
    wt = WireTrajectory.of(r.trajectory)
    res = WireResult(5, 0, r.profile, r.wall_time, None, wt, token=b"t" * 16)
    back = result_from_list(
        msgpack.unpackb(msgpack.packb(result_to_list(res))),
        n_steps=SHORT.sim.n_steps,
        check_every=0,
        signed=True,
    )
    assert back.profile == r.profile and back.profile.error == r.fitness
    for a, b in zip(back.trajectory.columns(), wt.columns(), strict=True):
        assert np.array_equal(a, b)
    payload = encode_wire_trajectory(5, wt)
    check_trajectory(payload, 5)
    got, cols = decode_trajectory(payload)
    again = trajectory_of_columns(cols, 18)  # to within each column's quantum (record/trajectory.py)
    assert got == 5 and np.allclose(again.joint_angles, wt.joint_angles, rtol=0, atol=QUANTA["q0"])
    assert np.array_equal(again.contacts, wt.contacts)
    assert np.allclose(again.body_orientation, wt.body_orientation, rtol=0, atol=QUANTA["body_qw"])


def test_a_legs_trajectory_message_holds_the_ten_columns_of_a_leg_only():
    t = np.arange(1, 4, dtype=np.float32)
    three = np.ones((3, 3), dtype=np.float32)
    payload = encode_trajectory(2, t, three, three, three)
    assert list(unpack(payload)[1]) == list(TRAJECTORY_FIELDS)
    _, cols = decode_trajectory(payload)
    assert all(len(cols[f"q{j}"]) == 0 for j in range(3, 18)) and len(cols["body_qw"]) == 0


def test_a_message_with_only_some_of_a_walks_columns_is_refused():
    t = np.arange(1, 4, dtype=np.float32)
    payload = encode_trajectory(2, t, np.ones((3, 3)), np.ones((3, 18)), np.ones((3, 18)))  # no body pose
    with pytest.raises(ValueError, match="neither a leg's nor a walk's"):
        check_trajectory(payload, 2)
    short = payload + encode_trajectory(0, t[:2], np.ones((2, 3)), np.ones((2, 18)), np.ones((2, 18)))[-20:]
    with pytest.raises(ValueError):
        check_trajectory(short, 2)


def test_a_negative_score_passes_only_for_a_signed_task_and_only_as_a_final_score():
    n = SHORT.sim.n_steps
    p = complete_profile(-1.5, n)
    assert check_profile(p, n, 0, signed=True) is p
    with pytest.raises(ProfileError, match="not a finite non-negative number"):
        check_profile(p, n, 0)
    with_records = ErrorProfile(n, n, -1.0, p.cut, math.inf, math.inf, (3,), (0.1,), (0.2,))
    with pytest.raises(ProfileError, match="a final score of at most"):
        check_profile(with_records, n, 0, signed=True)
    # any record column, even without steps (a NaN there made the profile unequal to itself)
    for d2, e in [((math.nan,), ()), ((), (0.2,)), ((0.1,), (0.2, 0.3))]:
        with pytest.raises(ProfileError, match="a final score of at most"):
            check_profile(ErrorProfile(n, n, -1.0, p.cut, math.inf, math.inf, (), d2, e), n, 0, signed=True)


def test_a_worker_refuses_a_task_whose_genome_is_for_another_robot():
    ok = gait((0, 0.5, 1.0))
    leg_genome = spline_genome([(0, 1.0, 0.5)])
    data = encode_work_reply(
        WorkReply(
            "r",
            "h",
            (
                WireTask(1, 0, 0.1, False, 0, leg_genome, token=b"a" * 16),
                WireTask(2, 0, 0.1, False, 0, ok, token=b"b" * 16),
            ),
            False,
        )
    )
    reply, refused = decode_work_reply(data, WalkTask().bounds)
    assert [t.eval_id for t in reply.tasks] == [2]
    assert refused[0][0] == 1 and "a spline genome does not fit this task, which takes gait" in refused[0][2]


def test_a_walk_no_robot_of_these_legs_could_make_is_refused_before_anyone_checks_it():
    from test_verify import HandDriven

    from farm.task import MAX_WALK_SPEED

    h = HandDriven(config_from_dict(WALK))
    h.join("liar")
    far, fair = h.take("liar", 2)
    t_end = h.c.cfg.task.sim.t_end
    h.answer("liar", far, -1.01 * MAX_WALK_SPEED * t_end)  # 50.5 m in 10 s
    assert h.c.stats.bad_messages == 1 and h.c.engine.stats.evaluations == 0
    h.answer("liar", fair, -0.5)  # half a metre: a walk these legs can make
    assert h.c.stats.bad_messages == 1 and h.c.engine.stats.best_fitness == -0.5


def test_a_leg_profile_with_channel_records_is_not_taken_for_a_walk():
    from farm.wire import profile_to_dict

    n = SHORT.sim.n_steps
    lying = profile_to_dict(
        ErrorProfile(n, n, 0.5, complete_profile(0, n).cut, math.inf, math.inf, (3,), (0.1,), (0.2,))
    )
    item = [1, 0, lying, 0.1, None, None, b"", b""]
    with pytest.raises(WireError, match="a final score of at most"):
        result_from_list(item, n_steps=n, check_every=0, signed=True)


# -- through the farm: real Zenoh, worker processes, the record read back ----------------------------
def _walk_config(tmp_path, evaluations: int = 40):
    from farm.config import load_config

    path = tmp_path / "walk.toml"
    path.write_text(
        '[run]\nname = "walk-test"\nseed = 4\n[task]\nkind = "hexapod-walk"\n[walk]\nrobots = 2\n'
        "[sim]\nt_end = 1.5\nrecord_every = 8\n"
        '[engine]\npopulation = 12\ninit_length_min = 4\ninit_length_max = 10\ninit_gait = "tripod"\n'
        f"max_evaluations = {evaluations}\n"
    )
    return load_config(path)


@pytest.fixture(scope="module")
def walk_record(tmp_path_factory):
    from farmkit import record_farm_run

    tmp = tmp_path_factory.mktemp("walk")
    cfg = _walk_config(tmp)
    path = tmp / "walk.mcap"
    summary = record_farm_run(cfg, path, flush_every=20)
    return path, summary, cfg


def test_a_walk_evolves_through_the_farm_and_every_evaluation_is_recorded_once(walk_record):
    from record.reader import load_run

    path, summary, cfg = walk_record
    run = load_run(path, trajectories=True)
    ids = list(run.evaluations["eval_id"])
    assert len(ids) == len(set(ids)) >= cfg.engine.max_evaluations
    assert summary.best_fitness == min(b["fitness"] for b in run.bests)
    some = next(iter(run.trajectories.values()))
    assert len(some["q17"]) == len(some["t"]) == len(some["contact5"]) == len(some["body_qw"]) > 0
    from farm.codec import genome_from_json
    from farm.gait import INIT_GAITS

    first = [genome_from_json(g) for i, g in zip(ids, run.genomes, strict=True) if i < cfg.engine.population]
    assert len(first) == cfg.engine.population  # [engine] init_gait = "tripod": they start as tripods
    assert all(np.allclose(gait_parameters(g, cfg.task)[1], INIT_GAITS["tripod"]) for g in first)


def test_inspect_names_a_walks_genes_by_what_they_drive(walk_record):
    from typer.testing import CliRunner

    from app.cli import app

    path, _, _ = walk_record
    out = CliRunner().invoke(app, ["inspect", str(path)])
    assert out.exit_code == 0, out.output
    genes = [line for line in out.output.splitlines() if line.startswith("  gene ")]
    assert genes and any("phase offset (u)" in g for g in genes)  # tripod starts: every leg has one
    assert all(("point (phase, torque)" in g) or ("(u)" in g) for g in genes)


def test_a_walk_record_validates_and_replays_the_walker_in_3d(walk_record):
    import jsonschema
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from mcap.reader import make_reader

    from record.schemas import JSON_SCHEMAS

    path, _, _ = walk_record
    frames: set[str] = set()
    walked = []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f, validate_crcs=True).iter_messages(
            topics=["/replay/tf", "/replay/walk"]
        ):
            if channel.topic == "/replay/tf":
                frames |= {tf.child_frame_id for tf in FrameTransforms.FromString(message.data).transforms}
            else:
                obj = json.loads(message.data)
                jsonschema.validate(obj, JSON_SCHEMAS["legfarm.WalkReplay"])
                walked.append(obj)
    assert {"body", "leg0/coxa", "leg5/tcp"} <= frames
    assert walked and all(0 <= w["legs_down"] <= 6 for w in walked)


def test_a_replayed_walks_label_rides_above_the_body(walk_record):
    """In the world frame, at the walk's start, the label left the 3D panel (whose camera follows the
    body) once the walker had gone half a metre; locked to the body it stays above it."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from mcap.reader import make_reader

    path, _, _ = walk_record
    labels = []
    with open(path, "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=["/replay/scene"]):
            for e in SceneUpdate.FromString(message.data).entities:
                labels += [(e.frame_id, e.frame_locked, t.text) for t in e.texts]
    replayed = [label for label in labels if label[2].startswith("evaluation ")]
    assert replayed and all(frame == "body" and locked for frame, locked, _ in replayed)
    assert all("m walked)" in text for _, _, text in replayed)


def test_the_recorded_best_walk_replays_exactly_and_reports_its_gait(walk_record, tmp_path):
    from app.replay import render_gif, replay
    from app.report import write_report

    path, _, _ = walk_record
    r, task, genome = replay(path)
    assert r.exact and isinstance(task, WalkTask)
    assert render_gif(task, genome, tmp_path / "walk.gif", fps=10, size=(96, 72)) > 1
    names = {p.name for p in write_report(path, tmp_path / "report")}
    assert {"walk.png", "gait.png", "forces.png", "convergence.png"} <= names


def test_a_worker_that_lies_about_a_walk_is_dropped_and_the_run_completes(tmp_path):
    from farmkit import RunningCoordinator, ScriptedWorker, WorkerProcess

    cfg = _walk_config(tmp_path, evaluations=30)
    n = cfg.task.sim.n_steps

    def lie(task):  # a leg's profile with channel records (refused as it arrives), or a fine-looking lie
        if task.eval_id % 2:
            return ErrorProfile(
                n, n, -9.0, complete_profile(0, n).cut, math.inf, math.inf, (3,), (0.1,), (0.2,)
            )
        return ErrorProfile(n, 1, -9.0, complete_profile(0, n).cut, math.inf, math.inf, (), (), ())

    from farmkit import wait_until

    run = RunningCoordinator(cfg).start()
    # two honest workers first: a claimed best needs a second opinion, and a disagreement a third
    # (a liar alone on the bus before anyone else is a known gap of verification: see the note)
    workers = [WorkerProcess(run.endpoint, tmp_path / f"w{i}.log") for i in range(2)]
    wait_until(lambda: len(run.coordinator.stats.workers_alive) >= 2, 60, "the honest workers")
    liar = ScriptedWorker(run.endpoint, run.coordinator.run_id, lie, name="liar").start()
    try:
        summary = run.finish()
    finally:
        liar.close()
        for w in workers:
            w.stop()
        run.close()
    assert liar.tasks > 0 and run.coordinator.stats.bad_messages >= 1
    assert summary.best_fitness > -9.0  # no lie became the best


def test_full_mode_gives_every_joint_its_own_curve_without_mirroring():
    task = WalkTask(sim=SimSettings(t_end=1.0), walk=WalkSpec(gait=GaitMode.FULL))
    g = gait((0, 0.3, 2.0), (9, 0.3, 2.0), (17, 0.6, -1.5), (18, 1.0, 0.0))
    table = walk_torques(g, task)
    assert np.allclose(table[:, 0], table[:, 9])  # the same curve on a right and a left hip: no mirror
    assert np.allclose(table[:, 17], -1.5) and (table[:, [1, 2, 3, 10]] == 0).all()
    assert gait_parameters(g, task)[0] == pytest.approx(task.walk.period_max)


@pytest.mark.parametrize("mode", list(GaitMode))
def test_the_existing_operators_keep_gait_genomes_valid_for_the_walk(mode):
    from coordinator.operators import (
        Ranges,
        homologous_crossover,
        macro_crossover,
        macro_mutation,
        micro_crossover,
        micro_mutation,
        split_gene,
    )

    task = WalkTask(walk=WalkSpec(gait=mode))
    r = Ranges.of(GenomeKind.GAIT, task.bounds)
    rng = np.random.default_rng(5)
    a, b = (random_genome(GenomeKind.GAIT, task.bounds, 12, rng) for _ in range(2))
    for i in range(400):
        a = micro_mutation(a, r, rng, 0.2, relative=bool(i % 2))
        b = macro_mutation(b, r, rng, split=bool(i % 3))
        if len(a) and i % 5 == 0:
            a = split_gene(a, r, rng)
        a, b = (micro_crossover, macro_crossover, homologous_crossover)[i % 3](a, b, r, rng)
        for g in (a, b):
            validate(g, task.bounds)
            params = g.joints >= task.pattern_joints
            assert (g.values[params, 1] == 0).all()  # a parameter gene never carries a torque
            assert ((g.values[:, 0] >= 0) & (g.values[:, 0] <= 1)).all()
    assert walk_torques(a, task).shape == (task.sim.n_steps, 18)


def test_every_manufacturing_seed_builds_a_robot_that_pybullet_loads():
    from farm.task import HexapodSpec
    from sim.hexapod import HexapodWorld

    for seed in range(40):  # a quarter of them failed while the URDF was one long line
        world = HexapodWorld(HexapodSpec(robot_seed=seed), SimSettings())
        assert world.n_joints == 18 and len(world.feet) == 6
        world.close()


def _walk_payload(n: int = 4, quat=None, contacts=None) -> bytes:
    t = np.arange(1, n + 1, dtype=np.float32)
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)) if quat is None else quat
    c = np.ones((n, 6)) if contacts is None else contacts
    return encode_trajectory(3, t, np.ones((n, 3)), np.ones((n, 18)), np.ones((n, 18)), q, c)


@pytest.mark.parametrize(
    ("payload", "walk", "message"),
    [
        (_walk_payload(), False, "it is a walk's trajectory; this run is a leg's"),
        (
            encode_trajectory(3, np.ones(2), np.ones((2, 3)), np.ones((2, 3)), np.ones((2, 3))),
            True,
            "this run is a walk",
        ),
        (_walk_payload(contacts=np.full((4, 6), 2.0)), True, "contacts are not 0 or 1"),
        (_walk_payload(quat=np.ones((4, 4))), True, "not unit quaternions"),
    ],
)
def test_the_recorder_takes_only_trajectories_that_fit_the_runs_task(payload, walk, message):
    from record.feed import TrajectoryMatcher, digest

    with pytest.raises(ValueError, match=message):
        check_trajectory(payload, 3, walk)
    written = []
    matcher = TrajectoryMatcher(lambda *a: written.append(a), walk=walk)
    matcher.expect(3, digest(payload), 1.0, -0.5)  # a new best's: it would be replayed in 3D
    matcher.arrive(payload)
    assert written == [] and matcher.stats.bad == 1
    check_trajectory(_walk_payload(), 3, True)  # a walk's own passes


def test_the_coordinator_drops_a_trajectory_that_does_not_fit_its_task():
    from farm.wire import trajectory_problem

    n = 3
    leg = WireTrajectory(*(np.ones((n, k), np.float32) for k in (1, 3, 3, 3)))
    leg = WireTrajectory(np.ones(n, np.float32), leg.tcp, leg.joint_angles, leg.torques)
    walk_cols = (np.ones((n, 18), np.float32), np.ones((n, 18), np.float32))
    unit = np.tile(np.float32([0, 0, 0, 1]), (n, 1))
    walk = WireTrajectory(leg.t, leg.tcp, *walk_cols, unit, np.ones((n, 6), np.float32))
    assert trajectory_problem(leg, EvalTask()) is None and trajectory_problem(walk, WalkTask()) is None
    assert trajectory_problem(leg, WalkTask()) == "3 joints, the task has 18"
    no_pose = WireTrajectory(leg.t, leg.tcp, *walk_cols)
    assert "without its body pose" in trajectory_problem(no_pose, WalkTask())
    big = WireTrajectory(leg.t, leg.tcp, *walk_cols, unit, np.full((n, 6), 3e38, np.float32))
    assert trajectory_problem(big, WalkTask()) == "its contacts are not 0 or 1"
