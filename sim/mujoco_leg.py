"""The 3-DOF leg in MuJoCo: the same URDF as PyBullet's (sim/urdf.py), stepped in C by
``mujoco.rollout`` in chunks, with the channel and the bound checked between chunks.

A chunk simulates past the step where a run leaves its channel or passes its bound; the outcome is cut
back to that step, so that a cut run reports exactly the steps and the error sum up to it, the prefix of
the complete run. Warm starts are off: a chunk then continues its predecessor's state bit for bit, and
where the chunks fall changes nothing (tests/test_mujoco.py).
"""

from __future__ import annotations

import ctypes
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import numpy.typing as npt
from mujoco import rollout

from farm.task import LegSpec, SimSettings
from farm.termination import Cut
from sim.urdf import leg_urdf

FloatArray = npt.NDArray[np.float64]
log = logging.getLogger("farm.sim")
# A run that can end early goes in chunks: most cut runs leave their channel within 0.2 s, and doubling
# chunks give a 720-step run that goes to the end in 4 calls (a run that cannot end early takes one)
FIRST_CHUNK = 48
MAX_CHUNK = 384
JOINT_NAMES = ("hip_yaw", "hip_pitch", "knee")  # sim/urdf.py's revolute joints of one leg, in order


def leg_model(spec: LegSpec, sim: SimSettings) -> mujoco.MjModel:
    """The leg of ``spec`` as PyBullet loads it: its URDF, on a fixed mount ``mount_height`` above the
    origin, a torque motor on each joint saturating at ``max_force``, and a sensor at the TCP. The
    leg alone touches nothing: contacts are off, as PyBullet's URDF default has no self-collision."""
    s = mujoco.MjSpec.from_string(leg_urdf(spec))
    s.compiler.discardvisual = True
    # the mount and the TCP link carry no joint: compiled into their parents (5 % faster a step, the
    # same dynamics), the TCP as a site where its link was
    s.body("mount").pos = [0.0, 0.0, spec.mount_height]
    s.body("tcp").add_site().name = "tcp"
    add_motors(s, spec, JOINT_NAMES)
    tcp = s.add_sensor()
    tcp.name = "tcp"
    tcp.type = mujoco.mjtSensor.mjSENS_FRAMEPOS
    tcp.objtype = mujoco.mjtObj.mjOBJ_SITE
    tcp.objname = "tcp"
    engine_options(s, sim, contacts=False)
    return s.compile()


def add_motors(s: mujoco.MjSpec, leg: LegSpec, joints: Sequence[str]) -> None:
    """A torque motor on each of ``joints`` (three a leg, in order), saturating at the leg's limits."""
    for i, name in enumerate(joints):
        motor = s.add_actuator()
        motor.name = name
        motor.target = name
        motor.trntype = mujoco.mjtTrn.mjTRN_JOINT
        motor.gainprm[0] = 1.0
        motor.ctrllimited = True
        limit = leg.max_force[i % 3]
        motor.ctrlrange = [-limit, limit]


def engine_options(s: mujoco.MjSpec, sim: SimSettings, contacts: bool) -> None:
    s.option.timestep = sim.dt
    s.option.gravity = [0.0, 0.0, sim.gravity]
    # no warm start: a chunk then continues its predecessor bit for bit, wherever the chunks fall
    s.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_WARMSTART
    # joint damping explicit, as PyBullet applies it: Euler is then exactly v += a dt, q += v dt, and
    # the reference's inverse dynamics (mj_inverse) lands on its targets (sim/reference.py)
    s.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    # one kinematic tree: no constraint islands to find (4 % of a step, bit for bit the same results)
    s.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_ISLAND
    if not contacts:
        s.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT


@dataclass
class MujocoOutcome:
    """Raw output of one simulated run, before scoring."""

    steps: int  # steps simulated (a cut run: up to and including the step that cut it)
    cut: Cut
    positions: FloatArray  # (steps, 3) TCP after each step
    angles: FloatArray  # (steps, 3) joint angles after each step


STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS  # what a rollout starts from: time, qpos, qvel, ...

