"""The floor: the reference controller through real PyBullet, and its command."""

import dataclasses
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from app.cli import app
from farm.genome import instruction_genome
from farm.geometry import rest_tcp
from farm.task import ChannelSpec, EvalTask, TrajectorySpec
from farm.trajectory import ideal_path
from sim import evaluate, world_for
from sim.reference import ReferenceError, leg_ik, reference

TASK = EvalTask()
OPEN = dataclasses.replace(TASK, channel=ChannelSpec(enabled=False))


def forward_kinematics(leg, q):
    yaw, pitch, knee = q.T
    l1, l2 = leg.femur_length, leg.tibia_length
    rho = leg.coxa_length + l1 * np.sin(pitch) + l2 * np.sin(pitch - knee)
    z = leg.mount_height - l1 * np.cos(pitch) - l2 * np.cos(pitch - knee)
    return np.column_stack([rho * np.cos(yaw), rho * np.sin(yaw), z])


def test_closed_form_ik_inverts_the_legs_geometry_and_pybullet_agrees():
    leg = TASK.leg
    rng = np.random.default_rng(0)
    q = rng.uniform([-1.0, -0.5, 0.05], [1.0, 2.0, 2.5], size=(400, 3))
    q = q[forward_kinematics(leg, q)[:, 0] / np.cos(q[:, 0]) > 0]  # the foot outward of the yaw axis
    assert len(q) > 200 and np.allclose(leg_ik(leg, forward_kinematics(leg, q)), q, atol=1e-9)
    assert np.allclose(forward_kinematics(leg, np.zeros((1, 3)))[0], rest_tcp(leg))
    assert np.allclose(world_for(TASK).rest_tcp, rest_tcp(leg), atol=1e-6)
    with pytest.raises(ReferenceError, match="leaves the leg's reach"):
        leg_ik(leg, np.array([[0.05, 0.0, 0.0]]))


def test_the_reference_meets_the_path_to_a_fraction_of_a_millimetre():
    ref = reference(TASK)
    assert ref.fitness <= 1e-3  # the target; it is in fact near rounding
    assert ref.rms_mm == pytest.approx(np.sqrt(ref.fitness / 720) * 1e3)
    assert ref.max_deviation_mm < 0.01 and ref.inside(0.01)
    assert np.abs(ref.torques).max() <= 3.0 and ref.peak_torque_after_first_step < 1.0
    assert not ref.outside_joint_limits
    # the replay of the applied torques as instructions is the closed-loop run, bit for bit
    assert np.array_equal(ref.result.trajectory.tcp, ref.closed_loop_tcp)
    assert np.array_equal(ref.result.trajectory.torques, ref.torques)
    idle = evaluate(OPEN, instruction_genome([])).fitness
    assert 15 < idle < 18 and ref.fitness < idle * 1e-6


def test_the_reference_follows_other_paths_and_refuses_unreachable_ones():
    task = dataclasses.replace(TASK, trajectory=TrajectorySpec(target_offset=(0.05, -0.1, 0.15), delay=0.5))
    ref = reference(task)
    assert ref.fitness <= 1e-3 and ref.max_deviation_mm < 0.1 and not ref.outside_joint_limits
    ideal = ideal_path(task.trajectory, world_for(task).rest_tcp, ref.result.trajectory.t)
    assert np.abs(ref.result.trajectory.tcp - ideal).max() < 1e-4
    sideways = dataclasses.replace(TASK, trajectory=TrajectorySpec(target_offset=(-0.05, -0.1, 0.2)))
    assert reference(sideways).outside_joint_limits  # hip yaw would need -90 degrees, the limit is -57
    far = dataclasses.replace(TASK, trajectory=TrajectorySpec(target_offset=(0.5, 0.0, 0.0)))
    with pytest.raises(ReferenceError):
        reference(far)


def test_farm_evaluate_reference_prints_fitness_rms_and_channel(tmp_path):
    out = CliRunner().invoke(app, ["evaluate", "--reference", "--json"])
    assert out.exit_code == 0, out.output
    info = json.loads(out.output.strip().splitlines()[-1])
    assert info["fitness"] <= 1e-3 and info["inside_channel"] is True
    assert info["rms_mm"] == pytest.approx(np.sqrt(info["fitness"] / 720) * 1e3)
    text = CliRunner().invoke(app, ["evaluate", "--reference"])
    assert text.exit_code == 0 and "RMS deviation" in text.output
    assert "inside the 50 mm channel" in text.output
    # the floor on each engine: PyBullet's is the configured one's; MuJoCo's lands exactly (float64)
    assert info["engine"] == "pybullet" and set(info["floors"]) == {"pybullet", "mujoco"}
    assert info["floors"]["pybullet"]["fitness"] == info["fitness"]
    assert info["floors"]["mujoco"]["rms_mm"] < 1e-3
    assert "floor on mujoco" in text.output
    far = tmp_path / "far.toml"
    far.write_text("[trajectory]\ntarget_offset = [0.5, 0.0, 0.0]\n")
    bad = CliRunner().invoke(app, ["evaluate", "--config", str(far), "--reference"])
    assert bad.exit_code == 2 and "leaves the leg's reach" in bad.output and "Traceback" not in bad.output
