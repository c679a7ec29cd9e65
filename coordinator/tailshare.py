"""Sharing out a short supply of tasks so that the workers finish it together (pure bookkeeping).

A generational optimiser (CMA-ES) hands out a generation and can sample the next only once all of it
is told. A worker that takes the generation's last batch alone keeps every other worker waiting for
it: in a model of `make demo` (52 candidates, two workers taking batches of 13; benchmarks/tailshare.py)
the first worker to run dry waits 5 ms a generation for the other, a tenth of a generation.

So a worker asking for a batch gets no more than what brings it to the workers' common finish of what
is left (with equal workers that binds only at a generation's end; a slow worker is held to its part
all through). A worker's work in hand is known in time, not in tasks: at each of its queries it says how
many tasks it still holds, and its pace (seconds a task, its own: a slow machine gets less) is
measured from the results it returned while it never ran dry. Tasks given since are added at that
pace. A count of tasks dispatched and not answered would be wrong by a whole batch: results ride on
the next query, so a worker that has simulated its batch still holds all of it in the books.

A worker held to its part has the generation's work for it in hand: what is left is the others'.
It is told to gather (``gave_part``; docs/protocol.md, "A generation's end"), and asks again only once
it has simulated all of it, with every result in one request, instead of at its low water for a reply
with nothing in it. A worker told to gather asks the moment it runs dry, so the interval up to that
request measures its pace too (when it carries enough results that the round trip in it counts for
little): from the reply that gave it work (a query held until there was work waited before that, not
after), or from its last query if it still held tasks then.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass

PACE_WEIGHT = 0.2  # the weight of each new measurement in a worker's running pace
WATER_FILL_WORKERS = 64  # beyond this many workers the share is the even part of what is left
MAX_TRACKED = 10_000  # workers kept (the oldest go first): ids cost a stranger nothing to make
# a gathered request measures a pace when it carries this many results or its interval is this long:
# the interval holds a reply's way there and the request's way back, which a few short tasks would
# count as simulation (3.3 ms a task for 4 where a batch of 20 took 1.8 in `make demo`, and that
# worker's share of the next generation shrank), while a slow worker's few long ones measure it well
MIN_GATHERED = 8
MIN_GATHERED_SECONDS = 0.05
LEFTOVER_TASKS = 3  # a busy worker's extra round trip for a task left over, in tasks' time, with that task


@dataclass
class _Pace:
    last_query: float  # when its last query arrived
    busy_until: float  # when it is expected to have simulated what it holds
    per_task: float  # s a task, measured; 0 before the first measurement
    busy_at_query: bool = False  # it still held tasks at its last query
    given_at: float = -1.0  # when it was last given tasks (a held query's reply comes after the query)
    part_given: bool = False  # its last share was its part of the generation: nothing more is coming
    gathering: bool = False  # its last reply told it to gather: it asks the moment it runs dry
    given_since: int = 0  # tasks given since its last query


class TailShare:
    def __init__(self) -> None:
        self._workers: dict[str, _Pace] = {}

    def per_task(self, worker: str, fallback: float) -> float:
        p = self._workers.get(worker)
        return p.per_task if p is not None and p.per_task > 0 else max(fallback, 1e-6)

    def queried(self, worker: str, now: float, buffered: int, results: int, fallback: float) -> None:
        """A query of ``worker``: it holds ``buffered`` tasks not yet simulated and returns ``results``
        done since its last query (the coordinator counts only simulations of tasks given to it). Its
        pace is measured when it still holds tasks: then it was simulating all the time in between
        (a worker that ran dry also waited); or, gathering, up to its dry request; and a worker dry at
        its last query and given tasks since may lower a pace too high (below)."""
        p = self._workers.get(worker)
        if p is None:
            p = self._add(worker, now)
        else:
            # busy from the reply that gave it work, or all along if it held tasks at its last query
            since = p.given_at if p.given_at >= p.last_query else p.last_query if p.busy_at_query else now
            enough = results >= MIN_GATHERED or (results > 0 and now - since >= MIN_GATHERED_SECONDS)
            measurable = results > 0 if buffered > 0 else p.gathering and enough
            known = p.per_task
            if measurable and now > since:
                measured = (now - since) / results
                p.per_task = measured if known <= 0 else known + (measured - known) * PACE_WEIGHT
            elif 0 < results <= p.given_since and not p.busy_at_query and known > 0 and now > since:
                # Dry at its last query and given tasks since: every one of these results was simulated
                # after that reply left, so the interval holds their simulations and a round trip
                # besides, and over-estimates the pace. One below the estimate proves it too high: it is
                # taken, halving the estimate at most (a task's time varies). Else a worker held to a
                # task or two a generation by a first measurement that held its start-up (240 ms a task
                # for 1.4) never shows it is faster: one that joined a CMA-ES farm late did 2 % of the
                # evaluations, not half.
                measured = (now - since) / results
                if measured < known:
                    p.per_task = max(measured, known / 2)
        p.last_query = now
        p.busy_at_query = buffered > 0
        p.given_since = 0
        p.part_given = False  # until this query's share says so
        p.busy_until = now + buffered * self.per_task(worker, fallback)

    def given(self, worker: str, n: int, now: float, fallback: float) -> None:
        p = self._workers.get(worker) or self._add(worker, now)
        p.busy_until = max(now, p.busy_until) + n * self.per_task(worker, fallback)
        p.given_at = now
        p.given_since += n

    def replied(self, worker: str, gather: bool) -> None:
        """``worker``'s reply told it to gather, or not."""
        p = self._workers.get(worker)
        if p is not None:
            p.gathering = gather

    def gave_part(self, worker: str) -> bool:
        """Whether ``worker``'s last share was its part of the generation: it asked for more than what
        brings it to the workers' common finish, so the rest of the generation is the others'."""
        p = self._workers.get(worker)
        return p is not None and p.part_given

    def _add(self, worker: str, now: float) -> _Pace:
        while len(self._workers) >= MAX_TRACKED:
            del self._workers[next(iter(self._workers))]
        p = self._workers[worker] = _Pace(now, now, 0.0)
        return p

    def forget(self, worker: str) -> None:
        self._workers.pop(worker, None)

    def share(
        self, worker: str, want: int, left: int, workers: Collection[str], now: float, fallback: float
    ) -> int:
        """How many of the ``left`` tasks of a generation ``worker`` (asking for ``want``) gets: its
        part of a common finish of ``workers`` (the live ones), the time T at which, each at its own
        pace, they have simulated what they hold and the ``left`` tasks. A worker already busy past T
        gets none now (it asks again before it runs dry); one with less than a task in hand gets one
        at least, so that it never idles while there is work. Past ``WATER_FILL_WORKERS`` workers a
        sum over them all per query costs too much: each gets its even part of what is left.
        ``fallback``: s a task for a worker whose pace is not measured yet. Less than ``want`` is
        its part of the generation (``gave_part``)."""
        n = self._share(worker, want, left, workers, now, fallback)
        p = self._workers.get(worker)
        if p is not None:
            p.part_given = n < want
        return n

    def _share(
        self, worker: str, want: int, left: int, workers: Collection[str], now: float, fallback: float
    ) -> int:
        n_workers = len(workers)
        if n_workers < 2:
            return want
        mine = self._in_hand(worker, now)
        pace = self.per_task(worker, fallback)
        at_least = 1 if mine < pace else 0
        if left < n_workers:  # a task each at most
            return min(want, at_least)
        if n_workers > WATER_FILL_WORKERS:
            return max(at_least, min(want, -(-left // n_workers)))
        rate = hand = 0.0  # tasks a second of all of them; their work in hand, in tasks
        others_free = math.inf  # when the first of the others runs dry
        for w in workers:
            p = self.per_task(w, fallback)
            rate += 1.0 / p
            in_hand = self._in_hand(w, now)
            hand += in_hand / p
            if w != worker:
                others_free = min(others_free, in_hand)
        finish = (left + hand) / rate
        n = max(at_least, min(want, left, round((finish - mine) / pace)))
        # what rounding left over, while the others are busy: whoever took it next would ask for it
        # only after its own batch, and then wait for the reply (in `make demo` a leftover task came
        # back 4-5 ms after its taker's batch, about three tasks' time)
        leftover = 0 < left - n < n_workers and left <= want and others_free > 0
        if leftover and mine + left * pace <= others_free + LEFTOVER_TASKS * pace:
            n = left
        return n

    def _in_hand(self, worker: str, now: float) -> float:
        p = self._workers.get(worker)
        return max(0.0, p.busy_until - now) if p is not None else 0.0
