"""A logger wrapper that says a repeated complaint at most once per interval, with a count."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable


class RateLimitedLog:
    def __init__(
        self, logger: logging.Logger, interval: float = 5.0, clock: Callable[[], float] = time.monotonic
    ):
        self.logger = logger
        self.interval = interval
        self.clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, key: str, msg: str, *args: object) -> None:
        self._say(logging.WARNING, key, msg, args, False)

    def exception(self, key: str, msg: str, *args: object) -> None:
        """An error with its traceback, at most once per interval and key."""
        self._say(logging.ERROR, key, msg, args, True)

    def _say(self, level: int, key: str, msg: str, args: tuple[object, ...], exc_info: bool) -> None:
        now = self.clock()
        last = self._last.get(key)
        if last is not None and now - last < self.interval:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        skipped = self._suppressed.pop(key, 0)
        self._last[key] = now
        suffix = f" ({skipped} more like this suppressed)" if skipped else ""
        self.logger.log(level, msg + suffix, *args, exc_info=exc_info)
