import math

import numpy as np
import pytest
from strategies import LEG_KINDS

from farm.genome import (
    GeneBounds,
    GenomeError,
    Instruction,
    instruction_genome,
    random_genome,
    spline_genome,
    validate,
)

BOUNDS = GeneBounds(n_joints=3, t_end=3.0, max_force=(3.0, 2.0, 1.0), max_genes=5)


def test_valid_genomes_pass_unchanged():
    g = instruction_genome([(0, 0.0, 3.0, 3.0), (2, 1.5, 0.0, -1.0)])
    assert validate(g, BOUNDS) is g
    assert list(g.genes())[1] == Instruction(2, 1.5, 0.0, -1.0)
    s = spline_genome([(1, 3.0, -2.0)])
    assert validate(s, BOUNDS) is s


@pytest.mark.parametrize(
    ("genes", "message"),
    [
        ([(0, -0.1, 1.0, 0.0)], "instruction 0: start = -0.1 is outside [0, 3]"),
        ([(0, 0.0, 3.5, 0.0)], "instruction 0: duration = 3.5 is outside [0, 3]"),
        ([(0, 0.0, 1.0, 0.0), (2, 0.0, 1.0, 1.5)], "instruction 1: force = 1.5 is outside [-1, 1] (joint 2)"),
        ([(0, math.nan, 1.0, 0.0)], "instruction 0: start = nan is outside [0, 3]"),
        ([(0, 0.0, math.inf, 0.0)], "instruction 0: duration = inf is outside [0, 3]"),
        ([(3, 0.0, 1.0, 0.0)], "instruction 0: joint = 3 is unknown; allowed joints are integers in [0, 2]"),
        ([(-1, 0.0, 1.0, 0.0)], "instruction 0: joint = -1 is unknown"),
        ([(0, 0.0, 1.0, 0.0)] * 6, "genome has 6 instructions, more than the allowed maximum of 5"),
    ],
)
def test_invalid_instruction_genomes_name_field_and_range(genes, message):
    with pytest.raises(
        GenomeError, match="^" + message.replace("[", r"\[").replace("(", r"\(").replace(")", r"\)")
    ):
        validate(instruction_genome(genes), BOUNDS)


def test_invalid_spline_names_control_point():
    with pytest.raises(GenomeError, match=r"control point 0: value = -2.5 is outside \[-2, 2\] \(joint 1\)"):
        validate(spline_genome([(1, 1.0, -2.5)]), BOUNDS)
    with pytest.raises(GenomeError, match=r"control point 0: time = 4.0 is outside \[0, 3\]"):
        validate(spline_genome([(1, 4.0, 0.0)]), BOUNDS)


def test_genomes_are_immutable_and_compare_by_value():
    g = instruction_genome([(0, 0.0, 1.0, 0.5)])
    with pytest.raises(ValueError):
        g.values[0, 0] = 1.0
    assert g == instruction_genome([(0, 0.0, 1.0, 0.5)])
    assert g != instruction_genome([(0, 0.0, 1.0, 0.25)])
    assert hash(g) == hash(instruction_genome([(0, 0.0, 1.0, 0.5)]))


@pytest.mark.parametrize("kind", LEG_KINDS)
def test_random_genomes_are_valid_and_seeded(kind):
    big = GeneBounds(3, 3.0, (3.0, 2.0, 1.0), max_genes=1000)
    a = random_genome(kind, big, 500, np.random.default_rng(7))
    assert validate(a, big) is a and len(a) == 500
    assert a == random_genome(kind, big, 500, np.random.default_rng(7))
    assert set(a.joints.tolist()) == {0, 1, 2}
