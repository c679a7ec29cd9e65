"""farm/frozen.py: the cheaper __init__ of the frozen dataclasses made per result gives the objects
the generated one gives, and they stay frozen."""

from __future__ import annotations

import dataclasses
import inspect
import math
import pickle

import numpy as np
import pytest

from coordinator.events import EvalRequest, Evaluated, TournamentDone
from farm.frozen import direct_init
from farm.genome import Genome, GenomeError, GenomeKind
from farm.termination import Cut, ErrorProfile
from farm.wire import WireResult, WireTask, WorkReply, WorkRequest

DIRECT = [
    EvalRequest,
    Evaluated,
    TournamentDone,
    ErrorProfile,
    WireTask,
    WireResult,
    WorkRequest,
    WorkReply,
    Genome,
]


@pytest.mark.parametrize("cls", DIRECT, ids=lambda c: c.__name__)
def test_the_signature_is_the_fields(cls: type) -> None:
    """Same parameters, order and defaults as dataclasses would generate."""
    params = list(inspect.signature(cls.__init__).parameters.values())[1:]
    fields = dataclasses.fields(cls)
    assert [p.name for p in params] == [f.name for f in fields]
    for p, f in zip(params, fields, strict=True):
        expected = inspect.Parameter.empty if f.default is dataclasses.MISSING else f.default
        assert p.default == expected or (p.default is expected)
        assert p.kind is inspect.Parameter.POSITIONAL_OR_KEYWORD


def _twins() -> tuple[type, type]:
    """The same frozen dataclass twice: as dataclasses makes it, and with direct_init."""

    def make() -> type:
        @dataclasses.dataclass(frozen=True)
        class Point:
            x: int
            y: float
            label: str = "p"
            weight: float = math.inf

            def __post_init__(self) -> None:
                if self.x < 0:
                    raise ValueError("x below zero")

        return Point

    return make(), direct_init(make())


def test_the_objects_are_those_of_the_generated_init() -> None:
    plain, direct = _twins()
    for args, kwargs in [
        ((1, 2.0), {}),
        ((1, 2.0, "q"), {}),
        ((1,), {"y": 3.0, "weight": 2.0}),
        ((), {"x": 0, "y": -0.0}),
    ]:
        a, b = plain(*args, **kwargs), direct(*args, **kwargs)
        assert vars(a) == vars(b)
        assert list(vars(a)) == list(vars(b))  # the fields in order too
        assert hash(dataclasses.astuple(a)) == hash(dataclasses.astuple(b))
        assert dataclasses.replace(b, x=7) == direct(7, *dataclasses.astuple(b)[1:])
    for bad_args, bad_kwargs in [((), {}), ((1, 2.0, "q", 1.0, 5), {}), ((1, 2.0), {"z": 1})]:
        with pytest.raises(TypeError):
            plain(*bad_args, **bad_kwargs)
        with pytest.raises(TypeError):
            direct(*bad_args, **bad_kwargs)
    with pytest.raises(ValueError, match="x below zero"):  # __post_init__ still runs
        direct(-1, 0.0)


def test_the_objects_stay_frozen_and_compare_and_pickle() -> None:
    profile = ErrorProfile(10, 10, 0.5, Cut.COMPLETE, math.inf, math.inf, (1,), (0.1,), (0.2,))
    with pytest.raises(dataclasses.FrozenInstanceError):
        profile.error = 0.0  # type: ignore[misc]
    again = ErrorProfile(10, 10, 0.5, Cut.COMPLETE, math.inf, math.inf, (1,), (0.1,), (0.2,))
    assert profile == again and hash(profile) == hash(again)
    assert pickle.loads(pickle.dumps(profile)) == profile
    genome = Genome(GenomeKind.INSTRUCTIONS, np.array([0], dtype=np.int64), np.zeros((1, 3)))
    req = EvalRequest(3, 1, genome, 0.05, False, 9)
    assert req.bound == math.inf  # the default
    assert req == EvalRequest(
        eval_id=3, individual=1, genome=genome, channel_width=0.05, complete=False, seed=9
    )
    with pytest.raises(dataclasses.FrozenInstanceError):
        req.seed = 1  # type: ignore[misc]
    with pytest.raises(GenomeError, match="do not match"):  # Genome's own check still runs
        Genome(GenomeKind.INSTRUCTIONS, np.array([0, 1], dtype=np.int64), np.zeros((1, 3)))


def test_what_it_refuses() -> None:
    @dataclasses.dataclass
    class Loose:
        x: int

    @dataclasses.dataclass(frozen=True)
    class Listy:
        x: list[int] = dataclasses.field(default_factory=list)

    @dataclasses.dataclass(frozen=True, slots=True)
    class Slotted:
        x: int

    for cls in (Loose, Listy, Slotted):
        with pytest.raises(TypeError, match="direct_init"):
            direct_init(cls)
