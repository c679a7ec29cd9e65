"""The ``farm`` command line: thin commands that parse, load the config and call a ``run`` function."""

from __future__ import annotations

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
    inprocess: Annotated[
        bool, typer.Option("--inprocess", help="evaluate in this process, sequentially")
    ] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="only the summary")] = False,
) -> None:
    """Run an evolution. For now only --inprocess: the Zenoh farm is the next issue."""
    cfg = _config(config)
    if seed is not None:
        cfg = cfg.with_seed(seed)
    if not inprocess:
        typer.echo("error: distributed evaluation over Zenoh is not built yet; use --inprocess", err=True)
        raise typer.Exit(2)
    from farm.run_inprocess import run

    run(cfg, echo=typer.echo, quiet=quiet)


def main() -> None:  # pragma: no cover - console entry point
    app()
