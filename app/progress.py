"""What the coordinator shows while it runs: a live panel on a terminal, a status line otherwise.

The panel: a progress bar with ETA (towards whichever limit ends the run first: tournaments,
evaluations or wall time), the run's numbers (evaluations per second, best in mm RMS, median, the
channel or bound in force, the share cut early, cache hits once there are any, evaluation time) and a
table of the workers (state, results, rate, in flight). Log lines go through the same console, above
the panel, so they never tear it.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from collections.abc import Callable

from rich.console import Console, Group
from rich.live import Live
from rich.logging import RichHandler
from rich.panel import Panel
from rich.progress_bar import ProgressBar
from rich.table import Table

from coordinator.coordinator import Coordinator

TITLE = "legfarm coordinator"


def run_progress(c: Coordinator, elapsed: float) -> tuple[float, str]:
    """(fraction done, what bounds the run) towards the nearest of the run's limits."""
    e, st = c.cfg.engine, c.engine.stats
    limits = [(st.tournaments / e.max_tournaments, "tournaments")]
    if e.max_evaluations > 0:
        limits.append((st.evaluations / e.max_evaluations, "evaluations"))
    if e.max_wall_time > 0:
        limits.append((elapsed / e.max_wall_time, "wall time"))
    fraction, what = max(limits)
    return min(1.0, fraction), what


