"""MuJoCo as the second engine (sim/mujoco_leg.py): the same leg, evaluation in C chunks, the floor from
MuJoCo's inverse dynamics, tasks of two engines that never mix, and a worker without the engine."""

from __future__ import annotations

import dataclasses
import json
import math
import threading

import numpy as np
import pytest
import zenoh
from farmkit import TEST_RUN_KEY, RunningCoordinator, WorkerProcess, small_config, wait_until

from coordinator.optimizer import make_optimizer
from farm.auth import new_identity
from farm.bus import Keys, session_config
from farm.config import ConfigError, config_from_dict, load_config, task_from_dict
from farm.genome import instruction_genome
from farm.task import EvalTask, PhysicsEngine, SimSettings, WalkSpec, WalkTask
from sim import evaluate
from sim.evaluate import discard_world
from sim.reference import reference
from worker.worker import Worker

mujoco = pytest.importorskip("mujoco")
from sim.mujoco_leg import leg_model  # noqa: E402


def demo_task() -> EvalTask:
    """The demo's leg task on PyBullet (the demo itself runs MuJoCo)."""
    task = load_config("configs/demo.toml").task
    assert isinstance(task, EvalTask)
    return task.with_engine(PhysicsEngine.PYBULLET)


def spline_genomes(n: int):
    return [r.genome for r in make_optimizer(load_config("configs/demo.toml")).ask(n)]


def test_the_model_is_the_urdf_of_the_spec():
    """Masses, inertias, joint limits, damping, torque limits, step and gravity: the spec's, as
    PyBullet loads them from the same URDF."""
    task = demo_task()
    leg, sim = task.leg, task.sim
    m = leg_model(leg, sim)
    names = [m.body(i).name for i in range(m.nbody)]
    assert names == ["world", "coxa", "femur", "tibia"]  # the mount and the TCP link, joint-less, fused
    masses = {n: m.body(n).mass[0] for n in names[1:]}
    tibia_and_tcp = leg.tibia_mass + 0.001  # sim/urdf.py's TCP link weighs a gram
    assert masses == pytest.approx({"coxa": leg.coxa_mass, "femur": leg.femur_mass, "tibia": tibia_and_tcp})
    femur_ixx = leg.femur_mass * (3 * leg.radius**2 + leg.femur_length**2) / 12
    assert sorted(m.body("femur").inertia) == pytest.approx(
        sorted([femur_ixx, femur_ixx, leg.femur_mass * leg.radius**2 / 2])
    )
    assert m.jnt_range.tolist() == [list(r) for r in zip(leg.joint_lower, leg.joint_upper, strict=True)]
    assert m.dof_damping.tolist() == [leg.joint_damping] * 3
    assert m.actuator_ctrlrange.tolist() == [[-f, f] for f in leg.max_force]
    assert m.opt.timestep == sim.dt and m.opt.gravity.tolist() == [0.0, 0.0, sim.gravity]
    assert m.body("coxa").pos.tolist() == [0.0, 0.0, leg.mount_height]
    assert m.site("tcp").pos.tolist() == [0.0, 0.0, -leg.tibia_length]  # at the tibia's end


def test_same_seed_same_result_bit_for_bit():
    """The same genome twice, and again in a world built anew: identical fitness and trajectory."""
    task = demo_task().with_engine(PhysicsEngine.MUJOCO)
    g = spline_genomes(1)[0]
    a = evaluate(task, g)
    b = evaluate(task, g)
    discard_world(task)
    c = evaluate(task, g)
    for r in (b, c):
        assert r.fitness == a.fitness
        assert r.trajectory is not None and a.trajectory is not None
        assert np.array_equal(r.trajectory.tcp, a.trajectory.tcp)
        assert np.array_equal(r.trajectory.joint_angles, a.trajectory.joint_angles)


