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
