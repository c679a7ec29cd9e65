"""What an evaluation needs and what it returns: frozen values that both sides of the farm share.

``evaluate(task, genome) -> EvalResult`` (in :mod:`sim`) is a pure function of these values: the task
holds the robot, the ideal trajectory, the fitness channel and the simulation settings, so a stateless
worker needs nothing else.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field, replace
from enum import StrEnum
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from farm.genome import DEFAULT_MAX_GENES, GeneBounds

if TYPE_CHECKING:
    from farm.termination import ErrorProfile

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


class ExitPenalty(StrEnum):
    """How a prematurely terminated evaluation is scored over the steps it did not simulate."""

    HOLD = "hold"  # each remaining step costs the squared distance at the moment the TCP left
    CHANNEL = "channel"  # each remaining step costs the channel width squared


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


@dataclass(frozen=True)
class SimSettings:
    dt: float = 1.0 / 240.0
    t_end: float = 3.0
    record_every: int = 1
    gravity: float = -9.81

    @property
    def n_steps(self) -> int:
        return round(self.t_end / self.dt)


@dataclass(frozen=True)
class EvalTask:
    """Everything one evaluation needs. Travels to workers; :meth:`content_hash` names it for caching."""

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

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EvalTask:
        ch = dict(d["channel"])
        ch["penalty"] = ExitPenalty(ch["penalty"])
        return cls(
            leg=LegSpec(**_tuples(d["leg"])),
            trajectory=TrajectorySpec(**_tuples(d["trajectory"])),
            channel=ChannelSpec(**ch),
            sim=SimSettings(**d["sim"]),
            max_genes=int(d["max_genes"]),
        )

    def content_hash(self) -> str:
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def _tuples(d: dict[str, Any]) -> dict[str, Any]:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Recorded samples (every ``record_every``-th step): time after the step, TCP position, joint
    angles and the torques applied during the step."""

    t: FloatArray  # (n,)
    tcp: FloatArray  # (n, 3)
    joint_angles: FloatArray  # (n, n_joints)
    torques: FloatArray  # (n, n_joints)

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
