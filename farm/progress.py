"""What the coordinator shows while it runs: a live panel on a terminal, lines otherwise."""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable

from rich.console import Console
from rich.live import Live
from rich.logging import RichHandler
from rich.table import Table

from coordinator.farm import Coordinator


class Progress:
    def __init__(self, quiet: bool = False, echo: Callable[[str], None] = print, line_every: float = 5.0):
        self.quiet = quiet
        self.echo = echo
        self.line_every = line_every
        self.live: Live | None = None
        self._last_line = 0.0
        self._last = (0.0, 0)
        self.rate = 0.0
        self._handlers: list[logging.Handler] = []
        if not quiet and sys.stdout.isatty():
            console = Console()
            self.live = Live(console=console, refresh_per_second=4, transient=False)
            # log lines must go through the live display, or they tear the panel apart
            root = logging.getLogger()
            self._handlers = [h for h in root.handlers if type(h) is logging.StreamHandler]
            for h in self._handlers:
                root.removeHandler(h)
            self._rich = RichHandler(console=console, show_path=False)
            root.addHandler(self._rich)
            self.live.start()

    def stop(self) -> None:
        if self.live is not None:
            self.live.stop()
            root = logging.getLogger()
            root.removeHandler(self._rich)
            for h in self._handlers:
                root.addHandler(h)

    def __call__(self, c: Coordinator) -> None:
        if self.quiet:
            return
        now = time.monotonic()
        evaluations = c.engine.stats.evaluations
        t, n = self._last
        if now - t >= 1.0:
            self.rate = (evaluations - n) / (now - t) if t else 0.0
            self._last = (now, evaluations)
        if self.live is not None:
            self.live.update(self.panel(c))
        elif now - self._last_line >= self.line_every:
            self._last_line = now
            self.echo(self.line(c))

    def rows(self, c: Coordinator) -> list[tuple[str, str]]:
        st, fs, eng = c.engine.stats, c.stats, c.engine
        told = max(1, st.results - st.reevaluations)
        rms = c.cfg.task.rms_mm(st.best_fitness) if st.best_fitness < float("inf") else float("nan")
        level = eng.bound_level()
        return [
            ("run", c.run_id),
            ("tournaments", f"{st.tournaments} / {c.cfg.engine.max_tournaments}"),
            ("evaluations", f"{st.evaluations}  ({self.rate:.0f}/s)"),
            ("cache hits", f"{st.cache_hits}  ({st.cache_hits / max(1, st.results):.0%} of results)"),
            ("best fitness", f"{st.best_fitness:.6f}  ({rms:.1f} mm RMS)"),
            ("median score", f"{c.median_fitness():.6f}"),
            ("workers alive", str(len(fs.workers_alive))),
            ("in flight", str(c.in_flight)),
            ("re-dispatched", str(fs.redispatched)),
            ("duplicates", str(fs.duplicates)),
            (
                "terminated early",
                f"{st.terminated / told:.0%} by the channel, {st.bound_cuts / told:.0%} by the bound",
            ),
            ("steps / evaluation", f"{st.steps / max(1, st.evaluations):.0f} of {c.cfg.task.sim.n_steps}"),
            ("bound level", f"{level:.4f}" if level < float("inf") else "-"),
            ("bad messages", str(fs.bad_messages)),
        ]

    def panel(self, c: Coordinator) -> Table:
        table = Table(title="legfarm coordinator", show_header=False)
        for k, v in self.rows(c):
            table.add_row(k, v)
        return table

    def line(self, c: Coordinator) -> str:
        return "  ".join(f"{k} {v}" for k, v in self.rows(c)[1:])
