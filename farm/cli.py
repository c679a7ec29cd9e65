"""The ``farm`` command line: thin commands that parse, load the config and call a ``run`` function."""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Annotated

import typer

from farm.config import ConfigError, FarmConfig, load_config

app = typer.Typer(
    add_completion=False, no_args_is_help=True, help="legfarm: evolve walking-robot leg movements."
)

ConfigOption = Annotated[Path | None, typer.Option("--config", "-c", help="run configuration (TOML)")]
SeedOption = Annotated[
    int | None, typer.Option("--seed", help="overrides the seed of the config's run table")
]
Endpoints = Annotated[
    list[str] | None, typer.Option(help="Zenoh locator, e.g. tcp/10.0.0.5:7447 (repeatable)")
]
ZenohConfig = Annotated[
    Path | None, typer.Option("--zenoh-config", help="a full Zenoh config (json5): TLS, routers")
]
Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="only the summary and warnings")]


@app.callback()
def _root() -> None:
    """legfarm: evolve walking-robot leg movements in PyBullet, on one machine or many."""


def _config(path: Path | None) -> FarmConfig:
    if path is None:
        return FarmConfig()
    try:
        return load_config(path)
    except ConfigError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None


def _logging(quiet: bool) -> None:
    logging.basicConfig(
        level=logging.WARNING if quiet else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
    )


@app.command()
def evaluate(
    config: ConfigOption = None,
    genomes: Annotated[int, typer.Option("--genomes", "-n", min=1, help="how many random genomes")] = 5,
    length: Annotated[int, typer.Option("--length", min=0, help="genes per random genome")] = 20,
    seed: SeedOption = None,
) -> None:
    """Evaluate random genomes on the leg and print their fitness."""
    from farm.evaluate_random import run

    cfg = _config(config)
    if seed is not None:
        cfg = cfg.with_seed(seed)
    run(cfg, genomes, length, echo=typer.echo)


@app.command()
def coordinator(
    config: Annotated[Path, typer.Option("--config", "-c", help="run configuration (TOML)")],
    seed: SeedOption = None,
    listen: Endpoints = None,
    connect: Endpoints = None,
    zenoh_config: ZenohConfig = None,
    local_workers: Annotated[int, typer.Option("--local-workers", min=0, help="start N local workers")] = 0,
    inprocess: Annotated[
        bool, typer.Option("--inprocess", help="evaluate in this process, sequentially")
    ] = False,
    quiet: Quiet = False,
) -> None:
    """Run an evolution: hand genomes to workers over Zenoh (or --inprocess) and report the best."""
    cfg = _config(config)
    if seed is not None:
        cfg = cfg.with_seed(seed)
    _logging(quiet)
    if inprocess:
        from farm.run_inprocess import run as run_here

        run_here(cfg, echo=typer.echo, quiet=quiet)
        return
    import zenoh

    from farm.run_farm import run as run_farm

    try:
        run_farm(cfg, listen or [], connect or [], zenoh_config, local_workers, quiet, echo=typer.echo)
    except zenoh.ZError as exc:
        typer.echo(f"error: zenoh: {exc}", err=True)
        raise typer.Exit(1) from None
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        raise typer.Exit(130) from None


@app.command()
def worker(
    connect: Endpoints = None,
    listen: Endpoints = None,
    zenoh_config: ZenohConfig = None,
    procs: Annotated[int, typer.Option("--procs", min=0, help="worker processes; 0: one per core")] = 0,
    run: Annotated[str | None, typer.Option("--run", help="serve only this run id")] = None,
    prefix: Annotated[str, typer.Option("--prefix", help="key prefix of the farm")] = "farm",
    lease_ms: Annotated[
        int, typer.Option("--lease-ms", min=500, help="Zenoh lease this worker announces")
    ] = 3000,
    fake_eval_time: Annotated[
        float | None,
        typer.Option("--fake-eval-time", hidden=True, help="benchmarks: sleep instead of simulating"),
    ] = None,
    slots: Annotated[
        int, typer.Option("--slots", hidden=True, min=1, help="benchmarks: workers per process")
    ] = 1,
    quiet: Quiet = False,
) -> None:
    """Serve evaluations to coordinators on the bus until stopped (Ctrl-C)."""
    from worker.main import WorkerOptions
    from worker.main import run as run_worker

    _logging(quiet)
    if slots > 1 and fake_eval_time is None:
        typer.echo("error: --slots needs --fake-eval-time (physics runs one at a time per process)", err=True)
        raise typer.Exit(2)
    opts = WorkerOptions(
        connect=tuple(connect or ()),
        listen=tuple(listen or ()),
        zenoh_config=zenoh_config,
        prefix=prefix,
        procs=procs or os.cpu_count() or 1,
        slots=slots,
        run=run,
        fake_eval_time=fake_eval_time,
        lease_ms=lease_ms,
    )
    run_worker(opts)
