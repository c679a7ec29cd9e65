"""What an evaluation needs and what it returns: frozen values that both sides of the farm share.

``evaluate(task, genome) -> EvalResult`` (in :mod:`sim`) is a pure function of these values: the task
holds the robot, the ideal trajectory, the fitness channel and the simulation settings, so a stateless
worker needs nothing else.

A task has a kind (docs/tasks.md): :class:`EvalTask` is the paper's leg following an ideal trajectory
("leg-trajectory"), :class:`WalkTask` the hexapod walking ("hexapod-walk"). Both travel as
``to_dict()`` and are named by :meth:`content_hash`; the leg task's dictionary has no ``kind`` key, so
its hash, and every record that names it, is what it was before there were kinds.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field, replace
from enum import StrEnum
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt

from farm.genome import DEFAULT_MAX_GENES, GeneBounds, GenomeKind
from farm.termination import ErrorProfile, ExitPenalty

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class LegSpec:
    """The 3-DOF leg of paper Fig. 1 (left): hip yaw, hip pitch, knee; capsules on a fixed mount.

    At zero joint angles the leg hangs: the coxa points out along +x, femur and tibia straight down, the
    resting pose under gravity. Positive hip pitch lifts the femur outwards, positive knee folds the
    tibia back under the body.
    """

    coxa_length: float = 0.05
    femur_length: float = 0.20
    tibia_length: float = 0.25
    coxa_mass: float = 0.10
    femur_mass: float = 0.30
    tibia_mass: float = 0.20
    radius: float = 0.02
    joint_lower: tuple[float, float, float] = (-1.0, -0.5, 0.0)
    joint_upper: tuple[float, float, float] = (1.0, 2.0, 2.5)
    max_force: tuple[float, float, float] = (3.0, 3.0, 3.0)
    joint_damping: float = 0.05
    mount_height: float = 1.0

    n_joints = 3
    joint_names = ("hip_yaw", "hip_pitch", "knee")


@dataclass(frozen=True)
class TrajectorySpec:
    """Ideal TCP path x_s(t): a straight line from the rest TCP to ``rest + target_offset`` (metres),
    with constant acceleration, constant speed and constant deceleration phases (seconds) after
    ``delay``, then rest at the target until t_end (paper section 3.1.3)."""

    target_offset: tuple[float, float, float] = (0.10, 0.08, 0.12)
    delay: float = 0.0
    accel: float = 0.3
    cruise: float = 0.6
    decel: float = 0.3


@dataclass(frozen=True)
class ChannelSpec:
    """The fitness channel of section 4.1: the largest allowed TCP distance from x_s(t).

    ``check_interval`` 0 checks at every step (the paper's "permanent quality control"); otherwise every
    that many seconds (the paper's 1/15 s).
    """

    enabled: bool = True
    width: float = 0.05
    check_interval: float = 0.0
    penalty: ExitPenalty = ExitPenalty.HOLD


class PhysicsEngine(StrEnum):
    """Who simulates: PyBullet (the paper's, the default) or MuJoCo (sim/mujoco_leg.py, docs/tasks.md)."""

    PYBULLET = "pybullet"
    MUJOCO = "mujoco"


@dataclass(frozen=True)
class SimSettings:
    dt: float = 1.0 / 240.0
    t_end: float = 3.0
    record_every: int = 1
    gravity: float = -9.81
    engine: PhysicsEngine = PhysicsEngine.PYBULLET

    @property
    def n_steps(self) -> int:
        return round(self.t_end / self.dt)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SimSettings:
        return cls(**{**d, "engine": PhysicsEngine(d.get("engine", PhysicsEngine.PYBULLET.value))})


def _without_default_engine(d: dict[str, Any]) -> dict[str, Any]:
    """A task's dictionary names its engine only where it is not PyBullet: the tasks from before there
    were engines keep their hashes, and every record that names them stays valid."""
    if d["sim"]["engine"] == PhysicsEngine.PYBULLET:
        d["sim"] = {k: v for k, v in d["sim"].items() if k != "engine"}
    else:
        d["sim"]["engine"] = d["sim"]["engine"].value
    return d


class TaskKind(StrEnum):
    LEG_TRAJECTORY = "leg-trajectory"
    HEXAPOD_WALK = "hexapod-walk"


@dataclass(frozen=True)
class EvalTask:
    """Everything one evaluation needs. Travels to workers; :meth:`content_hash` names it for caching."""

    kind: ClassVar[TaskKind] = TaskKind.LEG_TRAJECTORY

    leg: LegSpec = field(default_factory=LegSpec)
    trajectory: TrajectorySpec = field(default_factory=TrajectorySpec)
    channel: ChannelSpec = field(default_factory=ChannelSpec)
    sim: SimSettings = field(default_factory=SimSettings)
    max_genes: int = DEFAULT_MAX_GENES

    @property
    def bounds(self) -> GeneBounds:
        return GeneBounds(self.leg.n_joints, self.sim.t_end, tuple(self.leg.max_force), self.max_genes)

    def rms_mm(self, fitness: float) -> float:
        """A fitness as the RMS TCP distance from x_s in millimetres: fitness is a sum of squared
        metres over the N steps of a complete run, so RMS = sqrt(fitness / N)."""
        return math.sqrt(fitness / self.sim.n_steps) * 1e3 if fitness >= 0 else math.nan

    @property
    def n_joints(self) -> int:
        return self.leg.n_joints

    def describe(self, fitness: float) -> str:
        """A fitness in the units a reader can judge."""
        return f"{self.rms_mm(fitness):.1f} mm RMS"

    @property
    def signed_fitness(self) -> bool:
        """Whether a fitness may be negative (a leg's is a sum of squares)."""
        return False

    @property
    def min_fitness(self) -> float:
        """The lowest fitness this task can give: a lower one from the bus is a lie or a bug."""
        return 0.0

    @property
    def channel_check_steps(self) -> int:
        """Steps between channel checks (1 = every step)."""
        if self.channel.check_interval <= 0:
            return 1
        return max(1, round(self.channel.check_interval / self.sim.dt))

    def with_channel_width(self, width: float) -> EvalTask:
        """This task with another channel width (the engine's adaptive channel travels per request)."""
        if width == self.channel.width:
            return self
        return replace(self, channel=replace(self.channel, width=width))

    def with_engine(self, engine: PhysicsEngine) -> EvalTask:
        """This task on another physics engine (another task: its results compare only with its own)."""
        return replace(self, sim=replace(self.sim, engine=engine))

    def to_dict(self) -> dict[str, Any]:
        return _without_default_engine(asdict(self))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EvalTask:
        ch = dict(d["channel"])
        ch["penalty"] = ExitPenalty(ch["penalty"])
        return cls(
            leg=LegSpec(**_tuples(d["leg"])),
            trajectory=TrajectorySpec(**_tuples(d["trajectory"])),
            channel=ChannelSpec(**ch),
            sim=SimSettings.from_dict(d["sim"]),
            max_genes=int(d["max_genes"]),
        )

    def content_hash(self) -> str:
        return _content_hash(self.to_dict())


def _tuples(d: dict[str, Any]) -> dict[str, Any]:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


def _content_hash(d: dict[str, Any]) -> str:
    """A task's name: the first 64 bits of the SHA-256 of its dictionary as compact, sorted JSON (records
    and workers' caches name tasks by it, so it must never change)."""
    blob = json.dumps(d, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Recorded samples (every ``record_every``-th step): time after the step, TCP position, joint
    angles and the torques applied during the step. A walk records the body's position as its "TCP",
    and also the body's orientation and which feet touch the ground."""

    t: FloatArray  # (n,)
    tcp: FloatArray  # (n, 3)
    joint_angles: FloatArray  # (n, n_joints)
    torques: FloatArray  # (n, n_joints)
    body_orientation: FloatArray | None = None  # (n, 4) quaternion x, y, z, w (walks only)
    contacts: FloatArray | None = None  # (n, 6) 1.0 where a leg touches the ground (walks only)

    def __len__(self) -> int:
        return int(self.t.shape[0])


@dataclass(frozen=True, eq=False)
class EvalResult:
    fitness: (
        float  # under the run's own channel: an estimate if it left it, a lower bound if cut by the bound
    )
    steps: int  # integration steps simulated
    terminated: bool  # stopped before t_end (by the channel or by the bound; ``profile.cut`` says which)
    terminated_at: float | None  # simulated time at which it stopped, seconds
    wall_time: float  # seconds spent in evaluate()
    trajectory: Trajectory | None
    error_so_far: float = math.nan  # squared error summed over the simulated steps only
    profile: ErrorProfile | None = None  # what the engine scores it by (farm/termination.py)
    refused: str | None = None  # why the result cannot be used (a diverged simulation), else None


@dataclass(frozen=True)
class HexapodSpec:
    """The 18-DOF walker of paper Fig. 1 (right): six "fuzzy" copies of the leg on a box body.

    Each copy's link lengths and masses are the nominal ones times a factor drawn uniformly from
    ``1 +- tolerance`` with ``robot_seed``, mirroring manufacturing tolerances (section 2.1): one seed
    always builds the same robot.
    """

    leg: LegSpec = field(default_factory=LegSpec)
    tolerance: float = 0.03
    robot_seed: int = 0
    body_size: tuple[float, float, float] = (0.24, 0.36, 0.06)
    body_mass: float = 1.5


class FallRule(StrEnum):
    """How the robots of a walk combine into one fitness."""

    WORST = "worst"
    MEAN = "mean"


class GaitMode(StrEnum):
    SHARED = "shared"  # one leg's pattern, copied onto six legs with phase offsets, mirrored left/right
    FULL = "full"  # each of the 18 joints its own periodic curve


@dataclass(frozen=True)
class WalkSpec:
    """The walk's fitness (docs/tasks.md): lower is better,

    ``-distance + energy_weight * energy + fall cost``,

    with ``distance`` the body's displacement in ``direction`` (degrees in the ground plane from +x;
    90 is the robot's forward, +y) in metres, ``energy`` the mechanical work sum |torque x joint speed|
    x dt in joules, and, for a robot that falls (its body lower than ``min_height`` or tilted more than
    ``max_tilt`` degrees), the run ends there and costs ``fall_penalty x (1 + the share of t_end not
    walked)``. Each genome walks on ``robots`` fuzzy robots (manufacturing seeds ``robot_seed``,
    ``robot_seed + 1``, ...) and scores their ``aggregate``: the worst or the mean."""

    direction: float = 90.0
    robots: int = 3
    aggregate: FallRule = FallRule.WORST
    min_height: float = 0.15
    max_tilt: float = 40.0
    fall_penalty: float = 1.0
    energy_weight: float = 0.0
    gait: GaitMode = GaitMode.SHARED
    period_min: float = 0.3
    period_max: float = 2.0

    def fallen(self, height: float, quaternion: tuple[float, ...]) -> bool:
        """Whether a body at ``height`` with orientation ``quaternion`` (x, y, z, w) has fallen: the
        z component of its up axis (the rotation matrix's last column) below cos(max_tilt)."""
        qx, qy = quaternion[0], quaternion[1]
        return height < self.min_height or 1.0 - 2.0 * (qx * qx + qy * qy) < math.cos(
            math.radians(self.max_tilt)
        )


# No robot of these legs (0.45 m, torque-limited) walks 5 m/s: that is a Froude number v^2 / (g L)
# of 5.7, and legged animals change from walking to running near 0.5. The best walks here make
# 0.1-0.25 m/s (docs/benchmarks.md, "The walk"); the limit only stops claims no robot can make.
MAX_WALK_SPEED = 5.0  # m/s


@dataclass(frozen=True)
class WalkTask:
    """The hexapod of Fig. 1 (right) walking on flat ground under a periodic gait genome (farm/gait.py).

    It answers the same questions as :class:`EvalTask` where the farm asks them: it has no fitness
    channel (its early stop is the fall) and no bound, so the engine ranks complete scores."""

    kind: ClassVar[TaskKind] = TaskKind.HEXAPOD_WALK

    hexapod: HexapodSpec = field(default_factory=lambda: HexapodSpec())
    walk: WalkSpec = field(default_factory=WalkSpec)
    sim: SimSettings = field(default_factory=lambda: SimSettings(t_end=10.0, record_every=8))
    max_genes: int = 1000

    channel: ClassVar[ChannelSpec] = ChannelSpec(enabled=False)
    channel_check_steps: ClassVar[int] = 1

    @property
    def n_joints(self) -> int:
        return 18

    @property
    def pattern_joints(self) -> int:
        """The joints the genome's curves drive: one leg's three, or all eighteen."""
        return 3 if self.walk.gait is GaitMode.SHARED else 18

    @property
    def gene_ids(self) -> int:
        """Pattern joints, then the period, then (shared) one phase offset per leg."""
        return self.pattern_joints + 1 + (6 if self.walk.gait is GaitMode.SHARED else 0)

    @property
    def bounds(self) -> GeneBounds:
        forces = tuple(self.hexapod.leg.max_force) * (self.pattern_joints // 3)
        params = (0.0,) * (self.gene_ids - self.pattern_joints)
        return GeneBounds(self.gene_ids, 1.0, forces + params, self.max_genes, (GenomeKind.GAIT,))

    def rms_mm(self, fitness: float) -> float:
        return math.nan

    def describe(self, fitness: float) -> str:
        if not math.isfinite(fitness):
            return "no walk yet"
        return f"{-fitness:.3f} m walked less fall and energy costs"

    @property
    def signed_fitness(self) -> bool:
        return True

    @property
    def min_fitness(self) -> float:
        """Minus the farthest walk this robot could make in ``t_end``: at MAX_WALK_SPEED (energy and
        falls only add). A lower score claimed on the bus is refused before anyone checks it."""
        return -MAX_WALK_SPEED * self.sim.t_end

    def with_channel_width(self, width: float) -> WalkTask:
        return self

    def with_engine(self, engine: PhysicsEngine) -> WalkTask:
        return replace(self, sim=replace(self.sim, engine=engine))

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind.value, **_without_default_engine(asdict(self))}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> WalkTask:
        hexapod = dict(d["hexapod"])
        hexapod["leg"] = LegSpec(**_tuples(hexapod["leg"]))
        walk = dict(d["walk"])
        walk["aggregate"], walk["gait"] = FallRule(walk["aggregate"]), GaitMode(walk["gait"])
        return cls(
            hexapod=HexapodSpec(**_tuples(hexapod)),
            walk=WalkSpec(**walk),
            sim=SimSettings.from_dict(d["sim"]),
            max_genes=int(d["max_genes"]),
        )

    def content_hash(self) -> str:
        return _content_hash(self.to_dict())


Task = EvalTask | WalkTask


def task_of(d: dict[str, Any]) -> Task:
    """A task from its travelling dictionary (unchecked: farm/config.py ``task_from_dict`` checks)."""
    if d.get("kind", TaskKind.LEG_TRAJECTORY.value) == TaskKind.HEXAPOD_WALK.value:
        return WalkTask.from_dict(d)
    return EvalTask.from_dict(d)
