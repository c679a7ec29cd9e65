"""The farm's throughput, side by side in one run.

    python benchmarks/throughput.py [--quick]

1. Efficiency: evaluations per second of the farm with W local worker processes (real PyBullet,
   channel off so every evaluation is a complete 3 s run) against multiprocessing.Pool(W).imap_unordered
   over the very same genomes, in steady state (the first evaluations, while processes start, are
   not counted on either side).
2. Coordinator capacity: workers whose evaluation returns at once; evaluations per second.
3. Projection to many workers: simulated workers whose evaluation sleeps 50 ms (several worker slots
   per process); speed-up against one such worker.
4. Recording: the same runs with every evaluation and trajectory recorded (by a recorder process, the
   default, and by the coordinator itself) and without.
5. Verification: leg evaluations with every new best and a sample re-evaluated on another worker
   (coordinator/verify.py) against none; the extra simulations a told result costs.
6. Load: 200 simulated worker slots (50 ms evaluations), clean against the same with a worker that
   takes tasks and never answers and a peer that sends malformed requests, both all the time.
7. Recording off the hot path: CPU time per evaluation of the coordinator's process, and of the
   recorder process, with no-op workers sending 720-sample trajectories: no record, the coordinator
   writing the file itself (inline), and a `farm recorder` process (the default).

    python benchmarks/throughput.py --only 5     # one section
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

import zenoh  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent.parent / "tests"))  # the tests' hostile peers
from farmkit import TEST_RUN_KEY, Garbler, ScriptedWorker, free_port  # noqa: E402

from app.local_processes import (  # noqa: E402
    LocalRecorder,
    free_loopback_endpoint,
    local_endpoint,
    stop_processes,
)
from app.run_bus import attach, open_feed  # noqa: E402
from coordinator.coordinator import Coordinator  # noqa: E402
from coordinator.events import Told  # noqa: E402
from coordinator.listener import RecordListener  # noqa: E402
from coordinator.stats import CoordinatorSummary  # noqa: E402
from farm.bus import (  # noqa: E402
    Keys,
    listening_endpoints,
    new_run_id,
    session_config,
)
from farm.config import FarmConfig  # noqa: E402
from farm.genome import Genome  # noqa: E402
from farm.task import ChannelSpec, EvalTask  # noqa: E402
from record.feed import FeedOut  # noqa: E402


def config(population: int, evaluations: int, channel: bool = False) -> FarmConfig:
    base = FarmConfig()
    task = base.task if channel else dataclasses.replace(base.task, channel=ChannelSpec(enabled=False))
    engine = dataclasses.replace(
        base.engine, population=population, max_tournaments=10**9, max_evaluations=evaluations,
        init_length_min=5, init_length_max=30,
    )  # fmt: skip
    return dataclasses.replace(base, task=task, engine=engine)


def farm_rate(
    cfg: FarmConfig,
    procs: int,
    worker_args: list[str],
    skip: int,
    record: Path | None = None,
    summaries: list[CoordinatorSummary] | None = None,
    hostile: bool = False,
    record_mode: str = "inline",
    cpu: dict[str, float] | None = None,
) -> tuple[float, list[Genome]]:
    """Evaluations per second between evaluation ``skip`` and the end, and the genomes evaluated;
    with ``record`` the run is recorded there (every trajectory), by this process (``record_mode``
    "inline") or by a recorder process ("process"); ``cpu`` receives the CPU seconds per evaluation of
    the coordinator's process and of the recorder's."""
    collecting = _CollectorClock()
    session, endpoint, router = _bus(record_mode)
    run_id = new_run_id()
    # "process-direct": the recorder listens for the workers' trajectory sessions, as the local
    # recorder of `farm coordinator --local-workers` does (app/run_bus.py)
    direct = free_loopback_endpoint() if record_mode == "process-direct" else None
    if direct is not None:
        worker_args = [*worker_args, "--recorder-connect", direct]
    workers = _start_workers(endpoint, run_id, procs, worker_args)
    try:  # a setup that fails must not leave the workers behind (they would wait for the run for ever)
        marks: dict[str, float] = {}
        genomes: list[Genome] = []
        coordinator = Coordinator(cfg, session, run_id, run_key=TEST_RUN_KEY)

        told = [0]  # results accepted, counted as the listeners hear them: after their request's replies

        def on_event(kind: str, payload: object) -> None:
            if kind == "dispatched":
                genomes.append(payload[1].genome)  # type: ignore[index]
            elif kind == "result" and payload[2] is Told.ACCEPTED:  # type: ignore[index]
                told[0] += 1
                if told[0] == skip:
                    marks["start"] = time.perf_counter()

        coordinator.subscribe(on_event)
        peers: list = []
        if hostile:  # the tests' lying peers (tests/farmkit.py): a black hole and a garbler
            peers = [
                ScriptedWorker(endpoint, run_id, lambda task: None, name="hole").start(),
                Garbler(endpoint, run_id).start(),
            ]
        recording = _Recording.open(cfg, coordinator, session, endpoint, run_id, record, record_mode, direct)
        local = recording.local

        def on_cpu_mark(kind: str, payload: object) -> None:  # after on_event, which counted this one
            if kind == "result" and payload[2] is Told.ACCEPTED and told[0] == skip:  # type: ignore[index]
                marks["cpu"] = time.process_time()
                marks["thread_cpu"] = time.thread_time()
                collecting.start()
                if local is not None and local.proc is not None:
                    marks["recorder_cpu"] = _cpu_of(local.proc.pid)

        coordinator.subscribe(on_cpu_mark)
    except BaseException:
        stop_processes(workers)
        session.close()
        if router is not None:
            stop_processes([router])
        raise

    try:
        summary = coordinator.run(on_tick=recording.listener.tick if recording.listener is not None else None)
        end = time.perf_counter()
        cpu_end = time.process_time()
        thread_end = time.thread_time()
        collected = collecting.stop()
    finally:
        for peer in peers:
            peer.close()
        stop_processes(workers)
        recorder_cpu = recording.close()
        if recorder_cpu is not None and cpu is not None:
            cpu["recorder"] = (recorder_cpu - marks.get("recorder_cpu", 0.0)) / (summary.evaluations - skip)
        session.close()
        if router is not None:
            stop_processes([router])
    if summaries is not None:
        summaries.append(summary)
    if cpu is not None:
        cpu["coordinator"] = (cpu_end - marks["cpu"]) / (summary.evaluations - skip)
        cpu["thread"] = (thread_end - marks["thread_cpu"]) / (summary.evaluations - skip)
        cpu["collector"] = collected / (summary.evaluations - skip)
    return (summary.evaluations - skip) / (end - marks["start"]), genomes


class _CollectorClock:
    """CPU time of the coordinator's thread in Python's cycle collector, from start() to stop()."""

    def __init__(self) -> None:
        self.thread = threading.get_ident()
        self.seconds = 0.0
        self._began = 0.0
        self._on = False

    def _callback(self, phase: str, _info: dict[str, int]) -> None:
        if not self._on or threading.get_ident() != self.thread:
            return
        if phase == "start":
            self._began = time.thread_time()
        elif self._began:
            self.seconds += time.thread_time() - self._began

    def start(self) -> None:
        if not self._on:
            self._on = True
            gc.callbacks.append(self._callback)

    def stop(self) -> float:
        if self._on:
            gc.callbacks.remove(self._callback)
            self._on = False
        return self.seconds


def _bus(record_mode: str) -> tuple[zenoh.Session, str, subprocess.Popen[bytes] | None]:
    """This process's Zenoh session and the endpoint the workers connect to; with "process-router"
    a `farm router` process (returned, to be stopped) is the hub, otherwise this session is."""
    if record_mode == "process-router":  # a `farm router` carries the workers' trajectories instead
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        router = subprocess.Popen(
            [sys.executable, "-m", "app", "router", "--listen", endpoint, "--no-scouting", "--quiet"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
        )  # fmt: skip
        return _open_retrying(session_config("peer", [], [endpoint])), endpoint, router
    session = zenoh.open(session_config("router", ["tcp/127.0.0.1:0"]))
    return session, local_endpoint(listening_endpoints(session)), None


def _start_workers(
    endpoint: str, run_id: str, procs: int, worker_args: list[str]
) -> list[subprocess.Popen[bytes]]:
    """``procs`` `farm worker` processes of one slot each (unless ``worker_args`` say otherwise)."""
    cmd = [
        sys.executable,
        "-m",
        "app",
        "worker",
        "--connect",
        endpoint,
        "--run",
        run_id,
        "--procs",
        "1",
        "--quiet",
    ]
    return [
        subprocess.Popen([*cmd, *worker_args], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
        for _ in range(procs)
    ]


@dataclass
class _Recording:
    """How farm_rate's run is recorded: by the coordinator itself (``listener`` alone), or by a
    recorder process (``local``) that the coordinator's ``feed`` serves over the bus; or not at all."""

    listener: RecordListener | None = None
    feed: FeedOut | None = None
    local: LocalRecorder | None = None

    @classmethod
    def open(
        cls,
        cfg: FarmConfig,
        coordinator: Coordinator,
        session: zenoh.Session,
        endpoint: str,
        run_id: str,
        record: Path | None,
        record_mode: str,
        direct: str | None = None,
    ) -> _Recording:
        """The recording of ``record_mode`` into ``record`` (none without a path), attached to
        ``coordinator``."""
        recording = cls()
        if record is not None and record_mode == "inline":
            recording.listener = RecordListener(
                record, cfg, run_id, overwrite=True, compression=cfg.record.compression
            )
        elif record is not None:  # a recorder process, as `farm coordinator` starts by default
            record.unlink(missing_ok=True)
            listener, feed = open_feed(cfg, record, run_id, None)
            feed.open(session, Keys(cfg.farm.prefix), coordinator.sessions)
            coordinator.publish_trajectories = True
            coordinator.dispatch_gate = feed.may_dispatch
            recording.listener, recording.feed = listener, feed
            recording.local = LocalRecorder(cfg, endpoint, run_id, record, None, listen=direct)
        if recording.listener is not None:
            attach(recording.listener, coordinator, cfg)
        return recording

    def close(self) -> float | None:
        """Closes the record; a recorder process is let drain its feed and end: the CPU seconds it used
        in all (None without one)."""
        if self.listener is not None:
            self.listener.close()
        if self.feed is None or self.local is None or self.local.proc is None:
            return None
        self.feed.wait_drained(120.0)
        _, _, usage = os.wait4(self.local.proc.pid, 0)  # the recorder's own CPU, not its siblings'
        self.local.proc.returncode = 0
        self.feed.undeclare()
        return usage.ru_utime + usage.ru_stime