def test_the_profiler_is_off_and_changes_no_bit():
    """MuJoCo's bindings time every step by default (40 % of an evaluation); sim/mujoco_leg.py turns
    that off. A step then leaves the step timer at zero, and a run with the default timer put back
    gives the same fitness and path, bit for bit."""
    from sim.mujoco_leg import PROFILER_OFF, profiler_off

    assert PROFILER_OFF
    task = demo_task().with_engine(PhysicsEngine.MUJOCO)
    model = leg_model(task.leg, task.sim)
    data = mujoco.MjData(model)
    mujoco.mj_step(model, data, 10)
    step = data.timer[mujoco.mjtTimer.mjTIMER_STEP]
    assert (step.number, step.duration) == (10, 0.0)  # counted, never timed
    genomes = spline_genomes(3)
    off = [evaluate(task, g) for g in genomes]
    try:
        mujoco.set_mjcb_time(None)  # the bindings' default timer, back
        mujoco.mj_step(model, data)
        assert data.timer[mujoco.mjtTimer.mjTIMER_STEP].duration > 0.0  # the test can tell on from off
        on = [evaluate(task, g) for g in genomes]
    finally:
        assert profiler_off()
    for a, b in zip(off, on, strict=True):
        assert a.fitness == b.fitness
        assert a.trajectory is not None and b.trajectory is not None
        assert np.array_equal(a.trajectory.tcp, b.trajectory.tcp)


def test_a_cut_run_reports_the_prefix_of_the_complete_run():
    """Cut by the bound or by the channel between chunks: the steps up to the cut and exactly the error
    sum of those steps, the complete run's prefix; a bound never reached changes nothing."""
    task = demo_task().with_engine(PhysicsEngine.MUJOCO)
    checked = dataclasses.replace(task, channel=dataclasses.replace(task.channel, enabled=True, width=0.02))
    for g in spline_genomes(6):
        full = evaluate(task, g, check=False)
        assert full.trajectory is not None and full.steps == task.sim.n_steps
        errors = np.sum((full.trajectory.tcp - ideal_of(task)) ** 2, axis=1)
        running = np.cumsum(errors)
        assert running[-1] == full.error_so_far
        assert evaluate(task, g, check=False, bound=1e9).fitness == full.fitness
        for bound in (0.3 * full.error_so_far, 0.8 * full.error_so_far):
            cut = evaluate(task, g, check=False, bound=bound)
            k = int(np.argmax(running > bound))  # the first step past the bound
            assert cut.terminated and cut.steps == k + 1
            assert cut.error_so_far == running[k]
        chan = evaluate(checked, g, check=True)
        d2 = errors[checked.channel_check_steps - 1 :: checked.channel_check_steps]
        outside = np.flatnonzero(d2 > 0.02**2)
        if outside.size:
            k = (int(outside[0]) + 1) * checked.channel_check_steps - 1
            assert chan.terminated and chan.steps == k + 1 and chan.error_so_far == running[k]
        else:
            assert not chan.terminated


def ideal_of(task: EvalTask) -> np.ndarray:
    from sim.evaluate import ideal_for, mujoco_world_for

    return ideal_for(mujoco_world_for(task), task)[1]


def test_both_engines_move_the_leg_alike_and_each_has_its_floor():
    """The same torques give close paths (the engines' contact-free dynamics agree within millimetres
    on these genomes), and each engine's reference controller (its own inverse dynamics) stays on x_s."""
    task = demo_task()
    for g in spline_genomes(4):
        pb, mj = evaluate(task, g), evaluate(task.with_engine(PhysicsEngine.MUJOCO), g)
        assert pb.trajectory is not None and mj.trajectory is not None
        gap = np.linalg.norm(pb.trajectory.tcp - mj.trajectory.tcp, axis=1)
        assert gap.max() < 0.05, gap.max()  # metres: the channel's width
        assert mj.fitness == pytest.approx(pb.fitness, rel=0.1)
    for engine in PhysicsEngine:
        floor = reference(task.with_engine(engine))
        assert floor.rms_mm < 0.01 and floor.inside(task.channel.width), (engine, floor.rms_mm)


