"""Premature termination (seed paper, section 4.1) with scores that stay comparable.

A run can stop before t_end for two reasons:

- **channel**: the paper's fitness channel; at a checked step the TCP was farther than ``width`` from
  x_s(t). The run's fitness is then an *estimate* (docs/fitness.md, exit penalties), and it depends on
  the width: a narrower channel cuts the same genome earlier and charges it less.
- **bound**: the squared error summed so far passed a level sent with the task (the queue's worst
  score, say). The error sum only grows, so the complete fitness is above the level: the run is
  truly worse than it, and its error so far is an exact *lower bound*.

An :class:`ErrorProfile` keeps what a run tells about its genome: the error summed over the steps it
simulated and, at the checked steps where the distance to x_s exceeded every earlier checked distance
(the running-maximum *records*), the step, the squared distance and the error summed through it. That
is enough to compute, exactly and without simulating again, the score the genome would have got under
any channel at least as narrow as the one it ran in: the run would have left that channel at the first
record beyond it. So the engine scores every queue member at one common width, the narrowest any
member was cut at (``ErrorProfile.covers``), and an adaptive channel cannot bias the ranking.
"""

from __future__ import annotations

import bisect
import itertools
import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt

from farm.frozen import direct_init

FloatArray = npt.NDArray[np.float64]


class ExitPenalty(StrEnum):
    """How a prematurely terminated evaluation is scored over the steps it did not simulate."""

    HOLD = "hold"  # each remaining step costs the squared distance at the moment the TCP left
    CHANNEL = "channel"  # each remaining step costs the channel width squared


class Cut(StrEnum):
    """Why a run ended."""

    COMPLETE = "complete"  # all N steps simulated
    CHANNEL = "channel"  # left the fitness channel at a checked step
    BOUND = "bound"  # the error sum passed the task's bound


@direct_init
@dataclass(frozen=True)
class ErrorProfile:
    """What one run tells about a genome's error, in squared metres (see the module docstring)."""

    n_steps: int  # N, the steps of a complete run
    steps: int  # steps simulated
    error: float  # squared error summed over the simulated steps (sequentially, step by step)
    cut: Cut
    width: float  # channel width in force (inf: the channel was not checked)
    bound: float  # error level the run was stopped above (inf: none)
    # Tuples, not arrays: the engine scores profiles one at a time, and bisect on a tuple is ten times
    # faster than numpy's searchsorted on a small array.
    record_steps: tuple[int, ...]  # 0-based checked steps whose distance exceeded every earlier checked one
    record_d2: tuple[float, ...]  # squared distance at those steps (strictly increasing)
    record_error: tuple[float, ...]  # error summed through those steps

    @property
    def complete(self) -> bool:
        return self.cut is Cut.COMPLETE

    def covers(self, width: float) -> bool:
        """Whether :meth:`score` at ``width`` is what a run under that channel would have scored:
        any width for a run that was not cut by a channel, at most its own width for one that was."""
        return self.cut is not Cut.CHANNEL or width <= self.width

    def score(self, width: float, penalty: ExitPenalty) -> float:
        """The fitness under a channel of ``width`` (``inf``: no channel), charging each step after the
        exit as ``penalty`` says; exact where :meth:`covers`. For a run cut by the bound that stayed
        inside the channel, its error so far: a lower bound, and above the bound."""
        w2 = width * width
        i = bisect.bisect_right(self.record_d2, w2)  # the first record outside
        if i == len(self.record_d2):
            return self.error
        per_step = self.record_d2[i] if penalty is ExitPenalty.HOLD else w2
        return self.record_error[i] + (self.n_steps - self.record_steps[i] - 1) * per_step


def profile_of(
    errors: FloatArray,
    n_steps: int,
    cut: Cut,
    width: float,
    bound: float,
    check_every: int,
) -> ErrorProfile:
    """The profile of a run from its per-step squared errors (``check_every`` 0: no channel checks)."""
    steps = len(errors)
    cumulative = np.cumsum(errors)  # sequential sums: the same numbers as the run's own running sum
    error = float(cumulative[-1]) if steps else 0.0
    if check_every <= 0 or steps < check_every:
        return ErrorProfile(n_steps, steps, error, cut, width, bound, (), (), ())
    checked = np.arange(check_every - 1, steps, check_every)
    d2 = errors[checked]
    before = np.maximum.accumulate(d2)
    is_record = np.empty(len(d2), dtype=bool)
    is_record[0] = True
    np.greater(d2[1:], before[:-1], out=is_record[1:])
    at = checked[is_record]
    return ErrorProfile(
        n_steps,
        steps,
        error,
        cut,
        width,
        bound,
        tuple(at.tolist()),
        tuple(d2[is_record].tolist()),
        tuple(cumulative[at].tolist()),
    )


