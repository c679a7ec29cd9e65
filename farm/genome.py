"""Genome types shared by coordinator and worker (seed paper, section 3.1 and the B-spline section).

Both representations are a variable-length table of *genes*, one row per gene:

- ``instructions`` (paper Fig. 2): a gene is an ``Instruction(joint, start, duration, force)``;
- ``spline``: a gene is a ``ControlPoint(joint, time, value)`` of one joint's force curve;
- ``gait``: a gene is a ``GaitPoint(joint, phase, value)``, a control point of a periodic force curve
  over one gait period, or (for the gene ids past the joints) a parameter of the gait: its period or a
  leg's phase offset (farm/gait.py).

A genome stores the integer joint column and the real columns as separate read-only numpy arrays, so
that validation, variation and encoding work on whole columns. Genomes are data, never code: anything
that arrives from the network goes through :func:`validate` before it is simulated.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from enum import StrEnum
from functools import cached_property, lru_cache
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from farm.compiled import twin
from farm.frozen import direct_init

try:
    from farm._genes import first_bad_gene as _compiled_first_bad_gene
except ImportError:  # not built (no compiler at install): the pure original runs
    _compiled_first_bad_gene = None  # type: ignore[assignment]

DEFAULT_MAX_GENES = 10_000


class GenomeKind(StrEnum):
    INSTRUCTIONS = "instructions"
    SPLINE = "spline"
    GAIT = "gait"


COLUMNS: dict[GenomeKind, tuple[str, ...]] = {
    GenomeKind.INSTRUCTIONS: ("start", "duration", "force"),
    GenomeKind.SPLINE: ("time", "value"),
    GenomeKind.GAIT: ("phase", "value"),
}
GENE_NAME: dict[GenomeKind, str] = {
    GenomeKind.INSTRUCTIONS: "instruction",
    GenomeKind.SPLINE: "control point",
    GenomeKind.GAIT: "gait point",
}


class Instruction(NamedTuple):
    joint: int
    start: float
    duration: float
    force: float


class ControlPoint(NamedTuple):
    joint: int
    time: float
    value: float


class GaitPoint(NamedTuple):
    joint: int
    phase: float
    value: float


class GenomeError(ValueError):
    """A genome that breaks the contract; the message names the field and the allowed range."""


@dataclass(frozen=True)
class GeneBounds:
    """The valid range of every gene column, per joint (force limits differ between joints), and the
    genome kinds a task can run. A gait task's "joints" are gene ids: its pattern's joints, then its
    parameters, whose value column has the range [0, 0] (farm/gait.py)."""

    n_joints: int
    t_end: float
    max_force: tuple[float, ...]
    max_genes: int = DEFAULT_MAX_GENES
    kinds: tuple[GenomeKind, ...] = (GenomeKind.INSTRUCTIONS, GenomeKind.SPLINE)

    def __post_init__(self) -> None:
        if len(self.max_force) != self.n_joints:
            raise ValueError(
                f"max_force has {len(self.max_force)} entries, expected n_joints={self.n_joints}"
            )

    def column_range(self, kind: GenomeKind, joint: int, column: int) -> tuple[float, float]:
        name = COLUMNS[kind][column]
        if name in ("force", "value"):
            return -self.max_force[joint] or 0.0, self.max_force[joint]  # no -0 in messages
        return 0.0, self.t_end

    def lower_upper(self, kind: GenomeKind) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Arrays of shape (n_joints, n_columns) with each column's lower and upper bound (read-only:
        made once per bounds and kind, since every genome's validation reads them)."""
        return _bounds_table(self, kind)


@lru_cache(maxsize=64)
def _bounds_table(
    bounds: GeneBounds, kind: GenomeKind
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    k = len(COLUMNS[kind])
    lo = np.empty((bounds.n_joints, k))
    hi = np.empty((bounds.n_joints, k))
    for j in range(bounds.n_joints):
        for c in range(k):
            lo[j, c], hi[j, c] = bounds.column_range(kind, j, c)
    lo.flags.writeable = hi.flags.writeable = False
    return lo, hi


def _frozen(a: npt.ArrayLike, dtype: type) -> npt.NDArray:
    out: npt.NDArray = np.array(a, dtype=dtype)
    out.flags.writeable = False
    return out


@direct_init
@dataclass(frozen=True, eq=False)
class Genome:
    """A variable-length gene table. Row order carries no meaning (genes act by their time)."""

    kind: GenomeKind
    joints: npt.NDArray[np.int64]
    values: npt.NDArray[np.float64]

    def __post_init__(self) -> None:
        k = len(COLUMNS[self.kind])
        if self.joints.ndim != 1 or self.values.shape != (self.joints.shape[0], k):
            raise GenomeError(
                f"{self.kind} genome: joints shape {self.joints.shape} and values shape "
                f"{self.values.shape} do not match (expected (n,) and (n, {k}))"
            )

    @classmethod
    def from_arrays(cls, kind: GenomeKind, joints: npt.ArrayLike, values: npt.ArrayLike) -> Genome:
        k = len(COLUMNS[GenomeKind(kind)])
        vals = np.asarray(values, dtype=np.float64).reshape(-1, k)
        return cls(GenomeKind(kind), _frozen(joints, np.int64).reshape(-1), _frozen(vals, np.float64))

    def __len__(self) -> int:
        return int(self.joints.shape[0])

    @cached_property
    def content(self) -> bytes:
        """The genome's identity as bytes: kind, joints and values, bitwise (so -0.0 != 0.0 and a NaN
        equals itself). Computed once: the engine's result cache looks genomes up by it."""
        return self.kind.value.encode() + b":" + self.joints.tobytes() + self.values.tobytes()

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Genome):
            return NotImplemented
        return self.content == other.content

    def __hash__(self) -> int:
        return hash(self.content)

    def genes(self) -> Iterator[Instruction | ControlPoint]:
        gene = {GenomeKind.INSTRUCTIONS: Instruction, GenomeKind.SPLINE: ControlPoint}.get(
            self.kind, GaitPoint
        )
        return (gene(int(j), *map(float, row)) for j, row in zip(self.joints, self.values, strict=True))

    def __repr__(self) -> str:
        return f"Genome({self.kind.value}, {len(self)} {GENE_NAME[self.kind]}s)"


