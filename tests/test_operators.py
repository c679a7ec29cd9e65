import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from strategies import BOUNDS, genomes

from coordinator.operators import (
    Ranges,
    homologous_crossover,
    macro_crossover,
    macro_mutation,
    micro_crossover,
    micro_mutation,
)
from farm.genome import GenomeKind, instruction_genome, validate

seeds = st.integers(0, 2**32 - 1)
kinds = st.sampled_from(list(GenomeKind))


@settings(max_examples=150)
@given(st.data(), kinds, seeds)
def test_every_operator_returns_valid_genomes(data, kind, seed):
    r = Ranges.of(kind, BOUNDS)
    rng = np.random.default_rng(seed)
    a = data.draw(genomes(kind))
    b = data.draw(genomes(kind))
    for out in (micro_mutation(a, r, rng, 1.0), micro_mutation(a, r, rng, 50.0), macro_mutation(a, r, rng)):
        assert validate(out, BOUNDS) is out and out.kind is kind
    for op in (micro_crossover, macro_crossover, homologous_crossover):
        x, y = op(a, b, r, rng)
        validate(x, BOUNDS)
        validate(y, BOUNDS)
        assert len(x) == len(a) and len(y) == len(b)


@given(st.data(), seeds)
def test_micro_mutation_changes_at_most_one_gene(data, seed):
    r = Ranges.of(GenomeKind.INSTRUCTIONS, BOUNDS)
    a = data.draw(genomes(GenomeKind.INSTRUCTIONS))
    out = micro_mutation(a, r, np.random.default_rng(seed), 1.0)
    changed = (out.joints != a.joints) | np.any(out.values != a.values, axis=1)
    assert changed.sum() <= 1 and len(out) == len(a)


@given(st.data(), seeds)
def test_macro_mutation_inserts_or_deletes_one_gene(data, seed):
    r = Ranges.of(GenomeKind.SPLINE, BOUNDS)
    a = data.draw(genomes(GenomeKind.SPLINE))
    assert abs(len(macro_mutation(a, r, np.random.default_rng(seed))) - len(a)) == 1


@given(st.data(), seeds)
def test_crossovers_conserve_the_pool_of_genes(data, seed):
    r = Ranges.of(GenomeKind.INSTRUCTIONS, BOUNDS)
    a, b = data.draw(genomes(GenomeKind.INSTRUCTIONS)), data.draw(genomes(GenomeKind.INSTRUCTIONS))
    for op in (macro_crossover, homologous_crossover):
        x, y = op(a, b, r, np.random.default_rng(seed))

        def pool(*gs):
            return sorted(
                tuple([int(j), *v.tolist()]) for g in gs for j, v in zip(g.joints, g.values, strict=True)
            )

        assert pool(x, y) == pool(a, b)


@given(seeds)
def test_homologous_crossover_swaps_genes_of_one_joint_and_is_a_noop_without_a_shared_joint(seed):
    r = Ranges.of(GenomeKind.INSTRUCTIONS, BOUNDS)
    rng = np.random.default_rng(seed)
    a = instruction_genome([(0, 0.1, 0.2, 1.0), (1, 0.5, 0.5, -1.0)])
    b = instruction_genome([(2, 1.0, 1.0, 0.5)])
    x, y = homologous_crossover(a, b, r, rng)
    assert x is a and y is b
    c = instruction_genome([(2, 1.0, 1.0, 0.5), (1, 2.0, 0.1, 0.25)])
    x, y = homologous_crossover(a, c, r, rng)
    assert list(x.genes())[1] == (1, 2.0, 0.1, 0.25) and list(y.genes())[1] == (1, 0.5, 0.5, -1.0)


def test_micro_mutation_clamps_into_range():
    r = Ranges.of(GenomeKind.INSTRUCTIONS, BOUNDS)
    a = instruction_genome([(0, 2.9, 2.9, 2.9)])
    outs = [micro_mutation(a, r, np.random.default_rng(s), 100.0) for s in range(200)]
    values = np.vstack([o.values for o in outs])
    assert values.max() <= 3.0 and values.min() >= -3.0
    assert (values == 3.0).any() and (values == 0.0).any()  # clamped, not reflected


# -- issue 13: step sizes and growth (docs/algorithm.md, "Step sizes and growth") ------------------


def _split(data, kind, seed):
    """A drawn genome and the same with one gene split (None for one that cannot split), checked
    valid and one gene longer."""
    from coordinator.operators import split_gene

    a = data.draw(genomes(kind))
    if len(a) == 0 or len(a) >= BOUNDS.max_genes:
        return None
    out = split_gene(a, Ranges.of(kind, BOUNDS), np.random.default_rng(seed))
    validate(out, BOUNDS)
    assert len(out) == len(a) + 1
    return a, out


