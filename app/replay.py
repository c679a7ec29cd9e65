"""``farm replay RUN.mcap``: re-simulate a recorded genome, check its fitness, and show it moving."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from farm.codec import genome_from_json
from farm.forces import force_table
from farm.genome import Genome
from farm.task import EvalResult, Task, WalkTask, task_of
from record.reader import full_run, iter_messages, message_json, metadata
from record.schemas import json_number


class ReplayError(ValueError):
    pass


@dataclass(frozen=True)
class Replayed:
    eval_id: int
    recorded: float
    reproduced: float
    complete: bool
    result: EvalResult

    @property
    def exact(self) -> bool:
        return self.recorded == json_number(self.reproduced)


def find_evaluation(path: str | Path, eval_id: int | None) -> dict[str, Any]:
    """The /evaluation record of ``eval_id``, or of the best complete evaluation when None. A result
    answered from the cache leads to the simulated evaluation it reused (its channel and bound)."""

    best: dict[str, Any] | None = None
    by_id: dict[int, dict[str, Any]] = {}
    for _, _, data in iter_messages(path, ["/evaluation"]):
        rec = message_json(data)
        by_id[rec["eval_id"]] = rec
        is_complete = full_run(rec) or not rec["terminated"]
        simulated = not rec.get("cached", False)
        if simulated and is_complete and (best is None or rec["fitness"] < best["fitness"]):
            best = rec
    if eval_id is None:
        if best is None:
            raise ReplayError(f"{path}: no complete evaluation is recorded")
        return best
    rec = by_id.get(eval_id)
    if rec is None:
        raise ReplayError(f"{path}: no evaluation {eval_id} is recorded")
    while rec.get("cached", False):
        source = by_id.get(rec["cached_from"])
        if source is None:
            raise ReplayError(
                f"{path}: evaluation {eval_id} reused {rec['cached_from']}, which is not recorded"
            )
        rec = source
    return rec


def load_task(path: str | Path) -> Task:
    import json

    text = metadata(path).get("config", {}).get("task")
    if not text:
        raise ReplayError(f"{path}: the file has no task description (metadata 'config')")
    return task_of(json.loads(text))


def replay(path: str | Path, eval_id: int | None = None) -> tuple[Replayed, Task, Genome]:
    from sim import evaluate

    rec = find_evaluation(path, eval_id)
    task = load_task(path)
    genome = genome_from_json(rec["genome"], task.bounds)
    run_task = task.with_channel_width(rec["channel_width"])
    bound = rec.get("bound", math.inf)  # format 1 and 2 files, and runs without a bound, have none
    result = evaluate(run_task, genome, record=True, check=not full_run(rec), bound=bound)
    return Replayed(rec["eval_id"], rec["fitness"], result.fitness, full_run(rec), result), run_task, genome


def render_gif(
    task: Task, genome: Genome, out: Path, fps: int = 20, size: tuple[int, int] = (320, 240)
) -> int:
    """Frames from PyBullet's own (CPU) renderer, written as an animated GIF; returns the frame count."""
    if isinstance(task, WalkTask):
        return render_walk_gif(task, genome, out, fps, size)
    from PIL import Image

    from sim._pybullet import pb
    from sim.leg import LegWorld

    world = LegWorld(task.leg, task.sim)  # its own client: the target marker stays out of evaluations
    cid = world.client
    sim = task.sim
    torques = force_table(genome, sim.dt, sim.n_steps, sim.t_end, task.leg.max_force).tolist()
    target = (np.asarray(world.rest_tcp) + np.asarray(task.trajectory.target_offset)).tolist()
    marker = pb.createMultiBody(
        baseVisualShapeIndex=pb.createVisualShape(
            pb.GEOM_SPHERE, radius=0.015, rgbaColor=[0.9, 0.2, 0.2, 1], physicsClientId=cid
        ),
        basePosition=target,
        physicsClientId=cid,
    )
    view = pb.computeViewMatrixFromYawPitchRoll(
        cameraTargetPosition=[0.1, 0.0, 0.7], distance=0.9, yaw=50, pitch=-15, roll=0, upAxisIndex=2
    )
    proj = pb.computeProjectionMatrixFOV(fov=50, aspect=size[0] / size[1], nearVal=0.05, farVal=5.0)
    every = max(1, round(1 / (fps * sim.dt)))
    frames = []
    try:
        for k, row in enumerate(torques):
            pb.setJointMotorControlArray(
                world.body, world.joints, pb.TORQUE_CONTROL, forces=row, physicsClientId=cid
            )
            pb.stepSimulation(physicsClientId=cid)
            if k % every == 0:
                w, h, rgba, _, _ = pb.getCameraImage(
                    size[0], size[1], view, proj, renderer=pb.ER_TINY_RENDERER, physicsClientId=cid
                )
                frames.append(Image.fromarray(np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[:, :, :3]))
    finally:
        pb.removeBody(marker, physicsClientId=cid)
        world.close()
    frames[0].save(out, save_all=True, append_images=frames[1:], duration=round(1000 / fps), loop=0)
    return len(frames)