def test_the_engine_names_the_task():
    """The engine is part of the task's dictionary and hash (the cache, verification and the queue
    never compare two engines); PyBullet's tasks keep the hash they had before there were engines."""
    task = demo_task()
    mj = task.with_engine(PhysicsEngine.MUJOCO)
    assert "engine" not in task.to_dict()["sim"]
    assert mj.to_dict()["sim"]["engine"] == "mujoco"
    assert mj.content_hash() != task.content_hash()
    for t in (mj, task):  # as it travels: JSON's lists, not tuples
        assert task_from_dict(json.loads(json.dumps(t.to_dict())), "test") == t


def test_an_unknown_engine_is_a_clear_config_error():
    with pytest.raises(ConfigError, match=r"\[sim\] engine: 'bullet' is not one of 'pybullet', 'mujoco'"):
        config_from_dict({"sim": {"engine": "bullet"}}, "x.toml")
    with pytest.raises(ConfigError, match=r"\[sim\] engine"):
        task_from_dict({**json.loads(json.dumps(demo_task().to_dict())), "sim": {"engine": 3}}, "the bus")
    cfg = config_from_dict({"sim": {"engine": "mujoco"}}, "x.toml")
    assert cfg.task.sim.engine is PhysicsEngine.MUJOCO


def test_a_farm_run_on_mujoco_with_a_worker_that_lacks_it(tmp_path):
    """The real farm on MuJoCo: a worker process that has it evaluates; an in-process worker whose
    MuJoCo is missing refuses its tasks with the reason, is no liar, and leaves the run, which goes
    on and completes with the first."""
    cfg = small_config(250)
    cfg = dataclasses.replace(cfg, task=cfg.task.with_engine(PhysicsEngine.MUJOCO))
    run = RunningCoordinator(cfg).start()
    session = zenoh.open(session_config("client", [], [run.endpoint]))
    stop = threading.Event()
    lacking = Worker(
        session,
        Keys(),
        new_identity("lacking"),
        TEST_RUN_KEY,
        run.coordinator.run_id,
        engine_problem=lambda engine: "no MuJoCo here" if engine is PhysicsEngine.MUJOCO else None,
    )
    thread = threading.Thread(target=lacking.serve, args=(stop,), daemon=True)
    thread.start()
    try:
        wait_until(lambda: lacking.stats.refused > 0, what="the worker without MuJoCo refused its tasks")
        assert lacking.stats.evaluations == 0
        worker = WorkerProcess(run.endpoint, tmp_path / "worker.log", "--run", run.coordinator.run_id)
        try:
            summary = run.finish(timeout=120)
        finally:
            worker.stop()
        st = summary.engine.stats
        assert st.tournaments == cfg.engine.max_tournaments and st.lost == 0
        assert summary.stats.rejected == lacking.stats.refused  # each refusal seen, none a conviction
        assert summary.stats.convictions == 0
        assert 0 < summary.best_fitness < math.inf
        # the run's best is a MuJoCo number: this process, on MuJoCo, gets it again; PyBullet does not
        best = st.best_genome
        assert best is not None and st.best_fitness == summary.best_fitness
        assert evaluate(cfg.task, best, check=False).fitness == summary.best_fitness
        assert (
            evaluate(cfg.task.with_engine(PhysicsEngine.PYBULLET), best, check=False).fitness
            != summary.best_fitness
        )
    finally:
        stop.set()
        thread.join(10)
        session.close()
        run.close()


def test_instruction_genomes_run_on_mujoco_as_on_pybullet():
    """The paper's force instructions drive MuJoCo's motors too, saturating at the joint's limit."""
    task = demo_task().with_engine(PhysicsEngine.MUJOCO)
    g = instruction_genome([(0, 0.0, 0.5, 2.5), (0, 0.0, 0.5, 2.5), (2, 0.2, 0.3, -1.0)])  # 5 on joint 0
    r = evaluate(task, g, check=False)
    assert r.trajectory is not None
    assert np.abs(r.trajectory.torques[:, 0]).max() == task.leg.max_force[0]
    assert r.trajectory.joint_angles[-1, 0] > 0.5  # the yaw torque turned the leg