@settings(max_examples=60)
@given(st.data(), seeds)
def test_splitting_an_instruction_leaves_the_force_table_as_it_was(data, seed):
    from farm.forces import force_table

    if (pair := _split(data, GenomeKind.INSTRUCTIONS, seed)) is None:
        return
    a, out = pair
    dt, n = 1 / 240, 720

    def table(g):
        return force_table(g, dt, n, BOUNDS.t_end, BOUNDS.max_force)

    assert np.allclose(table(out), table(a), atol=1e-12)


@settings(max_examples=60)
@given(st.data(), seeds)
def test_splitting_a_control_point_adds_a_neighbour_on_the_line_to_the_next_point(data, seed):
    if (pair := _split(data, GenomeKind.SPLINE, seed)) is None:
        return
    a, out = pair
    old = {(int(j), float(t), float(v)) for j, (t, v) in zip(a.joints, a.values, strict=True)}
    new = [(int(j), float(t), float(v)) for j, (t, v) in zip(out.joints, out.values, strict=True)]
    added = [p for p in new if p not in old]
    assert len(added) <= 1  # none if it landed exactly on an existing point
    if added:  # from some point of its joint at or before it, on the line to that point's next one
        j, t, v = added[0]

        def on_line(t0, v0):  # to the next point (any of them if several share its time)
            later = [(tt, vv) for jj, tt, vv in old if jj == j and tt > t0]
            first = min((tt for tt, _ in later), default=None)
            ends = [(tt, vv) for tt, vv in later if tt == first] or [(BOUNDS.t_end, 0.0)]
            for t1, v1 in ends:
                # a segment too short for its times to tell where on it the point is (a point at or
                # within rounding of t_end): anywhere on it in value
                if t1 - t0 < 1e-9:
                    if t0 <= t <= t1 and min(v0, v1) - 1e-9 <= v <= max(v0, v1) + 1e-9:
                        return True
                    continue
                u = (t - t0) / (t1 - t0)
                if t0 <= t <= t1 and abs(v - (v0 + u * (v1 - v0))) < 1e-9:
                    return True
            return False

        assert any(on_line(t0, v0) for jj, t0, v0 in old if jj == j and t0 <= t)


@given(st.data(), seeds)
def test_relative_steps_are_a_share_of_each_elements_range_and_move_joints_to_another(data, seed):
    r = Ranges.of(GenomeKind.INSTRUCTIONS, BOUNDS)
    a = data.draw(genomes(GenomeKind.INSTRUCTIONS))
    if len(a) == 0:
        return
    rng = np.random.default_rng(seed)
    for _ in range(20):
        out = micro_mutation(a, r, rng, 1e-3, relative=True)
        validate(out, BOUNDS)
        moved = out.joints != a.joints
        if moved.any():  # a joint element: another joint, never the same one
            assert moved.sum() == 1
            continue
        delta = np.abs(out.values - a.values)
        span = r.hi[a.joints] - r.lo[a.joints]
        assert np.all(delta <= 6e-3 * span + 1e-12)  # six sigma of 0.1 % of the range


def test_inserted_genes_keep_their_force_within_the_share_given():
    r = Ranges.of(GenomeKind.INSTRUCTIONS, BOUNDS)
    rng = np.random.default_rng(3)
    empty = instruction_genome([])  # an empty genome always grows: each call inserts one gene
    genes = [macro_mutation(empty, r, rng, init_force=0.1) for _ in range(200)]
    joints = np.array([g.joints[0] for g in genes])
    forces = np.array([g.values[0, 2] for g in genes])
    limit = np.asarray(BOUNDS.max_force)[joints]
    assert np.all(np.abs(forces) <= 0.1 * limit + 1e-12)
    assert np.abs(forces / limit).max() > 0.08  # spread over the share, not squeezed to zero


def test_splitting_the_last_control_point_at_t_end_stays_there_between_it_and_the_pinned_zero():
    """CI found this one: a point at t_end has no room after it; its new neighbour sits at t_end too,
    valued between it and the curve's fixed zero there."""
    from coordinator.operators import split_gene
    from farm.genome import Genome

    r = Ranges.of(GenomeKind.SPLINE, BOUNDS)
    last = Genome.from_arrays(GenomeKind.SPLINE, [0], [[BOUNDS.t_end, 1.0]])
    out = split_gene(last, r, np.random.default_rng(0))
    validate(out, BOUNDS)
    assert len(out) == 2 and np.all(out.values[:, 0] == BOUNDS.t_end)
    assert 0.0 <= out.values[1, 1] <= 1.0