def render_walk_gif(
    task: WalkTask, genome: Genome, out: Path, fps: int = 20, size: tuple[int, int] = (320, 240)
) -> int:
    """The walker (the first fuzzy robot, whose walk the record holds) seen from behind and above,
    the camera following its body; the run ends where the walk did (at t_end, or at a fall)."""
    from PIL import Image

    from farm.gait import walk_torques
    from sim._pybullet import pb
    from sim.hexapod import HexapodWorld

    world = HexapodWorld(task.hexapod, task.sim)
    cid = world.client
    sim, spec = task.sim, task.walk
    # colours as in the 3D replay (the default white vanishes against the checkered ground)
    pb.changeVisualShape(world.body, -1, rgbaColor=[0.3, 0.45, 0.8, 1], physicsClientId=cid)
    for link in range(pb.getNumJoints(world.body, physicsClientId=cid)):
        pb.changeVisualShape(world.body, link, rgbaColor=[0.35, 0.35, 0.4, 1], physicsClientId=cid)
    proj = pb.computeProjectionMatrixFOV(fov=50, aspect=size[0] / size[1], nearVal=0.05, farVal=20.0)
    every = max(1, round(1 / (fps * sim.dt)))
    frames = []
    try:
        for k, row in enumerate(walk_torques(genome, task).tolist()):
            pb.setJointMotorControlArray(
                world.body, world.joints, pb.TORQUE_CONTROL, forces=row, physicsClientId=cid
            )
            pb.stepSimulation(physicsClientId=cid)
            pos, quat = pb.getBasePositionAndOrientation(world.body, physicsClientId=cid)
            fallen = spec.fallen(pos[2], quat)
            if k % every == 0 or fallen:
                view = pb.computeViewMatrixFromYawPitchRoll(
                    cameraTargetPosition=[pos[0], pos[1], 0.2], distance=1.3, yaw=spec.direction - 50,
                    pitch=-30, roll=0, upAxisIndex=2,
                )  # fmt: skip
                w, h, rgba, _, _ = pb.getCameraImage(
                    size[0], size[1], view, proj, renderer=pb.ER_TINY_RENDERER, physicsClientId=cid
                )
                frames.append(Image.fromarray(np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[:, :, :3]))
            if fallen:
                break
    finally:
        world.close()
    frames[0].save(out, save_all=True, append_images=frames[1:], duration=round(1000 / fps), loop=0)
    return len(frames)


def show_gui(task: Task, genome: Genome) -> None:
    """Play the genome in PyBullet's window, in real time."""
    if isinstance(task, WalkTask):
        raise ReplayError("the GUI plays the leg; for a walk use --gif")
    from sim._pybullet import pb
    from sim.leg import LegWorld

    client = pb.connect(pb.GUI)
    try:
        world = LegWorld(task.leg, task.sim, client=client)
        sim = task.sim
        for row in force_table(genome, sim.dt, sim.n_steps, sim.t_end, task.leg.max_force).tolist():
            pb.setJointMotorControlArray(
                world.body, world.joints, pb.TORQUE_CONTROL, forces=row, physicsClientId=client
            )
            pb.stepSimulation(physicsClientId=client)
            time.sleep(sim.dt)
    finally:
        pb.disconnect(client)
