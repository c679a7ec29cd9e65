"""``farm coordinator`` with ``[islands] count`` > 1: the router of a run of several islands, each a
`farm coordinator --island I` process of its own (docs/algorithm.md, "Islands")."""

from __future__ import annotations

import logging
import time

import zenoh

from app.bus_options import LOOPBACK_ANY_PORT, BusRunOptions, router_session
from app.local_processes import (
    LocalProcess,
    farm_command,
    local_endpoint,
    local_worker_identities,
    start_local_process,
    start_local_workers,
    stop_local,
)
from farm.bus import Keys, island_base, listening_endpoints, new_run_id
from farm.config import FarmConfig

log = logging.getLogger("farm.coordinator")


def run_islands(cfg: FarmConfig, opts: BusRunOptions) -> int:
    """``[islands] count`` > 1: this process is the run's router (and starts its local workers); each
    island is a `farm coordinator --island I` process of its own, with its own population, seed
    (the run's plus I), recorder and file. Returns how many islands did not end cleanly: the others
    go on without them (docs/algorithm.md, "Islands")."""
    if cfg.source.startswith("<"):
        raise ValueError("a run of several islands needs its configuration in a file (--config)")
    base = new_run_id()
    session = router_session(opts, local_processes=True)
    islands: list[LocalProcess] = []
    workers: list[LocalProcess] = []
    try:
        endpoint = local_endpoint(listening_endpoints(session))
        isl = cfg.islands
        opts.echo(
            f"run {base}: {isl.count} islands of population {cfg.engine.population} (migrants: "
            f"{isl.migrants} every {isl.migration_interval} tournaments, {isl.topology}); "
            f"router on {endpoint}"
        )
        # the local workers' identities are made first: every island takes their results unchecked
        identities = local_worker_identities(opts.local_workers, opts.secure)
        trusted = [i.id for i in identities if i is not None]
        for k in range(isl.count):  # their own lines go to the terminal: stdout is not taken
            cmd = _island_command(cfg, opts, base, k, endpoint, trusted)
            islands.append(start_local_process(cmd, f"island {k}", stdout=None))
        if opts.local_workers:
            workers = start_local_workers(
                cfg, opts.local_workers, endpoint, base, opts.secure, identities=identities
            )
        failed = _wait_for_islands(islands, endpoint)
        # an island resumed by hand joins through this router and these workers: keep them for it
        while _islands_alive(session, Keys(cfg.farm.prefix), base):
            time.sleep(0.5)
    finally:
        stop_local(islands)
        stop_local(workers)
        session.close()
    opts.echo(f"run {base}: {len(islands) - failed} of {len(islands)} islands ended cleanly")
    return failed


def _island_command(
    cfg: FarmConfig, opts: BusRunOptions, base: str, k: int, endpoint: str, trusted: list[str]
) -> list[str]:
    """Island ``k``'s coordinator: the run's configuration and options, its own seed and file, and
    the ids of the run's local workers (``trusted``)."""
    args = [
        "coordinator", "--config", cfg.source, "--island", str(k), "--run-base", base,
        "--seed", str(cfg.run.seed + k), "--connect", endpoint, "--listen", LOOPBACK_ANY_PORT,
        "--recorder", opts.recorder_mode.value,
        *(arg for worker in trusted for arg in ("--trust-worker", worker)),
    ]  # fmt: skip
    if opts.output is not None:
        output = opts.output
        args += ["--output", str(output.with_name(f"{output.stem}-i{k}{output.suffix}"))]
    if opts.overwrite:
        args.append("--overwrite")
    if opts.quiet:
        args.append("--quiet")
    return farm_command(*args, secure=opts.secure)


def _wait_for_islands(islands: list[LocalProcess], endpoint: str) -> int:
    """Wait until every island has ended, saying each that failed as it ends; how many failed."""
    failed = 0
    running = dict(enumerate(islands))
    while running:  # said as each ends, in the order they end
        for k, island in list(running.items()):
            code = island.proc.poll()
            if code is None:
                continue
            del running[k]
            if code != 0:
                failed += 1
                log.error(
                    "island %d ended with exit code %d; the run went on without it (resume it with "
                    "`farm coordinator --resume ITS-FILE.mcap --connect %s`)", k, code, endpoint,
                )  # fmt: skip
        time.sleep(0.2)
    return failed


def _islands_alive(session: zenoh.Session, keys: Keys, base: str) -> bool:
    for reply in session.liveliness().get(keys.coordinators, timeout=2.0):
        run = keys.run_of(str(reply.ok.key_expr)) if reply.ok is not None else None
        if run is not None and run != base and island_base(run) == base:
            return True
    return False
