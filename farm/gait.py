"""Decode a gait genome into the hexapod's torque table (docs/tasks.md, "Gait genomes").

A gait genome (``GenomeKind.GAIT``) is a table of ``GaitPoint(id, phase, value)`` genes. Its ids are:

- ``0 .. P-1``, the *pattern joints*: a control point (phase in [0, 1), torque) of that joint's
  periodic force curve. In the ``shared`` mode P = 3 (one leg's hip yaw, hip pitch, knee), copied onto
  all six legs; in the ``full`` mode P = 18, every joint its own curve (joint ``3 * leg + j``).
- ``P``: the *period* gene; its phase column u in [0, 1] sets the period
  ``period_min + u (period_max - period_min)``. Several period genes average; none means u = 0.5.
- ``P + 1 + leg`` (shared mode only): leg ``leg``'s *phase offset* u in [0, 1), a fraction of the
  period. Several genes of one leg take their circular mean; none means offset 0.

Parameter genes carry nothing in their value column (its range is [0, 0]), so the existing operators
apply to every gene alike: a micro-mutation moves a phase or a parameter within [0, 1], a macro-mutation
adds or removes a point or a parameter gene, crossovers exchange genes.

A joint's curve is the uniform cubic B-spline of its points, as in farm/forces.py, drawn through both
coordinates and made periodic: the points, sorted by phase, repeat one period earlier and later, so the
curve is C2 across the period's end as well. It is sampled at 512 phases a period and each integration
step takes the sample at or just before its phase (a hold finer than the steps: the shortest period,
0.3 s, has 72 steps). No points: no torque; one point: a constant torque.
Left legs (3-5) are mirror images of right ones: their hip yaw turns the other way for the same
forward swing, so the shared pattern's hip yaw torque is negated on them.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from farm.genome import Genome, GenomeKind
from farm.task import GaitMode, WalkTask

FloatArray = npt.NDArray[np.float64]

_GRID = 512  # samples of one period; each step takes the sample at or just before its phase
_PER_SEGMENT = 24
_CUBIC = (
    np.array([[1.0, 4.0, 1.0, 0.0], [-3.0, 0.0, 3.0, 0.0], [3.0, -6.0, 3.0, 0.0], [-1.0, 3.0, -3.0, 1.0]])
    / 6.0
)
_U = np.linspace(0.0, 1.0, _PER_SEGMENT, endpoint=False)
_POWERS = np.stack([_U**0, _U, _U**2, _U**3], axis=1)  # (samples, 4)
LEFT_LEGS = (3, 4, 5)
# ``[engine] init_gait``: the phase offsets (fractions of a period, legs 0-2 right front to hind, 3-5
# left) an initial genome of a shared-gait walk starts from; evolution moves them from there. A leg's
# phase is the gait's plus its offset, so a larger offset is further ahead in the cycle.
INIT_GAITS: dict[str, tuple[float, ...] | None] = {
    "random": None,  # as random as every other gene
    "tripod": (0.0, 0.5, 0.0, 0.5, 0.0, 0.5),  # legs 0, 2, 4 against 1, 3, 5, half a period apart
    # a wave from hind to front on each side, the left side half a period behind the right
    "wave": (0.0, 1 / 3, 2 / 3, 0.5, 5 / 6, 1 / 6),
}


JOINT_NAMES = ("hip yaw", "hip pitch", "knee")
LEG_NAMES = ("right front", "right middle", "right hind", "left front", "left middle", "left hind")


def gene_name(gene_id: int, task: WalkTask) -> str:
    """What a gait gene of this id is, in words (``farm inspect`` prints genomes with it)."""
    p = task.pattern_joints
    if gene_id < p:
        if task.walk.gait is GaitMode.SHARED:
            return f"{JOINT_NAMES[gene_id]} point (phase, torque)"
        return f"{LEG_NAMES[gene_id // 3]} {JOINT_NAMES[gene_id % 3]} point (phase, torque)"
    if gene_id == p:
        return "period (u)"
    return f"{LEG_NAMES[gene_id - p - 1]} phase offset (u)"


def initial_offset_genes(task: WalkTask, init_gait: str) -> tuple[npt.NDArray[np.int64], FloatArray] | None:
    """The genes (ids, values) that replace an initial genome's phase-offset genes under ``init_gait``
    (one gene per leg), or None to leave them random."""
    offsets = INIT_GAITS[init_gait]
    if offsets is None or task.walk.gait is not GaitMode.SHARED:
        return None
    ids = np.arange(task.pattern_joints + 1, task.pattern_joints + 7, dtype=np.int64)
    return ids, np.array([[u, 0.0] for u in offsets], dtype=np.float64)


def periodic_curve(phases: npt.ArrayLike, values: npt.ArrayLike) -> FloatArray:
    """One joint's periodic force curve sampled at ``_GRID`` phases in [0, 1) (see the module text)."""
    ph = np.asarray(phases, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    m = len(ph)
    if m == 0:
        return np.zeros(_GRID)
    if m == 1:
        return np.full(_GRID, float(v[0]))
    order = np.argsort(ph, kind="stable")
    ph, v = ph[order], v[order]
    idx = np.arange(-3, m + 3)
    shift = np.floor_divide(idx, m).astype(np.float64)
    polygon = np.stack([ph[idx % m] + shift, v[idx % m]], axis=1)  # (m + 6, 2), phase non-decreasing
    windows = np.lib.stride_tricks.sliding_window_view(polygon, 4, axis=0)  # (segments, 2, 4)
    samples = np.einsum("sk,kc,wdc->wsd", _POWERS, _CUBIC, windows).reshape(-1, 2)
    x, y = samples[:, 0], samples[:, 1]
    x = np.maximum.accumulate(x)  # rounding only: the convex hull keeps x non-decreasing
    grid = np.arange(_GRID) / _GRID
    return np.interp(grid, x, y)


def gait_parameters(genome: Genome, task: WalkTask) -> tuple[float, FloatArray]:
    """The genome's period in seconds and the six legs' phase offsets (fractions of a period)."""
    p = task.pattern_joints
    u = genome.values[:, 0]
    period_u = u[genome.joints == p]
    share = float(period_u.mean()) if len(period_u) else 0.5
    period = task.walk.period_min + share * (task.walk.period_max - task.walk.period_min)
    offsets = np.zeros(6)
    if task.walk.gait is GaitMode.SHARED:
        for leg in range(6):
            mine = u[genome.joints == p + 1 + leg]
            if len(mine):
                angle = math.atan2(
                    float(np.sin(2 * np.pi * mine).mean()), float(np.cos(2 * np.pi * mine).mean())
                )
                offsets[leg] = (angle / (2 * np.pi)) % 1.0
    return period, offsets


def walk_torques(genome: Genome, task: WalkTask) -> FloatArray:
    """Torque per step (rows: step k acting from ``k * dt``) and joint (18 columns, leg-major)."""
    if genome.kind is not GenomeKind.GAIT:
        raise ValueError(f"a walk is driven by a gait genome, not {genome.kind.value}")
    sim = task.sim
    period, offsets = gait_parameters(genome, task)
    curves = np.stack(
        [
            periodic_curve(genome.values[genome.joints == j, 0], genome.values[genome.joints == j, 1])
            for j in range(task.pattern_joints)
        ]
    )  # (pattern joints, _GRID)
    cycles = np.arange(sim.n_steps) * sim.dt / period
    table = np.empty((sim.n_steps, 18))
    limit = np.asarray(task.hexapod.leg.max_force, dtype=np.float64)
    for leg in range(6):
        at = np.floor(((cycles + offsets[leg]) % 1.0) * _GRID).astype(np.int64) % _GRID
        for j in range(3):
            curve = curves[j] if task.walk.gait is GaitMode.SHARED else curves[3 * leg + j]
            sign = -1.0 if (task.walk.gait is GaitMode.SHARED and j == 0 and leg in LEFT_LEGS) else 1.0
            table[:, 3 * leg + j] = np.clip(sign * curve[at], -limit[j], limit[j])
    return table