def test_where_the_chunks_fall_changes_nothing(monkeypatch):
    """Chunks of 7 steps, or of the default sizes: the same numbers, cut or complete."""
    import sim.mujoco_leg as mujoco_leg

    task = demo_task().with_engine(PhysicsEngine.MUJOCO)
    g = spline_genomes(1)[0]
    full = evaluate(task, g, check=False)
    cut = evaluate(task, g, check=False, bound=0.5 * full.error_so_far)
    monkeypatch.setattr(mujoco_leg, "FIRST_CHUNK", 7)
    monkeypatch.setattr(mujoco_leg, "MAX_CHUNK", 7)
    assert evaluate(task, g, check=False, bound=1e9).fitness == full.fitness
    small = evaluate(task, g, check=False, bound=0.5 * full.error_so_far)
    assert (small.steps, small.error_so_far) == (cut.steps, cut.error_so_far)


SHORT_WALK = WalkTask(
    sim=SimSettings(t_end=2.0, record_every=8, engine=PhysicsEngine.MUJOCO), walk=WalkSpec(robots=2)
)


def test_the_walker_is_the_urdf_on_a_ground_plane():
    """A free base, 18 motors with the leg's limits, contacts between robot and ground only, and
    PyBullet's combined friction."""
    from sim.mujoco_walk import FRICTION, hexapod_model

    spec = SHORT_WALK.hexapod
    m = hexapod_model(spec, SHORT_WALK.sim)
    assert m.nu == 18 and m.nq == 7 + 18 and m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    assert m.actuator_ctrlrange[:, 1].tolist() == list(spec.leg.max_force) * 6
    robot = m.body_subtreemass[m.body("body").id]
    assert robot == pytest.approx(
        spec.body_mass + 6 * (spec.leg.coxa_mass + spec.leg.femur_mass + spec.leg.tibia_mass + 0.001),
        rel=0.05,
    )
    ground = m.geom("ground").id
    for g in range(m.ngeom):
        if g != ground:  # a robot geom meets the ground and no other robot geom
            assert (
                m.geom_contype[g] & m.geom_conaffinity[ground]
                and not m.geom_contype[g] & m.geom_conaffinity[g]
            )
    assert m.geom_friction[:, 0].tolist() == [FRICTION] * m.ngeom


def test_a_walk_on_mujoco_is_deterministic_and_ends_at_its_fall(monkeypatch):
    """Bit for bit again; a fall ends the walk at its step wherever the chunks fall; the trajectory
    holds the body's pose, the joints and each leg's ground contact."""
    import sim.mujoco_walk as mujoco_walk

    cfg = load_config("configs/hexapod.toml")
    genomes = [r.genome for r in make_optimizer(cfg).ask(8)]
    results = [evaluate(SHORT_WALK, g) for g in genomes]
    assert any(r.terminated for r in results) and any(not r.terminated for r in results)
    monkeypatch.setattr(mujoco_walk, "FIRST_CHUNK", 13)
    monkeypatch.setattr(mujoco_walk, "MAX_CHUNK", 13)
    for g, r in zip(genomes, results, strict=True):
        again = evaluate(SHORT_WALK, g)
        assert (again.fitness, again.steps, again.terminated_at) == (r.fitness, r.steps, r.terminated_at)
        tr = again.trajectory
        assert tr is not None and tr.contacts is not None and tr.body_orientation is not None
        assert np.array_equal(tr.tcp, r.trajectory.tcp)
        assert np.allclose(np.linalg.norm(tr.body_orientation, axis=1), 1.0)
        assert set(np.unique(tr.contacts)) <= {0.0, 1.0} and tr.contacts[:10].any()  # it lands