def instruction_genome(instructions: Iterable[Instruction | tuple[int, float, float, float]]) -> Genome:
    rows = [tuple(i) for i in instructions]
    return Genome.from_arrays(
        GenomeKind.INSTRUCTIONS,
        [r[0] for r in rows],
        np.array([r[1:] for r in rows], dtype=float).reshape(-1, 3),
    )


def spline_genome(points: Iterable[ControlPoint | tuple[int, float, float]]) -> Genome:
    rows = [tuple(p) for p in points]
    return Genome.from_arrays(
        GenomeKind.SPLINE, [r[0] for r in rows], np.array([r[1:] for r in rows], dtype=float).reshape(-1, 2)
    )


def validate(genome: Genome, bounds: GeneBounds) -> Genome:
    """Return ``genome`` unchanged if every gene is in range, else raise :class:`GenomeError`.

    The error names the first offending gene, its field, the value and the allowed range.
    """
    what = GENE_NAME[genome.kind]
    if genome.kind not in bounds.kinds:
        allowed = " or ".join(k.value for k in bounds.kinds)
        raise GenomeError(
            f"a {genome.kind.value} genome does not fit this task, which takes {allowed} genomes"
        )
    n = len(genome)
    if n > bounds.max_genes:
        raise GenomeError(f"genome has {n} {what}s, more than the allowed maximum of {bounds.max_genes}")
    if n == 0:
        return genome
    lo, hi = bounds.lower_upper(genome.kind)
    joints, values = genome.joints, genome.values
    if joints.dtype != np.int64 or values.dtype != np.float64:  # a genome built by hand: exact copies
        joints, values = joints.astype(np.int64), values.astype(np.float64)
    i, c = first_bad_gene(joints, values, lo, hi)
    if i < 0:
        return genome
    j = int(genome.joints[i])
    if c < 0:
        raise GenomeError(
            f"{what} {i}: joint = {j} is unknown; allowed joints are integers in [0, {bounds.n_joints - 1}]"
        )
    low, high = bounds.column_range(genome.kind, j, c)
    field = COLUMNS[genome.kind][c]
    raise GenomeError(
        f"{what} {i}: {field} = {float(genome.values[i, c])!r} is outside [{low:g}, {high:g}] (joint {j})"
    )


def first_bad_gene_numpy(
    joints: npt.NDArray[np.int64],
    values: npt.NDArray[np.float64],
    lo: npt.NDArray[np.float64],
    hi: npt.NDArray[np.float64],
) -> tuple[int, int]:
    """(-1, -1) if every joint indexes a row of ``lo`` and ``hi`` and every value is finite and within
    its joint's bounds; else the first bad gene: (i, -1) for an unknown joint (all joints are looked
    at before any value), (i, c) for the value in column c, row by row. The pure twin of
    farm/_genes.pyx (tests/test_compiled.py: the same answers)."""
    if values.shape != (len(joints), lo.shape[1]) or hi.shape != lo.shape:
        raise ValueError("the genome's and the bounds' shapes do not fit")
    bad_joint = np.flatnonzero((joints < 0) | (joints >= lo.shape[0]))
    if bad_joint.size:
        return int(bad_joint[0]), -1
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(values) & (values >= lo[joints]) & (values <= hi[joints])
    if ok.all():
        return -1, -1
    i, c = (int(x) for x in np.argwhere(~ok)[0])
    return i, c


first_bad_gene = twin("farm.genome.first_bad_gene", _compiled_first_bad_gene, first_bad_gene_numpy)


def random_genes(
    kind: GenomeKind, bounds: GeneBounds, n: int, rng: np.random.Generator
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """``n`` wholly random genes: joint uniform over the joints, every element uniform in its range."""
    joints = rng.integers(0, bounds.n_joints, size=n)
    lo, hi = bounds.lower_upper(kind)
    values = rng.uniform(lo[joints], hi[joints])
    return joints.astype(np.int64), values


def random_genome(kind: GenomeKind, bounds: GeneBounds, n: int, rng: np.random.Generator) -> Genome:
    joints, values = random_genes(kind, bounds, n, rng)
    return Genome.from_arrays(kind, joints, values)
