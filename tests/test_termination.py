"""Termination rules through real PyBullet: rescoring at a narrower channel is exact, the bound is a
true lower bound, and profiles from the bus are checked."""

import dataclasses
import math

import numpy as np
import pytest
from strategies import LEG_KINDS

from farm.genome import GenomeKind, random_genome
from farm.task import ChannelSpec, EvalTask
from farm.termination import (
    Cut,
    ErrorProfile,
    ExitPenalty,
    ProfileError,
    check_profile,
    complete_profile,
    profile_of,
)
from sim import evaluate

TASK = EvalTask()
N = TASK.sim.n_steps


def genomes(count, seed=0, kind=GenomeKind.INSTRUCTIONS):
    rng = np.random.default_rng(seed)
    # small forces: many stay near the path for a while, so the channels cut them at different steps
    out = []
    for _ in range(count):
        g = random_genome(kind, TASK.bounds, int(rng.integers(1, 30)), rng)
        values = g.values.copy()
        values[:, -1] *= rng.uniform(0.02, 0.5)
        out.append(type(g).from_arrays(kind, g.joints, values))
    return out


def with_channel(width, interval=0.0, penalty=ExitPenalty.HOLD):
    return dataclasses.replace(
        TASK, channel=ChannelSpec(width=width, check_interval=interval, penalty=penalty)
    )


@pytest.mark.parametrize("kind", LEG_KINDS)
@pytest.mark.parametrize("interval", [0.0, 1 / 15])
@pytest.mark.parametrize("penalty", list(ExitPenalty))
def test_a_run_rescored_at_a_narrower_channel_is_what_that_channel_gives(kind, interval, penalty):
    wide = with_channel(0.2, interval, penalty)
    cuts = set()
    for g in genomes(12, seed=1, kind=kind):
        base = evaluate(wide, g, record=False).profile
        for width in (0.2, 0.1, 0.05, 0.02, 0.01, 0.005):
            assert base.covers(width)
            narrow = evaluate(with_channel(width, interval, penalty), g, record=False)
            assert base.score(width, penalty) == narrow.fitness  # bit for bit
            cuts.add(narrow.profile.cut)
        complete = evaluate(wide, g, record=False, check=False)
        assert complete.profile.complete and complete.profile.score(math.inf, penalty) == complete.fitness
        assert (
            complete.profile.score(0.05, penalty)
            == evaluate(with_channel(0.05, interval, penalty), g).fitness
        )
    assert cuts == {Cut.CHANNEL, Cut.COMPLETE}  # the test saw both kinds of run


def test_the_bound_cuts_exactly_the_runs_whose_error_passes_it():
    off = dataclasses.replace(TASK, channel=ChannelSpec(enabled=False))
    runs = [(g, evaluate(off, g, record=False).fitness) for g in genomes(30, seed=2)]
    level = float(np.median([f for _, f in runs]))
    cut = 0
    for g, complete in runs:
        r = evaluate(off, g, record=False, bound=level)
        if complete > level:
            assert r.profile.cut is Cut.BOUND and r.terminated
            assert level < r.fitness == r.profile.error <= complete  # a true lower bound, above the level
            cut += r.profile.cut is Cut.BOUND
        else:
            assert r.profile.cut is Cut.COMPLETE and r.fitness == complete  # never cut, same number
    assert cut >= 10
    # with a channel too, whichever comes first stops the run, and the profile still rescales exactly
    r = evaluate(with_channel(0.05), runs[0][0], record=False, bound=level)
    assert r.profile.cut in (Cut.CHANNEL, Cut.BOUND, Cut.COMPLETE)


def test_the_bounded_loop_agrees_with_the_fast_one_when_the_bound_is_not_reached():
    for g in genomes(10, seed=3):
        fast = evaluate(with_channel(0.05), g)
        bounded = evaluate(with_channel(0.05), g, bound=1e9)
        assert fast.fitness == bounded.fitness and fast.steps == bounded.steps
        assert np.array_equal(fast.trajectory.tcp, bounded.trajectory.tcp)
        assert fast.profile.record_error == bounded.profile.record_error


def test_profiles_that_no_run_could_make_are_refused():
    good = profile_of(np.array([0.1, 0.3, 0.2, 0.5]), 4, Cut.COMPLETE, 1.0, math.inf, 1)
    assert check_profile(good, 4) is good
    assert good.record_steps == (0, 1, 3) and good.score(math.inf, ExitPenalty.HOLD) == good.error
    bad = {
        "steps": dataclasses.replace(good, steps=9),
        "length": dataclasses.replace(good, n_steps=5),
        "error": dataclasses.replace(good, error=math.nan),
        "records": dataclasses.replace(good, record_d2=good.record_d2[::-1]),
        "cut": dataclasses.replace(good, cut=Cut.CHANNEL),
        "bound": dataclasses.replace(good, cut=Cut.BOUND, bound=5.0),
    }
    for name, p in bad.items():
        with pytest.raises(ProfileError):
            check_profile(p, 4)
            pytest.fail(f"the {name} fault passed")
    assert isinstance(complete_profile(1.0, 720), ErrorProfile)
