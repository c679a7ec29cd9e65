"""farm/collector.py: the coordinator's and recorder's loops run with the cycle collector seldom, and
the process gets its own settings back after."""

from __future__ import annotations

import contextlib
import gc
import signal

from farmkit import RunningCoordinator, WorkerProcess, small_config

from farm.collector import YOUNG_THRESHOLD, seldom_collected


def test_the_settings_hold_inside_and_come_back_after() -> None:
    before = gc.get_threshold()
    with seldom_collected():
        assert gc.get_threshold() == (max(before[0], YOUNG_THRESHOLD), *before[1:])
        assert gc.get_threshold()[0] >= 10 * 700  # CPython's default young threshold is 700
        assert gc.get_freeze_count() > 0  # what existed is out of every collection
        with seldom_collected():  # nested (a recorder in the coordinator's process, say)
            assert gc.get_threshold()[0] == max(before[0], YOUNG_THRESHOLD)
    assert gc.get_threshold() == before
    assert gc.get_freeze_count() == 0


def test_cycles_are_still_collected_on_their_own_only_less_often() -> None:
    """Garbage cycles made in the loop are freed by the collector's own runs, about once every
    YOUNG_THRESHOLD allocations instead of every 700."""

    class Node:
        def __init__(self) -> None:
            self.other: Node | None = self

    runs: list[int] = []

    def count(phase: str, info: dict[str, int]) -> None:
        if phase == "stop":
            runs.append(info["collected"])

    gc.callbacks.append(count)
    try:
        with seldom_collected():
            for _ in range(3 * YOUNG_THRESHOLD):
                Node()  # a cycle of one, garbage at once
        many = 3 * YOUNG_THRESHOLD
        assert 1 <= len(runs) <= 2 * many // YOUNG_THRESHOLD + 2, runs  # the default: some 200
        assert sum(runs) >= YOUNG_THRESHOLD  # they were freed, by collections nobody asked for
    finally:
        gc.callbacks.remove(count)


def test_a_real_run_serves_its_workers_with_the_collector_seldom(tmp_path) -> None:
    before = gc.get_threshold()
    run = RunningCoordinator(small_config(40, verify_bests=False, verify_fraction=0.0))
    during: list[tuple[int, int, int]] = []
    run.coordinator.subscribe(lambda kind, _: during.append(gc.get_threshold()) if kind == "result" else None)
    run.start()
    worker = WorkerProcess(run.endpoint, tmp_path / "worker.log")
    try:
        summary = run.finish()
    finally:
        run.close()
        with contextlib.suppress(ProcessLookupError):
            worker.signal(signal.SIGCONT)
        worker.stop()
    assert summary.evaluations > 40
    assert during and all(t[0] == max(before[0], YOUNG_THRESHOLD) for t in during)
    assert gc.get_threshold() == before  # the run gave the process its settings back