# MuJoCo does not diverge as PyBullet does: at a NaN or huge control or state it raises a warning, and a
# rollout holds the state from that step on, so the run ends with a finite and meaningless fitness.
# A run that raised one of these warnings is not the run its torques describe: its positions are made
# NaN, and sim/evaluate.py refuses it as diverged (tests/test_mujoco.py). Each rollout call starts
# its counts at zero, so they are read after every chunk.
UNSTABLE = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADCTRL,
)


def went_unstable(data: mujoco.MjData) -> bool:
    return any(data.warning[w].number for w in UNSTABLE)


def _log_warning(text: str) -> None:
    log.debug("MuJoCo: %s", text)


# MuJoCo's own handler appends every warning to MUJOCO_LOG.TXT in the working directory: a worker would
# litter wherever it was started. The run's refusal says what happened; the text goes to the debug log.
mujoco.set_mju_user_warning(_log_warning)


def profiler_off() -> bool:
    """Clear ``mjcb_time``, which turns MuJoCo's built-in profiler off; False where it could not.

    MuJoCo's Python bindings (4.x) install a timer on import, and with it every step reads the clock
    some twenty times to fill ``mjData.timer``, which nothing here reads: 40 % of the demo's
    evaluation (``benchmarks/engines.py --profiler``). ``set_mjcb_time(None)`` restores that default,
    so the global is cleared in the library itself. The physics does not change, bit for bit
    (tests/test_mujoco.py)."""
    folder = Path(mujoco.__file__).parent
    libs = sorted(folder.glob("libmujoco.so*")) + sorted(folder.glob("libmujoco*.dylib"))
    if not libs:
        log.debug("MuJoCo's profiler stays on: no libmujoco beside %s", folder)
        return False
    try:
        ctypes.c_void_p.in_dll(ctypes.CDLL(str(libs[0])), "mjcb_time").value = None
    except (OSError, ValueError) as exc:
        log.debug("MuJoCo's profiler stays on: %s", exc)
        return False
    return True


PROFILER_OFF = profiler_off()  # once for the process: the global is MuJoCo's, shared by every model


def initial_state(model: mujoco.MjModel) -> tuple[mujoco.MjData, FloatArray]:
    """The model's data at its initial pose, forward-computed, and that state as a rollout's start."""
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    initial = np.empty(mujoco.mj_stateSize(model, STATE_SPEC))
    mujoco.mj_getState(model, data, initial, STATE_SPEC)
    return data, initial