def test_the_walk_on_both_engines_is_alike():
    """The same gait walks alike on both engines: the same robot stays up or falls on both for most
    genomes, the distances of the walks that stay up agree within 10 cm, and the legs down agree."""
    cfg = load_config("configs/hexapod.toml")
    genomes = [r.genome for r in make_optimizer(cfg).ask(8)]
    pb_task = SHORT_WALK.with_engine(PhysicsEngine.PYBULLET)
    same, agree = 0, []
    for g in genomes:
        a, b = evaluate(pb_task, g), evaluate(SHORT_WALK, g)
        same += a.terminated == b.terminated
        if not a.terminated and not b.terminated:
            assert abs(a.fitness - b.fitness) < 0.1
        assert a.trajectory is not None and b.trajectory is not None
        k = min(len(a.trajectory.t), len(b.trajectory.t))
        agree.append(np.mean(a.trajectory.contacts[:k] == b.trajectory.contacts[:k]))
    assert same >= 6
    assert np.mean(agree) > 0.8  # which legs are down: the same flag in most samples


def test_a_walk_on_mujoco_through_the_farm_is_recorded_and_replays_exactly(tmp_path):
    """The walker evolved through the real farm on MuJoCo: the record names the engine in its task,
    holds every evaluation once, and its best replays exactly (on MuJoCo, from the record alone)."""
    from farmkit import record_farm_run

    from app.replay import replay
    from record.reader import load_run

    path = tmp_path / "walk.toml"
    path.write_text(
        '[run]\nname = "walk-mujoco"\nseed = 4\n[task]\nkind = "hexapod-walk"\n[walk]\nrobots = 2\n'
        '[sim]\nt_end = 1.5\nrecord_every = 8\nengine = "mujoco"\n'
        '[engine]\npopulation = 12\ninit_length_min = 4\ninit_length_max = 10\ninit_gait = "tripod"\n'
        "max_evaluations = 60\n"
    )
    cfg = load_config(path)
    record = tmp_path / "walk.mcap"
    summary = record_farm_run(cfg, record)
    run = load_run(record, trajectories=True)
    ids = list(run.evaluations["eval_id"])
    assert len(ids) == len(set(ids)) >= 60
    assert summary.best_fitness == min(b["fitness"] for b in run.bests)
    r, task, _ = replay(record)
    assert isinstance(task, WalkTask) and task.sim.engine is PhysicsEngine.MUJOCO and r.exact


@pytest.mark.parametrize("walk", [False, True], ids=["leg", "walker"])
def test_a_run_mujoco_warned_of_is_refused_as_diverged(walk, monkeypatch, tmp_path):
    """At a NaN control MuJoCo only warns, and its rollout holds the state from there on: the run ends
    with a finite fitness. Such a run is refused as PyBullet's diverged runs are, wherever the chunks
    fall; the next run is scored as ever, and no MUJOCO_LOG.TXT appears where the process runs."""
    import importlib

    sim_evaluate = importlib.import_module("sim.evaluate")  # the module: sim.evaluate is also the function
    sim_walk = importlib.import_module("sim.walk")

    if walk:
        task, module, name = SHORT_WALK, sim_walk, "walk_torques"
        genome = make_optimizer(load_config("configs/hexapod.toml")).ask(1)[0].genome
    else:
        task, module, name = demo_task().with_engine(PhysicsEngine.MUJOCO), sim_evaluate, "force_table"
        genome = spline_genomes(1)[0]
    good = evaluate(task, genome)
    monkeypatch.chdir(tmp_path)
    real = getattr(module, name)
    with monkeypatch.context() as m:
        m.setattr(
            module, name, lambda *a: np.where(np.arange(real(*a).shape[0])[:, None] == 5, np.nan, real(*a))
        )
        bad = evaluate(task, genome)
    assert bad.refused is not None and "diverged" in bad.refused and bad.profile is None
    again = evaluate(task, genome)
    assert again.refused is None and again.fitness == good.fitness
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