def _open_retrying(conf: zenoh.Config, timeout: float = 30.0) -> zenoh.Session:
    deadline = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def _cpu_of(pid: int) -> float:
    """CPU seconds (user + system) a live process has used so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


_TASK: EvalTask | None = None


def _pool_init(task: EvalTask) -> None:
    global _TASK
    _TASK = task
    from sim import world_for

    world_for(task)


def _pool_eval(genome: Genome) -> float:
    from sim import evaluate

    assert _TASK is not None
    return evaluate(_TASK, genome, record=False).fitness


def pool_rate(task: EvalTask, genomes: list[Genome], procs: int, skip: int) -> float:
    with mp.get_context("spawn").Pool(procs, initializer=_pool_init, initargs=(task,)) as pool:
        start = 0.0
        for i, _ in enumerate(pool.imap_unordered(_pool_eval, genomes, chunksize=1)):
            if i + 1 == skip:
                start = time.perf_counter()
        return (len(genomes) - skip) / (time.perf_counter() - start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--only", type=int, action="append", help="run only this section (repeatable)")
    args = ap.parse_args()
    q = args.quick
    w = args.workers
    sections = set(args.only or (1, 2, 3, 4, 5, 6, 7))
    if 1 in sections:
        efficiency(q, w)
    if 2 in sections:
        capacity(q)
    if 3 in sections:
        projection(q)
    if 4 in sections:
        recording(q, w)
    if 5 in sections:
        verification(q, w)
    if 6 in sections:
        load(q)
    if 7 in sections:
        recording_cpu(q, w)


def efficiency(q: bool, w: int) -> None:
    n = 300 if q else 2000
    cfg = config(population=100, evaluations=n)
    # alternate farm, pool, farm, pool so that drifts of the shared machine hit both alike
    farms, pools = [], []
    genomes: list[Genome] = []
    for _ in range(2):
        rate, got = farm_rate(cfg, w, [], skip=n // 10)
        farms.append(rate)
        genomes = genomes or got[:n]
        pools.append(pool_rate(cfg.task, genomes, w, skip=n // 10))
    farm, pool = sum(farms) / 2, sum(pools) / 2
    print(f"\n1. Efficiency, {w} worker processes, {n} complete leg evaluations, mean of 2 alternating runs")
    print("| runner | evals/s (runs) | farm / pool |")
    print("|---|---|---|")
    print(f"| multiprocessing.Pool imap_unordered | {pool:.1f} ({pools[0]:.0f}, {pools[1]:.0f}) | |")
    print(f"| farm over Zenoh | {farm:.1f} ({farms[0]:.0f}, {farms[1]:.0f}) | {farm / pool:.1%} |")


def capacity(q: bool) -> None:
    n = 5000 if q else 40000
    print(f"\n2. Coordinator capacity, no-op evaluations, {n} evaluations")
    print("| worker processes | evals/s |")
    print("|---|---|")
    for procs in (1, 2):
        rate, _ = farm_rate(
            config(population=4000, evaluations=n), procs, ["--fake-eval-time", "0"], skip=n // 10
        )
        print(f"| {procs} | {rate:.0f} |")


def projection(q: bool, query_rates: tuple[float, ...] = (2000.0, 1e9)) -> None:
    print("\n3. Projection: simulated workers of 50 ms an evaluation")
    print(
        "| workers | processes x slots | [farm] query_rate | evals/s | speed-up | queries per evaluation "
        "| coordinator CPU µs/eval | projected evals/s (one core) | projected speed-up |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    base = None
    for workers, procs in ((1, 1), (50, 5)) if q else ((1, 1), (50, 5), (500, 10)):
        slots = workers // procs
        n = max(100, workers * 20 * (2 if q else 8))  # 2 or 8 s of work at full speed
        for query_rate in query_rates if workers > 1 else query_rates[:1]:
            # the engine keeps population - queue (20 %) evaluations in flight: four for every worker,
            # so that a busy coordinator may ask for batches ([farm] query_rate, coordinator/coordinator.py)
            cfg = config(population=max(200, 20 * workers), evaluations=n)
            cfg = dataclasses.replace(cfg, farm=dataclasses.replace(cfg.farm, query_rate=query_rate))
            cpu: dict[str, float] = {}
            summaries: list[CoordinatorSummary] = []
            args = ["--fake-eval-time", "0.05", "--slots", str(slots)]
            rate, _ = farm_rate(cfg, procs, args, skip=n // 5, cpu=cpu, summaries=summaries)
            base = base or rate
            st = summaries[0]
            per_query = st.stats.queries / max(1, st.evaluations)
            projected = 1 / cpu["coordinator"]
            limit = "none" if query_rate >= 1e9 else f"{query_rate:,.0f}"
            print(
                f"| {workers} | {procs} x {slots} | {limit} | {rate:.1f} | {rate / base:.1f} "
                f"| {per_query:.2f} | {cpu['coordinator'] * 1e6:.0f} | {projected:,.0f} "
                f"| {projected / base:.0f} |"
            )


def recording(q: bool, w: int) -> None:
    print("\n4. Recording every evaluation and trajectory to MCAP (mean of 2 alternating runs)")
    print(
        "| evaluations | workers | off: evals/s | recorder process: evals/s | / off | inline: evals/s "
        "| / off | MB per 1000 evaluations |"
    )
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mcap"
        noop = ["--fake-eval-time", "0"]
        cases = (
            ("leg, complete, zstd", 300 if q else 2000, 100, [], "zstd"),
            ("no-op, 720-sample, zstd", 3000 if q else 20000, 4000, noop, "zstd"),
        )
        for label, n, pop, args, compression in cases:
            cfg = config(population=pop, evaluations=n)
            cfg = dataclasses.replace(cfg, record=dataclasses.replace(cfg.record, compression=compression))
            off, process, inline = [], [], []
            for _ in range(2):
                off.append(farm_rate(cfg, w, args, skip=n // 10)[0])
                rate, _ = farm_rate(cfg, w, args, skip=n // 10, record=out, record_mode="process-direct")
                process.append(rate)
                inline.append(farm_rate(cfg, w, args, skip=n // 10, record=out, record_mode="inline")[0])
            mb = out.stat().st_size / 1e6 / n * 1000
            r_off, r_p, r_i = sum(off) / 2, sum(process) / 2, sum(inline) / 2
            print(
                f"| {label} ({n}) | {w} | {r_off:.0f} | {r_p:.0f} | {r_p / r_off:.1%} | {r_i:.0f} | "
                f"{r_i / r_off:.1%} | {mb:.1f} |"
            )


def verification(q: bool, w: int) -> None:
    n = 300 if q else 3000
    print(f"\n5. Verification, {w} worker processes, {n} complete leg evaluations, 2 alternating runs")
    print("| verification | evals/s (runs) | against none | checks | simulations per told result |")
    print("|---|---|---|---|---|")
    base_cfg = config(population=100, evaluations=n)
    settings = {
        "none": (False, 0.0),
        "every new best": (True, 0.0),
        "bests + 2 % (default)": (True, 0.02),
        "bests + 10 %": (True, 0.10),
    }

    def run(name: str, summaries: list[CoordinatorSummary]) -> float:
        bests, fraction = settings[name]
        farm = dataclasses.replace(base_cfg.farm, verify_bests=bests, verify_fraction=fraction)
        cfg = dataclasses.replace(base_cfg, farm=farm)
        return farm_rate(cfg, w, [], skip=n // 10, summaries=summaries)[0]

    rates, runs = alternating(list(settings), run)
    none = sum(rates["none"]) / 2
    for name in settings:
        checks = sum(s.stats.checks for s in runs[name]) / 2
        sims = sum(s.stats.dispatched for s in runs[name]) / sum(s.evaluations for s in runs[name])
        print(f"| {name} | {rates_against(rates[name], '.1f', none)} | {checks:.0f} | {sims:.3f} |")


def load(q: bool) -> None:
    workers, procs = 200, 4
    n = 2000 if q else 12000  # 0.5 or 3 s of work at 200 x 20 evaluations a second
    print(f"\n6. Load: {workers} simulated workers of 50 ms ({procs} x {workers // procs}), {n} evaluations,")
    print("   mean of 2 alternating runs; hostile: a black hole and a peer sending malformed requests")
    print("| run | evals/s (runs) | against clean | quarantines | bad messages |")
    print("|---|---|---|---|---|")
    cfg = config(population=10 * workers, evaluations=n)
    args = ["--fake-eval-time", "0.05", "--slots", str(workers // procs)]

    def run(label: str, summaries: list[CoordinatorSummary]) -> float:
        hostile = label == "hostile"
        return farm_rate(cfg, procs, args, skip=n // 5, summaries=summaries, hostile=hostile)[0]

    rates, runs = alternating(["clean", "hostile"], run)
    clean = sum(rates["clean"]) / 2
    for label in ("clean", "hostile"):
        quarantines = sum(s.stats.quarantines for s in runs[label]) / 2
        bad = sum(s.stats.bad_messages for s in runs[label]) / 2
        print(f"| {label} | {rates_against(rates[label], '.0f', clean)} | {quarantines:.0f} | {bad:.0f} |")


def alternating(
    settings: list[str], run: Callable[[str, list[CoordinatorSummary]], float]
) -> tuple[dict[str, list[float]], dict[str, list[CoordinatorSummary]]]:
    """Two farm runs of each setting, the settings in turn (so that drifts of the shared machine hit
    all alike): each setting's rates and summaries. ``run(setting, summaries)`` is one run's rate
    and adds its summary to ``summaries``."""
    rates: dict[str, list[float]] = {s: [] for s in settings}
    summaries: dict[str, list[CoordinatorSummary]] = {s: [] for s in settings}
    for _ in range(2):
        for setting in settings:
            rates[setting].append(run(setting, summaries[setting]))
    return rates, summaries


def rates_against(rates: list[float], spec: str, base: float) -> str:
    """Two table cells: the mean of two runs' ``rates`` (in format ``spec``) with each run's, and the
    mean as a share of ``base``."""
    mean = sum(rates) / 2
    return f"{mean:{spec}} ({rates[0]:.0f}, {rates[1]:.0f}) | {mean / base:.1%}"


def recording_cpu(q: bool, w: int) -> None:
    n = 3000 if q else 20000
    print(f"\n7. Recording off the hot path: CPU per evaluation, no-op workers, 720-sample trajectories, {n}")
    print(
        "| record | evals/s | coordinator process CPU µs/eval | against no record | its Python thread "
        "µs/eval | of which the cycle collector | recorder process CPU µs/eval |"
    )
    print("|---|---|---|---|---|---|---|")
    cfg = config(population=4000, evaluations=n)
    noop = ["--fake-eval-time", "0"]
    modes = ("none", "inline", "process", "process-router", "process-direct")
    rows: dict[str, list[tuple[float, dict[str, float]]]] = {m: [] for m in modes}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mcap"
        for _ in range(2):  # alternating, so that drifts of the shared machine hit all alike
            for mode in modes:
                cpu: dict[str, float] = {}
                record = None if mode == "none" else out
                rate, _ = farm_rate(cfg, w, noop, skip=n // 10, record=record, record_mode=mode, cpu=cpu)
                rows[mode].append((rate, cpu))

    def mean(mode: str, key: str) -> float:
        return sum(c.get(key, 0.0) for _, c in rows[mode]) / len(rows[mode])

    base = mean("none", "coordinator")
    labels = {
        "none": "none",
        "inline": "inline (the coordinator writes the file)",
        "process": "recorder process, trajectories routed by the coordinator's Zenoh (the default before)",
        "process-router": "recorder process, trajectories through a separate `farm router`",
        "process-direct": "recorder process, trajectories straight to it (the local default)",
    }
    for mode in modes:
        rate = sum(r for r, _ in rows[mode]) / len(rows[mode])
        coord, thread = mean(mode, "coordinator"), mean(mode, "thread")
        rec = f"{mean(mode, 'recorder') * 1e6:.0f}" if mode.startswith("process") else ""
        print(
            f"| {labels[mode]} | {rate:.0f} | {coord * 1e6:.0f} | {coord / base:.2f}x | "
            f"{thread * 1e6:.0f} | {mean(mode, 'collector') * 1e6:.1f} | {rec} |"
        )
    for mode in ("process", "process-router", "process-direct"):
        print(
            f"projected with {mode}, one core each: the coordinator {1 / mean(mode, 'coordinator'):,.0f} "
            f"evaluations/s, the recorder {1 / mean(mode, 'recorder'):,.0f} evaluations/s"
        )


if __name__ == "__main__":
    main()
