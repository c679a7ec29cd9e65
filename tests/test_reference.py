import dataclasses

from farm.genome import instruction_genome
from farm.task import ChannelSpec, EvalTask
from sim import evaluate
from sim.reference import inverse_dynamics_genome

OPEN = dataclasses.replace(EvalTask(), channel=ChannelSpec(enabled=False))


def test_default_task_can_be_met_far_better_than_doing_nothing():
    idle = evaluate(OPEN, instruction_genome([])).fitness
    reference = evaluate(OPEN, inverse_dynamics_genome(OPEN)).fitness
    assert 15 < idle < 18
    assert reference < idle / 10