def _clock(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "-"
    s = int(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class Progress:
    def __init__(
        self,
        quiet: bool = False,
        echo: Callable[[str], None] = print,
        line_every: float = 5.0,
        console: Console | None = None,
    ):
        self.quiet = quiet
        self.echo = echo
        self.line_every = line_every
        self.live: Live | None = None
        self._last_line = 0.0
        self._last = (0.0, 0)
        self.rate = 0.0
        self._worker_rates: dict[str, float] = {}
        self._worker_last: dict[str, int] = {}
        self._handlers: list[logging.Handler] = []
        terminal = console is not None or sys.stdout.isatty()
        if not quiet and terminal:
            self.console = console or Console()
            # redirect: anything printed or logged while the panel is up goes above it, never into it
            self.live = Live(
                console=self.console, refresh_per_second=4, transient=False, redirect_stdout=True
            )
            root = logging.getLogger()
            self._handlers = [h for h in root.handlers if type(h) is logging.StreamHandler]
            for h in self._handlers:
                root.removeHandler(h)
            self._rich = RichHandler(console=self.console, show_path=False)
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
            for worker, count in c.stats.per_worker.items():
                before = self._worker_last.get(worker, count)
                self._worker_rates[worker] = (count - before) / (now - t) if t else 0.0
                self._worker_last[worker] = count
            self._last = (now, evaluations)
        if self.live is not None:
            self.live.update(self.panel(c))
        elif now - self._last_line >= self.line_every:
            self._last_line = now
            self.echo(self.line(c))

    # -- what is shown -------------------------------------------------------------------------------
    def rows(self, c: Coordinator) -> list[tuple[str, str]]:
        st, fs, eng, task = c.engine.stats, c.stats, c.engine, c.cfg.task
        told = max(1, st.results - st.reevaluations)
        best = (
            f"{st.best_fitness:.6g}  ({task.describe(st.best_fitness)})"
            if st.best_fitness < math.inf
            else "-"
        )
        median = c.median_fitness()
        rows = [
            ("run", c.run_id),
            ("tournaments", f"{st.tournaments}"),
            ("evaluations", f"{st.evaluations}  ({self.rate:.0f}/s)"),
            ("best fitness", best),
            ("median score", f"{median:.6g}" if math.isfinite(median) else "-"),
        ]
        if task.channel.enabled:
            ranked = (
                f", ranked at {eng.rank_width * 100:.1f} cm" if eng.rank_width != eng.channel_width else ""
            )
            rows.append(("channel", f"{eng.channel_width * 100:.1f} cm{ranked}"))
        level = eng.bound_level()
        if c.cfg.engine.bound:
            rows.append(("bound", f"{level:.4g}" if math.isfinite(level) else "- (until tournaments run)"))
        if task.signed_fitness:  # a walk: its early end is a fall
            rows.append(("fell", f"{st.ended_early / told:.0%} of the walks (on at least one robot)"))
        else:
            rows.append(
                (
                    "cut early",
                    f"{st.terminated / told:.0%} by the channel, {st.bound_cuts / told:.0%} by the bound",
                )
            )
        if st.cache_hits:
            rows.append(
                ("cache hits", f"{st.cache_hits}  ({st.cache_hits / max(1, st.results):.0%} of results)")
            )
        steps = st.steps / max(1, st.evaluations)
        rows += [
            ("evaluation time", f"{fs.eval_wall * 1e3:.1f} ms, {steps:.0f} of {task.sim.n_steps} steps"),
            ("workers alive", str(len(fs.workers_alive))),
            ("in flight", str(c.in_flight)),
            ("re-dispatched", str(fs.redispatched)),
            ("duplicates", str(fs.duplicates)),
            ("lost (replaced)", str(st.lost)),
            ("bad messages", str(fs.bad_messages)),
        ]
        rows.append(("verified", f"{fs.verified} of {fs.checks}"))
        if fs.trusted:  # why there are so few checks: the local workers' results are not checked
            rows.append(("own workers' unchecked", str(fs.trusted)))
        if fs.forged or fs.impostors or fs.quarantines:  # someone on the bus lies or stalls: say so
            rows.append(
                ("forged / impostors / quarantines", f"{fs.forged} / {fs.impostors} / {fs.quarantines}")
            )
        if fs.convictions or fs.platform_differences or fs.failed_checks:
            rows.append(
                (
                    "convicted / platform diff. / unsettled",
                    f"{fs.convictions} / {fs.platform_differences} / {fs.failed_checks}",
                )
            )
        return rows

    def workers(self, c: Coordinator) -> Table:
        table = Table(show_header=True, header_style="bold", box=None, pad_edge=False)
        for name, justify in (
            ("worker", "left"),
            ("state", "left"),
            ("results", "right"),
            ("rate", "right"),
            ("in flight", "right"),
        ):
            table.add_column(name, justify=justify)  # type: ignore[arg-type]
        flying = c.in_flight_by_worker()
        now = c.clock()
        for worker in sorted(c.stats.workers_seen):
            state = c.quota.standing(worker, now).value if worker in c.stats.workers_alive else "left"
            rate = self._worker_rates.get(worker, 0.0)
            table.add_row(
                worker, state, str(c.stats.per_worker[worker]), f"{rate:.0f}/s", str(flying.get(worker, 0))
            )
        return table

    def panel(self, c: Coordinator) -> Panel:
        elapsed = time.monotonic() - c.stats.started if c.stats.started else 0.0
        fraction, what = run_progress(c, elapsed)
        eta = elapsed * (1 - fraction) / fraction if fraction > 0 else math.inf
        bar = Table.grid(padding=(0, 1))
        bar.add_row(
            ProgressBar(total=1.0, completed=fraction, width=40),
            f"{fraction:.0%} of the {what}",
            f"elapsed {_clock(elapsed)}",
            f"ETA {_clock(eta)}",
        )
        stats = Table.grid(padding=(0, 2))
        for k, v in self.rows(c):
            stats.add_row(k, v)
        return Panel(Group(bar, stats, self.workers(c)), title=TITLE, title_align="left")

    def line(self, c: Coordinator) -> str:
        elapsed = time.monotonic() - c.stats.started if c.stats.started else 0.0
        fraction, what = run_progress(c, elapsed)
        return f"{fraction:.0%} of the {what}  " + "  ".join(f"{k} {v}" for k, v in self.rows(c)[1:])
