"""The PyBullet worlds a process keeps: building one takes milliseconds, restoring its saved state
microseconds. Both task kinds cache theirs here (sim/evaluate.py, sim/walk.py); a run on a cached
world gives what a run on a new one gives, since every run restores the saved state first."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Generic, Protocol, TypeVar


class _World(Protocol):
    def close(self) -> None: ...


K = TypeVar("K", bound=Hashable)
W = TypeVar("W", bound=_World)


class WorldCache(Generic[K, W]):
    """The ``size`` worlds used last, by key; the one used longest ago is closed to make room."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._worlds: OrderedDict[K, W] = OrderedDict()

    def get(self, key: K, build: Callable[[], W], keep: int = 0) -> W:
        """The world of ``key``, built if it is not kept; at least ``keep`` worlds stay (the robots
        of one walk in progress must not evict each other)."""
        world = self._worlds.get(key)
        if world is None:
            world = build()
            self._worlds[key] = world
            if len(self._worlds) > max(self.size, keep):
                self._worlds.popitem(last=False)[1].close()
        else:
            self._worlds.move_to_end(key)
        return world

    def discard(self, key: K) -> None:
        """Close the world of ``key``: after a diverged run its solver keeps non-finite state that
        restoreState does not reset, and later runs on it would differ (the next get builds anew)."""
        world = self._worlds.pop(key, None)
        if world is not None:
            world.close()