class MujocoLegWorld:
    """One compiled model and its data; every run starts from the same initial state."""

    def __init__(self, spec: LegSpec, sim: SimSettings) -> None:
        self.spec = spec
        self.model = leg_model(spec, sim)
        self.data, self.initial = initial_state(self.model)
        self.rest_tcp = self.data.sensordata[:3].copy()
        self.ideal_cache: dict[tuple[object, int], tuple[FloatArray, FloatArray, list[list[float]]]] = {}
        self._roll = rollout.Rollout(nthread=0)
        self._qpos = slice(1, 1 + self.model.nq)  # FULLPHYSICS: time, then qpos

    def close(self) -> None:
        self._roll.close()

    def run(
        self,
        torques: FloatArray,
        ideal: FloatArray,
        check_every: int,
        width: float,
        bound: float = math.inf,
    ) -> MujocoOutcome:
        """Simulate the rows of ``torques`` as :meth:`sim.leg.LegWorld.run` does; the joint angles come
        from the state (no recovery from the pose, as PyBullet's loop needs)."""
        n = len(torques)
        # a step's sensors are computed before it integrates: the TCP after step k is the sensor of
        # step k + 1, so each chunk rolls one step more (with no torque after the last), which the
        # next chunk simulates again from the state after its predecessor's last step
        states = np.empty((1, n + 1, self.initial.size))
        sensors = np.empty((1, n + 1, self.model.nsensordata))
        control = np.zeros((1, n + 1, self.model.nu))
        control[0, :n] = torques
        ends_early = bound < math.inf or (check_every > 0 and width < math.inf)
        w2 = width * width
        state = self.initial[None]
        total = 0.0
        unstable = False
        done, chunk = 0, FIRST_CHUNK if ends_early else n
        while done < n:
            stop = min(n, done + chunk)
            # skip_checks: the shapes are right by construction, and the checks cost 30 us a call
            self._roll.rollout(
                [self.model],
                [self.data],
                state,
                control[:, done : stop + 1],
                nstep=stop - done + 1,
                state=states[:, done : stop + 1],
                sensordata=sensors[:, done : stop + 1],
                skip_checks=True,
            )
            unstable = unstable or went_unstable(self.data)  # each rollout call clears the counts
            if ends_early:
                d2 = np.sum((sensors[0, done + 1 : stop + 1, :3] - ideal[done:stop]) ** 2, axis=1)
                cut_at = _first_cut(d2, done, check_every, w2, total, bound)
                if cut_at is not None:
                    k, cut = cut_at
                    return self._outcome(
                        k + 1, cut, sensors[0, 1 : k + 2, :3], states[0, : k + 1, self._qpos], unstable
                    )
                total = float(np.cumsum(np.concatenate(([total], d2)))[-1])
            state = states[:, stop - 1]
            done = stop
            chunk = min(MAX_CHUNK, 2 * chunk)
        return self._outcome(n, Cut.COMPLETE, sensors[0, 1:, :3], states[0, :n, self._qpos], unstable)

    @staticmethod
    def _outcome(
        steps: int, cut: Cut, positions: FloatArray, angles: FloatArray, unstable: bool
    ) -> MujocoOutcome:
        if unstable:
            positions = np.full_like(positions, math.nan)
        return MujocoOutcome(steps, cut, positions, angles)


def computed_torque(
    world: MujocoLegWorld, targets: FloatArray, shrink: float, limit: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The reference controller's closed loop (sim/reference.py) in MuJoCo: each step, the torque that
    MuJoCo's own inverse dynamics (``mj_inverse``: inertia, bias, passive damping and the joint limits'
    constraint forces) gives for landing on ``targets[k + 1]`` plus ``shrink`` times the error.
    Returns the torques applied (n, 3) and the TCP after each step (n, 3)."""
    m, d = world.model, mujoco.MjData(world.model)
    mujoco.mj_setState(m, d, world.initial, STATE_SPEC)
    mujoco.mj_forward(m, d)
    n, dt = len(targets) - 1, m.opt.timestep
    torques, tcp = np.empty((n, m.nu)), np.empty((n, 3))
    for k in range(n):
        q, v = d.qpos.copy(), d.qvel.copy()
        land = targets[k + 1] + shrink * (q - targets[k])
        d.qacc[:] = (land - q - dt * v) / dt**2
        mujoco.mj_inverse(m, d)
        torques[k] = np.clip(d.qfrc_inverse, -limit, limit)
        d.ctrl[:] = torques[k]
        mujoco.mj_step(m, d)
        mujoco.mj_forward(m, d)  # the sensor after the step, as the rollout reports it
        tcp[k] = d.sensordata[:3]
    return torques, tcp


def _first_cut(
    d2: FloatArray, offset: int, check_every: int, w2: float, total: float, bound: float
) -> tuple[int, Cut] | None:
    """The first step of a chunk (``offset`` its first step's index) where the run ends, in the order
    of sim/leg.py's loop: the channel at a checked step, then the bound on the running sum."""
    first = None
    if check_every > 0 and w2 < math.inf:
        k0 = (-(offset + 1)) % check_every  # first index in the chunk with (offset + k + 1) % every == 0
        outside = np.flatnonzero(d2[k0::check_every] > w2)
        if outside.size:
            first = (k0 + int(outside[0]) * check_every, Cut.CHANNEL)
    if bound < math.inf:
        # the running sum in the loop's order: total, then each step's error added one by one
        running = np.cumsum(np.concatenate(([total], d2)))[1:]
        over = np.flatnonzero(running > bound)
        if over.size and (first is None or int(over[0]) < first[0]):
            first = (int(over[0]), Cut.BOUND)
    if first is None:
        return None
    return offset + first[0], first[1]