def complete_profile(
    error: float, n_steps: int, width: float = math.inf, bound: float = math.inf
) -> ErrorProfile:
    """A complete run known only by its fitness, with no channel records (stand-in evaluators)."""
    return ErrorProfile(n_steps, n_steps, error, Cut.COMPLETE, width, bound, (), (), ())


class ProfileError(ValueError):
    """A profile that cannot come from a real run; the message says what is wrong."""


def check_answers(
    p: ErrorProfile, width: float, bound: float, complete: bool, channel_enabled: bool
) -> ErrorProfile:
    """``p`` unchanged if it is the result of the request it answers (that channel, that bound, a
    complete run for a complete request), else :class:`ProfileError`."""
    if complete:
        if p.cut is not Cut.COMPLETE or p.width != math.inf or p.bound != math.inf:
            raise ProfileError("a complete request needs a complete run without channel or bound")
        return p
    expected = width if channel_enabled else math.inf
    if p.width != expected or p.bound != bound:
        raise ProfileError(
            f"the run had width {p.width!r} and bound {p.bound!r}; the request had {expected!r} and {bound!r}"
        )
    return p


def check_profile(
    p: ErrorProfile, n_steps: int, check_every: int | None = None, signed: bool = False
) -> ErrorProfile:
    """``p`` unchanged if it is internally consistent and fits a task of ``n_steps`` whose channel is
    checked every ``check_every`` steps (0: no channel; None: not known here), else
    :class:`ProfileError` (profiles arrive from the bus). ``signed``: the task's score may be negative
    (a walk's); such a score is final, so its profile is a complete run without records, whose
    ``steps`` say how far the shortest walk went (fewer than ``n_steps``: a robot fell)."""
    if signed:
        records = p.record_steps or p.record_d2 or p.record_error
        if p.n_steps != n_steps or not 1 <= p.steps <= n_steps or p.cut is not Cut.COMPLETE or records:
            raise ProfileError(
                f"a walk's profile is a final score of at most {n_steps} steps, without records"
            )
        if not math.isfinite(p.error) or p.width != math.inf or p.bound != math.inf:
            raise ProfileError(f"score = {p.error!r} must be finite, with no channel and no bound")
        return p
    if p.n_steps != n_steps:
        raise ProfileError(f"profile is for {p.n_steps} steps, the task has {n_steps}")
    if not 1 <= p.steps <= n_steps:
        raise ProfileError(f"steps = {p.steps} is outside [1, {n_steps}]")
    if not (math.isfinite(p.error) and p.error >= 0):
        raise ProfileError(f"error = {p.error!r} is not a finite non-negative number")
    if math.isnan(p.width) or p.width <= 0 or math.isnan(p.bound) or p.bound < 0:
        raise ProfileError(f"width = {p.width!r} and bound = {p.bound!r} must be positive numbers")
    # Pure Python on the tuples: records are a handful of entries, and numpy's per-call overhead on
    # arrays that small made this check 20 µs of every result the coordinator tells.
    k, d2, e = p.record_steps, p.record_d2, p.record_error
    if not len(k) == len(d2) == len(e):
        raise ProfileError("the record columns have different lengths")
    if k:
        if k[0] < 0 or k[-1] >= p.steps or any(a >= b for a, b in itertools.pairwise(k)):
            raise ProfileError("record steps must increase strictly within the simulated steps")
        finite = all(map(math.isfinite, d2)) and all(map(math.isfinite, e))
        if not finite or d2[0] < 0 or any(a >= b for a, b in itertools.pairwise(d2)):
            raise ProfileError("record distances must be finite and increase strictly")
        if e[0] < 0 or any(a > b for a, b in itertools.pairwise(e)) or e[-1] > p.error:
            raise ProfileError("record error sums must grow and stay within the run's error")
    if check_every is not None and k and (check_every == 0 or any((s + 1) % check_every for s in k)):
        raise ProfileError(f"records lie off the task's checked steps (every {check_every})")
    if p.cut is Cut.COMPLETE and p.steps != n_steps:
        raise ProfileError(f"a complete run simulates all {n_steps} steps, not {p.steps}")
    if p.cut is Cut.COMPLETE and p.error > p.bound:
        raise ProfileError(f"a complete run's error {p.error!r} is above its bound {p.bound!r}")
    if p.cut is not Cut.CHANNEL and len(k) and d2[-1] > p.width * p.width:
        raise ProfileError("a run not cut by its channel has a record outside it")
    if p.cut is Cut.CHANNEL and len(k) and e[-1] != p.error:
        raise ProfileError("a run cut by the channel ends on its last record, so their error sums agree")
    if p.cut is Cut.CHANNEL and (not len(k) or k[-1] != p.steps - 1 or d2[-1] <= p.width * p.width):
        raise ProfileError("a run cut by the channel ends on a record outside its channel")
    if p.cut is Cut.BOUND and not p.error > p.bound:
        raise ProfileError(f"a run cut by the bound must end above it: error {p.error!r}, bound {p.bound!r}")
    return p
