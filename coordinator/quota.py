"""How many tasks each worker may hold: what it has shown it needs, and nothing for a worker whose
tasks keep expiring (issue 11: a peer that asks for work and never answers must not starve the
honest workers). Pure bookkeeping; the coordinator tells it what happened and asks before it hands
out tasks.

- **Need.** A worker may hold ``2 x`` the results it returned in the last deadline window, plus a
  small start allowance: enough to keep a batching worker's pipeline full, never the whole queue.
- **Strikes.** Each deadline sweep that finds tasks of it expired is one strike, however many tasks
  (a worker that drops its buffer, leaving for another run, loses one batch, not eight lives); its
  allowance halves with every strike. An accepted result clears them.
- **Quarantine.** At ``STRIKES`` strikes it gets nothing for a while (5 s, doubling with every
  quarantine, at most 5 min). Afterwards it is on probation: one task at a time until it returns a
  result; a strike on probation sends it back to quarantine.
- **Convictions.** A worker whose answer a verification proved wrong is quarantined at once.
- **Newcomers share one pool.** Worker ids cost nothing to make, so a stranger could take the start
  allowance under a new id with every query. Workers that have not yet returned a result together
  hold at most ``newcomer_pool`` tasks; a worker that has is judged on its own record.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

START_ALLOWANCE = 8  # tasks a worker never seen to return anything may hold
STRIKES = 8  # sweeps with expired tasks since its last result that send a worker to quarantine
MAX_TRACKED = 10_000  # records kept before newcomers holding nothing are forgotten
FIRST_QUARANTINE = 5.0  # s; doubles with each quarantine of the same worker
MAX_QUARANTINE = 300.0


class Standing(Enum):
    GOOD = "alive"
    WARNED = "warned"  # strikes: its allowance is cut
    QUARANTINED = "quarantined"
    PROBATION = "probation"


@dataclass
class _Worker:
    holding: int = 0
    strikes: int = 0
    quarantines: int = 0
    until: float = 0.0  # no tasks before this time
    probation: bool = False
    proven: bool = False  # it has returned an accepted result
    window_start: float = 0.0
    this_window: int = 0  # results returned in the current window
    last_window: int = 0


class WorkerQuota:
    def __init__(self, window: float, newcomer_pool: int) -> None:
        self.window = window  # s: the deadline, the time a task may take
        self.newcomer_pool = newcomer_pool
        self._newcomers_holding = 0
        self._workers: dict[str, _Worker] = {}

    def _get(self, worker: str) -> _Worker:
        w = self._workers.get(worker)
        if w is None:
            if len(self._workers) >= MAX_TRACKED:
                self._forget_idle_newcomers()
            w = self._workers[worker] = _Worker()
        return w

    def _forget_idle_newcomers(self) -> None:
        self._workers = {k: w for k, w in self._workers.items() if w.proven or w.holding or w.quarantines}

    def _hold(self, w: _Worker, n: int) -> None:
        n = max(n, -w.holding)
        w.holding += n
        if not w.proven:
            self._newcomers_holding += n

    def _roll(self, w: _Worker, now: float) -> None:
        if now - w.window_start >= self.window:
            # a whole window without results counts as zero for the one before
            w.last_window = w.this_window if now - w.window_start < 2 * self.window else 0
            w.this_window = 0
            w.window_start = now

    def allowance(self, worker: str, now: float) -> int:
        """How many more tasks ``worker`` may be given now."""
        w = self._get(worker)
        if now < w.until:
            return 0
        if w.probation:
            return max(0, 1 - w.holding)
        self._roll(w, now)
        cap = (2 * max(w.this_window, w.last_window) + START_ALLOWANCE) >> w.strikes
        mine = max(0, max(1, cap) - w.holding)
        return mine if w.proven else min(mine, max(0, self.newcomer_pool - self._newcomers_holding))

    def dispatched(self, worker: str, n: int = 1) -> None:
        self._hold(self._get(worker), n)

    def returned(self, worker: str, now: float) -> None:
        """An accepted result from ``worker``: its strikes and probation end. (What it held is
        :meth:`released` by the coordinator, for whichever dispatch was current.)"""
        w = self._get(worker)
        if not w.proven:  # what it holds leaves the newcomers' pool
            self._newcomers_holding -= w.holding
            w.proven = True
        w.strikes = 0
        w.probation = False
        self._roll(w, now)
        w.this_window += 1

    def released(self, worker: str) -> None:
        """A task of ``worker`` that it no longer holds, with no fault of its own (answered, refused,
        or it left)."""
        self._hold(self._get(worker), -1)

    def expired(self, worker: str, now: float, tasks: int = 1) -> float | None:
        """``tasks`` of ``worker`` missed their deadline (one strike); the quarantine's length if this
        starts one."""
        w = self._get(worker)
        self._hold(w, -tasks)
        w.strikes += 1
        if now < w.until or (not w.probation and w.strikes < STRIKES):
            return None
        length = min(MAX_QUARANTINE, FIRST_QUARANTINE * 2**w.quarantines)
        w.quarantines += 1
        w.until = now + length
        w.strikes = 0
        w.probation = True
        return length

    def convicted(self, worker: str, now: float) -> float:
        """``worker`` answered a verified task wrongly (coordinator/verify.py): quarantine now, for the
        length its next quarantine would have; the coordinator takes back what it held."""
        w = self._get(worker)
        length = min(MAX_QUARANTINE, FIRST_QUARANTINE * 2**w.quarantines)
        w.quarantines += 1
        w.until = max(w.until, now + length)
        w.strikes = 0
        w.probation = True
        return length

    def standing(self, worker: str, now: float) -> Standing:
        w = self._workers.get(worker)
        if w is None:
            return Standing.GOOD
        if now < w.until:
            return Standing.QUARANTINED
        if w.probation:
            return Standing.PROBATION
        return Standing.WARNED if w.strikes else Standing.GOOD

    def quarantines(self, worker: str) -> int:
        w = self._workers.get(worker)
        return w.quarantines if w is not None else 0

    def holding(self, worker: str) -> int:
        w = self._workers.get(worker)
        return w.holding if w is not None else 0
