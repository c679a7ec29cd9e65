"""Hypothesis strategies for genomes (attrs-style shared strategies module)."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from farm.genome import COLUMNS, GeneBounds, Genome, GenomeKind

BOUNDS = GeneBounds(n_joints=3, t_end=3.0, max_force=(3.0, 2.0, 1.5), max_genes=200, kinds=tuple(GenomeKind))
LEG_KINDS = (GenomeKind.INSTRUCTIONS, GenomeKind.SPLINE)  # what a leg task takes (a gait is a walk's)


@st.composite
def genomes(
    draw: st.DrawFn, kind: GenomeKind | None = None, bounds: GeneBounds = BOUNDS, max_len: int = 30
) -> Genome:
    kind = kind if kind is not None else draw(st.sampled_from(list(GenomeKind)))
    n = draw(st.integers(0, max_len))
    joints = draw(st.lists(st.integers(0, bounds.n_joints - 1), min_size=n, max_size=n))
    lo, hi = bounds.lower_upper(kind)
    rows = []
    for j in joints:
        rows.append(
            [
                draw(st.floats(float(lo[j, c]), float(hi[j, c]), allow_nan=False, allow_subnormal=False))
                for c in range(len(COLUMNS[kind]))
            ]
        )
    return Genome.from_arrays(
        kind, np.array(joints, dtype=np.int64), np.array(rows, dtype=float).reshape(n, len(COLUMNS[kind]))
    )
