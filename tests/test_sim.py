"""The leg and the hexapod through real PyBullet (DIRECT mode)."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
from strategies import LEG_KINDS

from farm.codec import encode_genome
from farm.genome import GenomeError, GenomeKind, instruction_genome, random_genome, spline_genome
from farm.task import ChannelSpec, EvalTask, HexapodSpec, SimSettings
from farm.termination import ExitPenalty
from farm.trajectory import ideal_path
from sim import evaluate, world_for
from sim._pybullet import pb
from sim.hexapod import HexapodWorld, fuzzy_legs, hexapod_urdf
from sim.leg import LegWorld

TASK = EvalTask()
OPEN = dataclasses.replace(TASK, channel=ChannelSpec(enabled=False))


def test_leg_hangs_still_without_torque_and_zero_genome_scores_the_ideal_path():
    world = world_for(TASK)
    assert np.allclose(world.rest_tcp, [TASK.leg.coxa_length, 0, TASK.leg.mount_height - 0.45], atol=1e-6)
    r = evaluate(OPEN, instruction_genome([]))
    assert not r.terminated and r.steps == TASK.sim.n_steps == 720
    # The leg hangs in its equilibrium, so the error is exactly that of standing still at the rest TCP.
    ideal = ideal_path(TASK.trajectory, world.rest_tcp, r.trajectory.t)
    assert np.allclose(r.trajectory.tcp, world.rest_tcp, atol=1e-5)
    assert r.fitness == pytest.approx(np.sum((ideal - world.rest_tcp) ** 2), rel=1e-4)


def test_velocity_motors_are_disabled_and_torque_moves_the_joint():
    world = LegWorld(TASK.leg, TASK.sim)
    try:
        for j in world.joints:
            info = pb.getJointInfo(world.body, j, physicsClientId=world.client)
            assert info[2] == pb.JOINT_REVOLUTE
            assert (info[8], info[9]) == (TASK.leg.joint_lower[j], TASK.leg.joint_upper[j])
        r = evaluate(OPEN, instruction_genome([(0, 0.0, 3.0, 0.5)]))
        yaw = r.trajectory.joint_angles[:, 0]
        assert yaw[-1] > 0.5  # a constant torque turns the hip against damping only
        assert yaw.max() <= TASK.leg.joint_upper[0] + 0.05  # stopped by the joint limit
    finally:
        world.close()


def test_gravity_pulls_a_lifted_leg_back():
    lift = instruction_genome([(1, 0.0, 0.5, 3.0)])
    r = evaluate(OPEN, lift)
    pitch = r.trajectory.joint_angles[:, 1]
    top = int(np.argmax(pitch))
    assert pitch[top] > 0.3 and pitch[-1] < pitch[top] - 0.2


def test_joint_angles_match_pybullet_joint_states():
    genome = random_genome(GenomeKind.INSTRUCTIONS, TASK.bounds, 30, np.random.default_rng(5))
    r = evaluate(OPEN, genome)
    world = world_for(OPEN)
    from farm.forces import force_table

    table = force_table(genome, TASK.sim.dt, TASK.sim.n_steps, TASK.sim.t_end, TASK.leg.max_force)
    pb.restoreState(world.state, physicsClientId=world.client)
    angles = []
    for row in table:
        pb.setJointMotorControlArray(
            world.body, world.joints, pb.TORQUE_CONTROL, forces=row.tolist(), physicsClientId=world.client
        )
        pb.stepSimulation(physicsClientId=world.client)
        angles.append(
            [s[0] for s in pb.getJointStates(world.body, world.joints, physicsClientId=world.client)]
        )
    assert np.abs(np.array(angles) - r.trajectory.joint_angles).max() < 1e-4
    assert np.array_equal(r.trajectory.torques, table)


def test_channel_terminates_early_with_hold_penalty():
    genome = instruction_genome([(1, 0.0, 3.0, 3.0)])  # flings the leg out: leaves any narrow channel
    complete = evaluate(OPEN, genome)
    r = evaluate(TASK, genome)
    n = TASK.sim.n_steps
    assert r.terminated and r.steps < n and r.terminated_at == pytest.approx(r.steps * TASK.sim.dt)
    assert len(r.trajectory) == r.steps
    last = np.sum(
        (r.trajectory.tcp[-1] - ideal_path(TASK.trajectory, world_for(TASK).rest_tcp, [r.terminated_at])[0])
        ** 2
    )
    assert last > TASK.channel.width**2
    assert r.fitness == pytest.approx(r.error_so_far + (n - r.steps) * last, rel=1e-6)
    # The prefix is the same simulation as the complete run.
    assert np.array_equal(r.trajectory.tcp, complete.trajectory.tcp[: r.steps])
    chan = dataclasses.replace(TASK, channel=ChannelSpec(penalty=ExitPenalty.CHANNEL))
    rc = evaluate(chan, genome)
    assert rc.fitness == pytest.approx(r.error_so_far + (n - r.steps) * TASK.channel.width**2)


def test_interval_checks_only_every_k_seconds():
    genome = instruction_genome([(1, 0.0, 3.0, 3.0)])
    every = evaluate(TASK, genome)
    paper = dataclasses.replace(TASK, channel=ChannelSpec(check_interval=1 / 15))
    r = evaluate(paper, genome)
    assert paper.channel_check_steps == 16
    assert r.terminated and r.steps % 16 == 0 and r.steps >= every.steps


def test_record_every_nth_step():
    task = dataclasses.replace(OPEN, sim=SimSettings(record_every=10))
    r = evaluate(task, instruction_genome([(2, 0.5, 1.0, 1.0)]))
    assert len(r.trajectory) == 72
    assert np.allclose(np.diff(r.trajectory.t), 10 * TASK.sim.dt)
    assert evaluate(task, instruction_genome([]), record=False).trajectory is None


def test_invalid_genome_is_rejected_before_simulating():
    with pytest.raises(GenomeError, match=r"instruction 0: force = 9.0 is outside \[-3, 3\]"):
        evaluate(TASK, instruction_genome([(0, 0.0, 1.0, 9.0)]))


@pytest.mark.parametrize("kind", LEG_KINDS)
def test_same_genome_same_fitness_bit_for_bit_in_one_process(kind):
    rng = np.random.default_rng(11)
    a, b = (random_genome(kind, TASK.bounds, 25, rng) for _ in range(2))
    first = evaluate(OPEN, a)
    evaluate(OPEN, b)  # another run in between must leave no trace
    again = evaluate(OPEN, a)
    assert first.fitness.hex() == again.fitness.hex()
    assert first.trajectory.tcp.tobytes() == again.trajectory.tcp.tobytes()


_CHILD = """
import sys, json
from farm.codec import decode_genome
from farm.task import EvalTask
from sim import evaluate
task = EvalTask.from_dict(json.loads(sys.argv[1]))
out = [evaluate(task, decode_genome(bytes.fromhex(h))).fitness.hex() for h in sys.argv[2:]]
print(json.dumps(out))
"""


def test_same_genome_same_fitness_bit_for_bit_in_another_process():
    rng = np.random.default_rng(12)
    genomes = [random_genome(k, TASK.bounds, 25, rng) for k in LEG_KINDS for _ in range(2)]
    here = [evaluate(OPEN, g).fitness.hex() for g in genomes]
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            _CHILD,
            json.dumps(OPEN.to_dict()),
            *(encode_genome(g).hex() for g in genomes),
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    assert json.loads(out.stdout.strip().splitlines()[-1]) == here


def test_spline_genome_drives_the_leg_smoothly():
    g = spline_genome([(1, 0.5, 2.0), (1, 1.0, 2.5), (2, 0.8, 1.5), (0, 1.2, -0.8)])
    r = evaluate(OPEN, g)
    assert r.trajectory.torques[0].tolist() == [0.0, 0.0, 0.0]
    assert np.all(np.abs(np.diff(r.trajectory.torques, axis=0)) < 0.05)  # no jumps between steps
    assert r.trajectory.joint_angles[:, 1].max() > 0.2


def test_hexapod_fuzzy_copies_are_seeded_and_within_tolerance():
    spec = HexapodSpec()
    legs = fuzzy_legs(spec)
    assert len(legs) == 6 and len(set(legs)) == 6
    assert fuzzy_legs(spec) == legs and hexapod_urdf(spec) == hexapod_urdf(HexapodSpec())
    assert fuzzy_legs(dataclasses.replace(spec, robot_seed=1)) != legs
    for g in legs:
        for name in ("coxa_length", "femur_length", "tibia_length", "coxa_mass", "femur_mass", "tibia_mass"):
            assert abs(getattr(g, name) / getattr(spec.leg, name) - 1) <= spec.tolerance


def test_hexapod_stands_on_the_ground_and_simulates():
    world = HexapodWorld(HexapodSpec(), SimSettings())
    try:
        assert world.n_joints == 18 and len(world.feet) == 6
        for _ in range(480):  # 2 s with a joint-space PD torque controller holding the zero pose
            world.step(np.clip(-20 * world.joint_angles() - 0.5 * world.joint_velocities(), -3, 3))
        height = world.body_position()[2]
        assert 0.35 < height < 0.5
        assert np.all(world.foot_positions()[:, 2] < 0.06)  # feet on the ground
        world.reset()
        for _ in range(480):  # without torque it sags onto its body
            world.step(np.zeros(18))
        assert np.isfinite(world.body_position()).all() and world.body_position()[2] < height - 0.1
    finally:
        world.close()


def test_a_diverged_run_is_refused_and_leaves_no_trace_on_later_runs(monkeypatch):
    import importlib

    module = importlib.import_module("sim.evaluate")  # sim.evaluate is also the function's name
    rng = np.random.default_rng(21)
    genomes = [random_genome(GenomeKind.INSTRUCTIONS, TASK.bounds, 25, rng) for _ in range(8)]
    before = [evaluate(TASK, g, record=False).fitness for g in genomes]
    real = module.force_table
    monkeypatch.setattr(module, "force_table", lambda *a: real(*a) * np.nan)  # PyBullet diverges for real
    diverged = evaluate(TASK, genomes[0])
    assert diverged.refused is not None and "diverged" in diverged.refused and diverged.profile is None
    monkeypatch.setattr(module, "force_table", real)
    # the solver kept non-finite state that restoreState does not reset: the world is rebuilt
    assert [evaluate(TASK, g, record=False).fitness for g in genomes] == before
