"""Verification: results that matter are evaluated again by other workers before the engine sees them
(issue 11). Pure bookkeeping and judgement; the coordinator dispatches, this decides.

- **What is checked.** Every result that would be a new best (a complete run below the best so far),
  and a random sample of the others (``[farm] verify_fraction``, 2 % by default). A checked result is
  held: the engine is told only once a second worker, with its own task and token, has agreed. A
  generational optimiser's samples are the exception: told at once and audited after, since a held
  one holds up its whole generation (coordinator/checks.py, docs/protocol.md).
- **Agreement.** The simulation is a deterministic function of (task, genome, seed) on one platform,
  so two honest answers have the same cut, the same steps and errors within ``verify_tolerance``
  (relative). Two agreeing answers from distinct workers settle it; when the first two disagree a
  third worker breaks the tie, so that one lying checker cannot frame an honest worker.
- **Liars.** A worker whose answer disagrees with the agreed one is *convicted* when it runs on the same
  platform as an agreeing worker (its answer cannot be a legitimate difference): the coordinator drops
  its results, re-dispatches them and quarantines it. On a different platform (OS, CPU, Python,
  PyBullet or NumPy version) the disagreement is counted as a platform difference and logged with both
  platforms, and its answer dropped, but nobody is punished: each result records its platform so
  that an analyst can tell the two apart.
- **No other worker.** Checkers are workers in good standing (not quarantined, not on probation:
  a worker that lets its tasks expire must not hold checks up). A sampled result is not held while no
  such other worker is there (a one-worker farm cannot check itself; counted as unverified). A check that
  no other worker answered within its time is settled without it once nobody else is there to ask
  (checkers that let it expire are quarantined by then): one answer is accepted unverified; two that
  disagree flag the first (the spec's rule).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from farm.termination import ErrorProfile


@dataclass(frozen=True)
class Answer:
    worker: str
    platform: str
    profile: ErrorProfile
    payload: object  # what the coordinator needs to tell it on (the wire result)


class Outcome(Enum):
    WAIT = "wait"  # another worker must answer
    AGREED = "agreed"  # two distinct workers agree: tell the engine the agreed answer
    FAILED = "failed"  # no two of three agree, or two disagree and nobody else came: evaluate afresh
    UNVERIFIED = "unverified"  # one answer and nobody else came: accepted as it is


@dataclass
class Check:
    eval_id: int
    reason: str  # "best" or "sample"
    opened: float  # when the first answer was held (a check that waits too long is settled without)
    answers: list[Answer] = field(default_factory=list)
    waiting: bool = True  # queued for a checker; False while a checker has it
    declined: set[str] = field(default_factory=set)  # workers that refused it: not asked again

    def answered_by(self, worker: str) -> bool:
        return worker in self.declined or any(a.worker == worker for a in self.answers)


@dataclass(frozen=True)
class Judgement:
    outcome: Outcome
    accepted: Answer | None = None  # AGREED or UNVERIFIED: the answer the engine is told
    convicted: tuple[Answer, ...] = ()  # disagreed on the platform of an agreeing worker
    platform_differences: tuple[Answer, ...] = ()  # disagreed from another platform: not punished


def agree(a: ErrorProfile, b: ErrorProfile, tolerance: float) -> bool:
    """Whether two runs of the same task are the same run, within ``tolerance`` (relative)."""
    return (
        a.cut is b.cut
        and a.steps == b.steps
        and math.isclose(a.error, b.error, rel_tol=tolerance, abs_tol=0.0)
    )


class Verifier:
    def __init__(self, fraction: float, bests: bool, tolerance: float, seed: int) -> None:
        self.fraction = fraction
        self.bests = bests
        self.tolerance = tolerance
        self.rng = np.random.default_rng(seed)

    @property
    def enabled(self) -> bool:
        return self.fraction > 0 or self.bests

    def wants(self, profile: ErrorProfile, best_so_far: float) -> str | None:
        """Why this first answer is to be checked ("best", "sample"), or None."""
        if self.bests and profile.complete and profile.error < best_so_far:
            return "best"
        if self.fraction > 0 and self.rng.random() < self.fraction:
            return "sample"
        return None

    def judge(self, check: Check, timed_out: bool = False, alone: bool = False) -> Judgement:
        """What the answers so far settle; ``timed_out``: no other worker answered in time, and
        ``alone``: no other worker is there to ask (only then is a lone answer taken unverified)."""
        answers = check.answers
        for i, a in enumerate(answers):
            peers = [b for b in answers[i + 1 :] if agree(a.profile, b.profile, self.tolerance)]
            if peers:
                agreeing = [a, *peers]
                platforms = {x.platform for x in agreeing}
                others = [x for x in answers if x not in agreeing]
                convicted = tuple(x for x in others if x.platform in platforms)
                differ = tuple(x for x in others if x.platform not in platforms)
                return Judgement(Outcome.AGREED, a, convicted, differ)
        if len(answers) >= 3:  # three workers, three different runs: trust none of them
            return Judgement(Outcome.FAILED, None, *self._flag_first(answers))
        if not timed_out:
            return Judgement(Outcome.WAIT)
        if len(answers) == 1:  # with others there, it waits for them (their expiries quarantine them)
            return Judgement(Outcome.UNVERIFIED, answers[0]) if alone else Judgement(Outcome.WAIT)
        return Judgement(Outcome.FAILED, None, *self._flag_first(answers))

    @staticmethod
    def _flag_first(answers: list[Answer]) -> tuple[tuple[Answer, ...], tuple[Answer, ...]]:
        """(convicted, platform differences) when nothing else decides: the first worker is flagged;
        on another platform than every other answer its run may differ legitimately."""
        first = answers[0]
        if any(b.platform == first.platform for b in answers[1:]):
            return (first,), ()
        return (), (first,)
