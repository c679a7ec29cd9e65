"""The variation operators of seed paper section 3.1.1 and 3.1.2, for both genome kinds.

A gene is a row (joint, c1, c2, ...): an instruction (joint, start, duration, force) or a control point
(joint, time, value). Every operator takes its randomness from the ``rng`` it is given, returns new
genomes (genomes are immutable) and keeps them valid: a value pushed out of its range is clamped to the
range's edge, and a changed joint re-clamps the gene's force to that joint's limit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from farm.genome import GeneBounds, Genome, GenomeKind

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class Ranges:
    """Bounds of one genome kind as arrays: ``lo[joint, column]``, ``hi[joint, column]``."""

    kind: GenomeKind
    bounds: GeneBounds
    lo: FloatArray
    hi: FloatArray

    @classmethod
    def of(cls, kind: GenomeKind, bounds: GeneBounds) -> Ranges:
        lo, hi = bounds.lower_upper(kind)
        return cls(kind, bounds, lo, hi)

    @property
    def columns(self) -> int:
        return int(self.lo.shape[1])


def _make(r: Ranges, joints: IntArray, values: FloatArray) -> Genome:
    joints.flags.writeable = False
    values.flags.writeable = False
    return Genome(r.kind, joints, values)


def _set_element(r: Ranges, joints: IntArray, values: FloatArray, i: int, element: int, x: float) -> None:
    """Set element ``element`` of gene ``i`` (0 is the joint, 1.. the value columns), clamped."""
    if element == 0:
        j = int(np.clip(round(x), 0, r.bounds.n_joints - 1))
        joints[i] = j
        values[i] = np.clip(values[i], r.lo[j], r.hi[j])
    else:
        c = element - 1
        j = joints[i]
        values[i, c] = min(max(x, r.lo[j, c]), r.hi[j, c])


def micro_mutation(
    g: Genome, r: Ranges, rng: np.random.Generator, sigma: float, relative: bool = False
) -> Genome:
    """One element of one uniformly chosen gene gets N(0, sigma) noise (in that element's own units;
    the joint is rounded to the nearest joint). With ``relative`` (docs/algorithm.md, "Step sizes and
    growth"), sigma is a fraction of the element's range (t_end for a time, 2 x max force for a force),
    so one sigma means the same for both, and a joint element moves to another joint chosen
    uniformly. A genome without genes is returned as it is."""
    n = len(g)
    if n == 0:
        return g
    joints, values = g.joints.copy(), g.values.copy()
    i = int(rng.integers(n))
    element = int(rng.integers(r.columns + 1))
    if element == 0:
        old = float(joints[i])
        if relative:
            others = r.bounds.n_joints - 1
            new = old if others == 0 else float((int(old) + 1 + int(rng.integers(others))) % (others + 1))
        else:
            new = old + float(rng.normal(0.0, sigma))
    else:
        old = float(values[i, element - 1])
        j, c = int(joints[i]), element - 1
        step = sigma * (r.hi[j, c] - r.lo[j, c]) if relative else sigma
        new = old + float(rng.normal(0.0, step))
    _set_element(r, joints, values, i, element, new)
    return _make(r, joints, values)


def macro_mutation(
    g: Genome, r: Ranges, rng: np.random.Generator, split: bool = False, init_force: float = 1.0
) -> Genome:
    """Delete one uniformly chosen gene, or insert one (even odds; a genome without genes always
    grows, one at ``max_genes`` always shrinks). The inserted gene is wholly random (its force within
    ``init_force`` of each joint's limit), or with ``split`` one of the genome's genes cut in two that
    together act as it did (see :func:`split_gene`)."""
    n = len(g)
    delete = n >= r.bounds.max_genes or (n > 0 and rng.random() < 0.5)
    if delete:
        i = int(rng.integers(n))
        return _make(
            r,
            np.concatenate((g.joints[:i], g.joints[i + 1 :])),
            np.concatenate((g.values[:i], g.values[i + 1 :])),
        )
    if split and n > 0:
        return split_gene(g, r, rng)
    j = int(rng.integers(r.bounds.n_joints))
    lo, hi = r.lo[j], r.hi[j]
    gene = lo + (hi - lo) * rng.random(len(lo))  # Generator.uniform validates its bounds: 5 us more
    gene[-1] *= init_force  # the force column (instructions) or the value column (control points)
    at = int(rng.integers(n + 1))
    # concatenate, not np.insert: the latter's generality costs 10 us a call
    joints = np.concatenate((g.joints[:at], np.array([j], dtype=np.int64), g.joints[at:]))
    values = np.concatenate((g.values[:at], gene[None, :], g.values[at:]))
    return _make(r, joints, values)


def split_gene(g: Genome, r: Ranges, rng: np.random.Generator) -> Genome:
    """Growth that does not throw away what a genome does: a uniformly chosen gene becomes two.

    An instruction (start, duration, force) is cut at a uniform point of its duration into two with
    the same force: forces on a joint add up, so the genome acts as before (the same steps, the same
    torques to rounding). A control point gets a new neighbour on its joint, at a uniform time between
    it and its next point (t_end, where the curve is pinned to zero, if it is the last), valued on the
    line between the two: not a knot insertion, so the curve moves near it (and two points of a joint
    become a cubic where they were a quadratic), but by less than a random point would move it."""
    i = int(rng.integers(len(g)))
    j = int(g.joints[i])
    if r.kind is GenomeKind.INSTRUCTIONS:
        start, duration, force = g.values[i]
        u = float(rng.random())
        pieces = np.array([[start, u * duration, force], [start + u * duration, (1 - u) * duration, force]])
    else:
        t, value = g.values[i]
        later = g.values[(g.joints == j) & (g.values[:, 0] > t)]
        t_next, v_next = later[np.argmin(later[:, 0])] if len(later) else (r.bounds.t_end, 0.0)
        u = float(rng.random())
        pieces = np.array([[t, value], [t + u * (t_next - t), value + u * (v_next - value)]])
    pieces = np.clip(pieces, r.lo[j], r.hi[j])
    joints = np.concatenate((g.joints[:i], np.array([j, j], dtype=np.int64), g.joints[i + 1 :]))
    values = np.concatenate((g.values[:i], pieces, g.values[i + 1 :]))
    return _make(r, joints, values)


def micro_crossover(a: Genome, b: Genome, r: Ranges, rng: np.random.Generator) -> tuple[Genome, Genome]:
    """Exactly one element of one gene is exchanged between the two parents (uniform choices)."""
    if len(a) == 0 or len(b) == 0:
        return a, b
    i, j = int(rng.integers(len(a))), int(rng.integers(len(b)))
    element = int(rng.integers(r.columns + 1))
    ja, va, jb, vb = a.joints.copy(), a.values.copy(), b.joints.copy(), b.values.copy()
    xa = float(ja[i]) if element == 0 else float(va[i, element - 1])
    xb = float(jb[j]) if element == 0 else float(vb[j, element - 1])
    _set_element(r, ja, va, i, element, xb)
    _set_element(r, jb, vb, j, element, xa)
    return _make(r, ja, va), _make(r, jb, vb)


def _swap_genes(a: Genome, b: Genome, r: Ranges, i: int, j: int) -> tuple[Genome, Genome]:
    ja, va, jb, vb = a.joints.copy(), a.values.copy(), b.joints.copy(), b.values.copy()
    ja[i], jb[j] = b.joints[j], a.joints[i]
    va[i], vb[j] = b.values[j], a.values[i]
    return _make(r, ja, va), _make(r, jb, vb)


def macro_crossover(a: Genome, b: Genome, r: Ranges, rng: np.random.Generator) -> tuple[Genome, Genome]:
    """One whole gene of each parent, chosen uniformly, changes places."""
    if len(a) == 0 or len(b) == 0:
        return a, b
    return _swap_genes(a, b, r, int(rng.integers(len(a))), int(rng.integers(len(b))))


def homologous_crossover(a: Genome, b: Genome, r: Ranges, rng: np.random.Generator) -> tuple[Genome, Genome]:
    """Two genes that move the same joint change places, chosen uniformly among all such pairs; if no
    such pair exists, nothing happens."""
    if len(a) == 0 or len(b) == 0:
        return a, b
    pairs = np.argwhere(a.joints[:, None] == b.joints[None, :])
    if len(pairs) == 0:
        return a, b
    i, j = pairs[int(rng.integers(len(pairs)))]
    return _swap_genes(a, b, r, int(i), int(j))
