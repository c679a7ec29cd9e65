"""Long farm runs (``make soak``): churn of workers, and shared memory on saturated workers."""

import signal
import time

import pytest
from farmkit import RunningCoordinator, WorkerProcess, small_config

pytestmark = pytest.mark.soak


def test_run_completes_while_workers_are_killed_and_replaced(tmp_path):
    cfg = small_config(3000)
    run = RunningCoordinator(cfg).start()
    workers = [WorkerProcess(run.endpoint, tmp_path / f"w{i}.log") for i in range(3)]
    try:
        killed = 0
        while run.thread.is_alive() and killed < 8:
            time.sleep(1.5)
            workers[killed % 3].signal(signal.SIGKILL)
            workers[killed % 3].proc.wait()
            workers[killed % 3] = WorkerProcess(run.endpoint, tmp_path / f"w{killed + 3}.log")
            killed += 1
        summary = run.finish(timeout=300)
        assert summary.engine.stats.tournaments == cfg.engine.max_tournaments
        assert summary.stats.lost_workers >= 1 and summary.stats.redispatched >= 1
    finally:
        for w in workers:
            w.stop()
        run.close()


def test_shared_memory_transport_on_cpu_saturated_workers(tmp_path):
    """Zenoh issue 2628: SHM queries dropped when the receiver is descheduled. Two simulating workers
    and the coordinator on two cores, shared memory on: nothing may be lost or need a re-dispatch."""
    shm = tmp_path / "shm.json5"
    shm.write_text("{ transport: { shared_memory: { enabled: true } } }")
    cfg = small_config(3000)
    run = RunningCoordinator(cfg, zenoh_config=shm).start()
    workers = [
        WorkerProcess(run.endpoint, tmp_path / f"w{i}.log", "--zenoh-config", str(shm)) for i in range(2)
    ]
    try:
        summary = run.finish(timeout=300)
        assert summary.engine.stats.tournaments == cfg.engine.max_tournaments
        assert summary.stats.deadline_misses == 0 and summary.stats.redispatched == 0
        assert summary.engine.stats.lost == 0
    finally:
        for w in workers:
            w.stop()
        run.close()


def test_200_worker_slots_with_a_black_hole_and_a_garbler_complete_the_run(tmp_path):
    """Issue 11's load test: 200 simulated slots (4 processes x 50, 50 ms evaluations), a worker that
    takes tasks and never answers, and a peer sending malformed requests all the time."""
    import dataclasses

    from farmkit import Garbler, ScriptedWorker

    cfg = small_config(30000)  # about 20 s of 200 slots
    cfg = dataclasses.replace(cfg, engine=dataclasses.replace(cfg.engine, population=2000))
    run = RunningCoordinator(cfg).start()
    run_id = run.coordinator.run_id
    hole = ScriptedWorker(run.endpoint, run_id, lambda task: None, name="hole").start()
    garbler = Garbler(run.endpoint, run_id).start()
    slots = [
        WorkerProcess(run.endpoint, tmp_path / f"w{i}.log", "--fake-eval-time", "0.05", "--slots", "50")
        for i in range(4)
    ]
    try:
        summary = run.finish(timeout=300)
        fs = summary.stats
        assert summary.engine.stats.tournaments == 30000
        assert len(fs.per_worker) >= 150  # most of the 200 slots did work
        # the hole took tasks and they came back by deadline; among 200 honest askers it seldom gets
        # more (the quota halves what it may hold with every expiry: tests/test_farm.py, quarantine)
        assert hole.tasks >= 1 and fs.per_worker[hole.name] == 0 and fs.redispatched >= 1
        assert garbler.sent > 100 and fs.bad_messages >= garbler.sent // 2
    finally:
        garbler.close()
        hole.close()
        for w in slots:
            w.stop()
        run.close()
