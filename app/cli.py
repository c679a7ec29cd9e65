"""The ``farm`` command line: thin commands that parse, load the config and call a ``run`` function."""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn

import typer

from farm.config import ConfigError, FarmConfig, load_config

if TYPE_CHECKING:
    import zenoh

    from app.bus_options import BusRunOptions, RecorderMode
    from app.resume import Resumed

app = typer.Typer(
    add_completion=False, no_args_is_help=True, help="legfarm: evolve walking-robot leg movements."
)

ConfigOption = Annotated[Path | None, typer.Option("--config", "-c", help="run configuration (TOML)")]
SeedOption = Annotated[
    int | None, typer.Option("--seed", help="overrides the seed of the config's run table")
]


def _locators(values: list[str] | None) -> list[str] | None:
    """Each a Zenoh locator, or a usage error that names it (Zenoh would raise from deep inside)."""
    from farm.bus import locator_problem

    for value in values or []:
        problem = locator_problem(value)
        if problem is not None:
            raise typer.BadParameter(
                f"{value!r} is not a Zenoh locator such as tcp/10.0.0.5:7447 ({problem})"
            )
    return values


Endpoints = Annotated[
    list[str] | None,
    typer.Option(help="Zenoh locator, e.g. tcp/10.0.0.5:7447 (repeatable)", callback=_locators),
]
ZenohConfig = Annotated[
    Path | None, typer.Option("--zenoh-config", help="a full Zenoh config (json5): TLS, routers")
]
Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="only the summary and warnings")]
RunKey = Annotated[
    Path | None,
    typer.Option(
        "--run-key",
        help="the run key file (default: $LEGFARM_RUN_KEY, the --secure directory's run.key, "
        "~/.config/legfarm/run.key); only members holding it may join",
    ),
]
OpenBus = Annotated[
    bool, typer.Option("--open", help="no run key: anyone on the bus may join (prints what that allows)")
]
SecureDir = Annotated[
    Path | None,
    typer.Option("--secure", help="a directory made by `farm secure init`: mutual TLS and the ACL"),
]


ExceptionKinds = type[BaseException] | tuple[type[BaseException], ...]
# what ends a command, and how: (exit code, message on stderr; "{exc}" stands for the exception's text)
ExitRules = dict[ExceptionKinds, tuple[int, str]]
ERROR = "error: {exc}"
INTERRUPTED = (130, "interrupted")
ZENOH_FAILED = (1, "error: zenoh: {exc}")


@contextmanager
def _exits(rules: ExitRules) -> Iterator[None]:
    """Where an expected failure ends a command: an exception of a rule's kinds (the first rule that
    matches) prints the rule's message on stderr and exits with its code; any other goes on."""
    try:
        yield
    except BaseException as exc:
        for kinds, (code, message) in rules.items():
            if isinstance(exc, kinds):
                typer.echo(message.format(exc=exc), err=True)
                raise typer.Exit(code) from None
        raise


def _fail(message: str, code: int = 2) -> NoReturn:
    """End the command: ``message`` on stderr, exit code ``code`` (2: it was called wrongly)."""
    typer.echo(message, err=True)
    raise typer.Exit(code)


def _not_both(option: str, given: bool, other: str, other_given: bool) -> None:
    """Refuse two options that exclude each other (exit code 2)."""
    if given and other_given:
        _fail(f"error: give {option} or {other}, not both")


def _zenoh_config(zenoh_config: Path | None, secure: Path | None, role: str) -> Path | None:
    if secure is None:
        return zenoh_config
    _not_both("--zenoh-config", zenoh_config is not None, "--secure", True)
    from app.secure import SecureError, config_file

    with _exits({SecureError: (2, ERROR)}):
        path = config_file(secure, role)
    return path


@app.callback()
def _root() -> None:
    """legfarm: evolve walking-robot leg movements in PyBullet, on one machine or many."""


def _config(path: Path | None, seed: int | None = None) -> FarmConfig:
    """The run configuration of ``path`` (the defaults without one), with ``seed`` if given."""
    if path is None:
        cfg = FarmConfig()
    else:
        with _exits({ConfigError: (2, ERROR)}):
            cfg = load_config(path)
    return cfg if seed is None else cfg.with_seed(seed)


def _logging(quiet: bool) -> None:
    """INFO and up are made, whatever the terminal shows: the run's record keeps them all (/log);
    ``quiet`` only keeps the console to warnings."""
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s", datefmt="%H:%M:%S"
    )
    if quiet:
        for handler in logging.getLogger().handlers:
            handler.setLevel(logging.WARNING)


@app.command()
def evaluate(
    config: ConfigOption = None,
    genomes: Annotated[int, typer.Option("--genomes", "-n", min=1, help="how many random genomes")] = 5,
    length: Annotated[int, typer.Option("--length", min=0, help="genes per random genome")] = 20,
    seed: SeedOption = None,
    reference: Annotated[
        bool, typer.Option("--reference", help="the floor: the reference controller's fitness, RMS, channel")
    ] = False,
    as_json: Annotated[bool, typer.Option("--json", help="with --reference: one JSON object")] = False,
) -> None:
    """Evaluate random genomes on the task and print their fitness (or the reference controller's)."""
    from app.evaluate import run, run_reference

    cfg = _config(config, seed)
    if reference:
        from sim.reference import ReferenceError

        with _exits({ReferenceError: (2, ERROR)}):
            run_reference(cfg, as_json, echo=typer.echo)
        return
    run(cfg, genomes, length, echo=typer.echo)


@app.command()
def coordinator(
    config: Annotated[
        Path | None, typer.Option("--config", "-c", help="run configuration (TOML); required unless --resume")
    ] = None,
    resume: Annotated[
        Path | None,
        typer.Option("--resume", help="go on with this run's record from its last checkpoint (a new file)"),
    ] = None,
    seed: SeedOption = None,
    listen: Endpoints = None,
    connect: Endpoints = None,
    zenoh_config: ZenohConfig = None,
    secure: SecureDir = None,
    local_workers: Annotated[int, typer.Option("--local-workers", min=0, help="start N local workers")] = 0,
    inprocess: Annotated[
        bool, typer.Option("--inprocess", help="evaluate in this process, sequentially")
    ] = False,
    output: Annotated[
        Path | None, typer.Option("--output", "-o", help="the run's MCAP file ({name}, {run})")
    ] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="replace an existing output file")] = False,
    recorder: Annotated[
        str,
        typer.Option(
            "--recorder",
            help="who writes the MCAP: local (a recorder process here), remote (`farm recorder` on another "
            "host) or inline (this process)",
        ),
    ] = "local",
    handover: Annotated[
        float | None,
        typer.Option(
            "--handover",
            min=0.0,
            help="seconds the run's end waits for its recorder to take the rest of the record "
            "(default 120, 60 with the local recorder); past them the run exits 1 saying what is missing",
        ),
    ] = None,
    island: Annotated[
        int | None,
        typer.Option("--island", min=0, help="run one island of a run of several (with --run-base)"),
    ] = None,
    run_base: Annotated[
        str | None, typer.Option("--run-base", help="the run id the islands share (--island)")
    ] = None,
    trust_worker: Annotated[
        list[str] | None,
        typer.Option(
            "--trust-worker",
            hidden=True,
            help="islands: a local worker's id, made by the run's router; its results go unchecked",
        ),
    ] = None,
    run_key: RunKey = None,
    open_bus: OpenBus = False,
    quiet: Quiet = False,
) -> None:
    """Run an evolution: hand genomes to workers over Zenoh (or --inprocess) and report the best."""
    if config is None and resume is None:
        _fail("error: give --config FILE (or --resume RUN.mcap)")
    recorder_mode = _recorder_mode(recorder)
    zenoh_config = _zenoh_config(zenoh_config, secure, "coordinator")
    cfg = _config(config, seed)
    _logging(quiet)
    resumed = (
        None if resume is None else _resumed(resume, cfg if config is not None else None, output, overwrite)
    )
    from app.bus_options import BusRunOptions

    opts = BusRunOptions(
        listen=tuple(listen or ()),
        connect=tuple(connect or ()),
        zenoh_config=zenoh_config,
        local_workers=local_workers,
        quiet=quiet,
        echo=typer.echo,
        output=output,
        overwrite=overwrite,
        secure=secure,
        recorder_mode=recorder_mode,
        handover_seconds=handover,
        run_key=None if inprocess else _run_key(run_key, open_bus, secure, make=True),
        trusted_workers=tuple(trust_worker or ()),
    )
    if inprocess:
        _run_inprocess(cfg, opts, resumed)
    else:
        _run_through_farm(cfg, opts, resumed, island, run_base)


def _run_key(given: Path | None, open_bus: bool, secure: Path | None, make: bool) -> bytes:
    """The run key (app/bus_options.py), or exit code 2 saying why there is none."""
    from app.bus_options import resolve_run_key
    from farm.auth import AuthError

    with _exits({AuthError: (2, ERROR)}):
        return resolve_run_key(given, open_bus, secure, make, typer.echo)
    raise AssertionError("unreachable")


def _recorder_mode(recorder: str) -> RecorderMode:
    """The --recorder value (exit code 2 for one that is not a mode)."""
    from app.bus_options import RecorderMode

    try:
        return RecorderMode(recorder)
    except ValueError:
        modes = ", ".join(m.value for m in RecorderMode)
        _fail(f"error: --recorder {recorder!r}: choose one of {modes}")


def _resumed(resume: Path, cfg: FarmConfig | None, output: Path | None, overwrite: bool) -> Resumed:
    """The next segment of the run recorded in ``resume`` (``cfg``: the configuration given with it)."""
    from app.resume import prepare
    from coordinator.checkpoint import CheckpointError

    with _exits({(CheckpointError, FileExistsError): (2, "error: cannot resume: {exc}")}):
        resumed = prepare(resume, cfg, output, overwrite)
    typer.echo(f"resuming {resume} as run {resumed.run_id}, recording to {resumed.path}")
    return resumed


def _run_failures() -> ExitRules:
    """How a run's expected failures end `farm coordinator`, in process or through the farm."""
    from app.bus_options import RecordIncomplete
    from coordinator.events import RunStalled

    return {
        FileExistsError: (2, ERROR),
        RunStalled: (1, "error: the run stalled and was stopped: {exc}"),
        RecordIncomplete: (1, "error: the record is incomplete: {exc}"),
    }


def _run_inprocess(cfg: FarmConfig, opts: BusRunOptions, resumed: Resumed | None) -> None:
    """The run evaluated in this process (of the options, only what it prints and where it records)."""
    from app.run_inprocess import run

    with _exits(_run_failures()):
        run(
            cfg,
            echo=opts.echo,
            quiet=opts.quiet,
            output=opts.output,
            overwrite=opts.overwrite,
            resumed=resumed,
        )


def _run_through_farm(
    cfg: FarmConfig, opts: BusRunOptions, resumed: Resumed | None, island: int | None, run_base: str | None
) -> None:
    """One coordinator (a resumed one, or one island of a run of several), or every island's."""
    import zenoh

    from app.resume import island_of
    from app.run_bus import run as run_farm
    from farm.bus import island_run_id

    count = (resumed.cfg if resumed is not None else cfg).islands.count
    run_id = None
    if resumed is not None:
        island = island_of(resumed)
    elif island is not None:
        if count < 2 or island >= count or not run_base:
            _fail(
                f"error: --island {island} needs --run-base RUN and [islands] count above it (it is {count})"
            )
        run_id = island_run_id(run_base, island)
    elif count > 1:
        _run_every_island(cfg, opts)
        return
    with _exits({**_run_failures(), zenoh.ZError: ZENOH_FAILED, KeyboardInterrupt: INTERRUPTED}):
        run_farm(cfg, opts, resumed, run_id, island)


def _run_every_island(cfg: FarmConfig, opts: BusRunOptions) -> None:
    import zenoh

    from app.run_islands import run_islands

    with _exits({(ValueError, zenoh.ZError): (2, ERROR), KeyboardInterrupt: INTERRUPTED}):
        failed = run_islands(cfg, opts)
    if failed:
        raise typer.Exit(1)


def _stop_on_signals() -> threading.Event:
    """An event SIGTERM and SIGINT set: a serving command's clean stop."""
    import signal

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def _open_session(cfg: zenoh.Config) -> zenoh.Session:
    import zenoh

    with _exits({zenoh.ZError: ZENOH_FAILED}):
        session = zenoh.open(cfg)
    return session


@app.command()
def router(
    listen: Endpoints = None,
    connect: Endpoints = None,
    zenoh_config: ZenohConfig = None,
    secure: SecureDir = None,
    scouting: Annotated[
        bool, typer.Option("--scouting/--no-scouting", help="answer multicast scouting on the LAN")
    ] = True,
    quiet: Quiet = False,
) -> None:
    """A plain Zenoh router: a site's meeting point for coordinators, workers and recorders, meshed
    with other sites' routers by --connect. Runs until stopped."""
    zenoh_config = _zenoh_config(zenoh_config, secure, "router")
    _logging(quiet)
    from farm.bus import listening_endpoints, session_config

    if not listen and zenoh_config is None:
        listen = ["tcp/0.0.0.0:7447"]
    cfg = session_config("router", listen or [], connect or [], zenoh_config)
    if scouting and zenoh_config is None:  # explicit endpoints turn it off: a LAN router wants it
        cfg.insert_json5("scouting/multicast/enabled", "true")
    stop = _stop_on_signals()
    session = _open_session(cfg)
    try:
        typer.echo(
            f"router {session.zid()} listening on {', '.join(listening_endpoints(session)) or '(nothing)'}"
        )
        while not stop.wait(0.5):  # a timed wait: the signal handler runs between waits
            pass
    finally:
        session.close()


@app.command()
def recorder(
    connect: Endpoints = None,
    listen: Endpoints = None,
    zenoh_config: ZenohConfig = None,
    secure: SecureDir = None,
    run: Annotated[str | None, typer.Option("--run", help="record this run id (default: the newest)")] = None,
    output: Annotated[
        Path | None, typer.Option("--output", "-o", help="the MCAP file (default: the coordinator's choice)")
    ] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="replace an existing output file")] = False,
    prefix: Annotated[str, typer.Option("--prefix", help="key prefix of the farm")] = "farm",
    wait: Annotated[
        float, typer.Option("--wait", min=1.0, help="s to wait for a coordinator before giving up")
    ] = 60.0,
    run_key: RunKey = None,
    open_bus: OpenBus = False,
    quiet: Quiet = False,
) -> None:
    """Write a run's MCAP from the bus: the coordinator's record and the workers' trajectories."""
    # secured, it connects as a coordinator does to a separate router: with the coordinator's certificate
    zenoh_config = _zenoh_config(zenoh_config, secure, "coordinator-client")
    _logging(quiet)
    key = _run_key(run_key, open_bus, secure, make=False)
    from farm.bus import Keys, direct_link_config, session_config
    from farm.heap import keep_freed_memory
    from record.recorder import Recorder, RecorderError

    keep_freed_memory()  # its buffers come and go by the megabyte (farm/heap.py)
    stop = _stop_on_signals()
    if listen and connect and zenoh_config is None:
        # connected to the run's router and listening for workers' trajectory sessions (farm worker
        # --recorder-connect): a peer, which links only where it is told
        import zenoh

        try:
            session = zenoh.open(direct_link_config(listen, connect))
        except zenoh.ZError as exc:  # the port taken, say: the workers' trajectories take the router's way
            typer.echo(f"warning: cannot listen on {', '.join(listen)} ({exc}); the workers' trajectories "
                       "come through the router", err=True)  # fmt: skip
            session = _open_session(session_config("client", [], connect))
    else:
        cfg = session_config("client" if connect else "peer", listen or [], connect or [], zenoh_config)
        session = _open_session(cfg)
    try:
        with _exits({(RecorderError, FileExistsError): (2, ERROR)}):
            got = Recorder(
                session, Keys(prefix), run, output, overwrite, find_timeout=wait, run_key=key
            ).serve(stop)
    finally:
        session.close()
    ts = got.trajectories
    typer.echo(
        f"recorded {got.evaluations} evaluations, {ts['written']} trajectories to {got.path} "
        f"({got.path.stat().st_size / 1e6 if got.path and got.path.exists() else 0:.1f} MB); trajectories "
        f"missing {ts['missing']}, dropped {ts['dropped']}, unclaimed {ts['unclaimed']}"
    )
    if not got.ended:
        _fail(f"warning: run {got.run} did not end while recording; the file holds what came", 1)


@app.command()
def worker(
    connect: Endpoints = None,
    listen: Endpoints = None,
    zenoh_config: ZenohConfig = None,
    secure: SecureDir = None,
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
    exit_after_run: Annotated[
        bool, typer.Option("--exit-after-run", help="stop when the first run served ends")
    ] = False,
    recorder_connect: Annotated[
        list[str] | None,
        typer.Option(
            "--recorder-connect",
            help="a recorder's --listen endpoint: trajectories go there on a session of their own, "
            "past the router (through it while no recorder answers there)",
            callback=_locators,
        ),
    ] = None,
    run_key: RunKey = None,
    open_bus: OpenBus = False,
    quiet: Quiet = False,
) -> None:
    """Serve evaluations to coordinators on the bus until stopped (Ctrl-C)."""
    zenoh_config = _zenoh_config(zenoh_config, secure, "worker")
    key = _run_key(run_key, open_bus, secure, make=False)
    from worker.main import WorkerOptions
    from worker.main import run as run_worker

    _logging(quiet)
    if slots > 1 and fake_eval_time is None:
        _fail("error: --slots needs --fake-eval-time (physics runs one at a time per process)")
    identity = None
    if secure is not None:  # its certificate is for one worker id: the one in its bundle
        from app.secure import SecureError, worker_identity

        if procs > 1 or slots > 1:
            _fail(
                "error: --secure: one worker bundle is one worker: run it with --procs 1 and give "
                "each other process a bundle of its own (farm secure add-worker)"
            )
        procs = 1
        with _exits({SecureError: (2, ERROR)}):
            identity = worker_identity(secure)
    elif given_identity := os.environ.get("LEGFARM_WORKER_IDENTITY"):  # a coordinator's local worker
        from farm.auth import WORKER_IDENTITY_ENV, AuthError, parse_identity

        if procs > 1 or slots > 1:
            _fail(f"error: {WORKER_IDENTITY_ENV} is one worker's identity: run it with --procs 1")
        procs = 1
        with _exits({AuthError: (2, ERROR)}):
            identity = parse_identity(given_identity, WORKER_IDENTITY_ENV)
        os.environ.pop(WORKER_IDENTITY_ENV)  # its private key: for no process this one may start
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
        exit_after_run=exit_after_run,
        run_key=key,
        identity=identity,
        recorder_connect=tuple(recorder_connect or ()),
    )
    run_worker(opts)


@app.command()
def sweep(
    config: Annotated[Path, typer.Argument(help="a run configuration, or an experiment file with [sweep]")],
    out: Annotated[
        Path, typer.Option("--out", "-o", help="folder for DIR/<setting>/<seed>.mcap and the summary")
    ],
    seeds: Annotated[int | None, typer.Option("--seeds", min=1, help="seeds 1..N (default 5)")] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="section.key=v1,v2,... (repeatable; the values make a grid)"),
    ] = None,
    budget_evaluations: Annotated[
        int | None, typer.Option("--budget-evaluations", min=1, help="simulated evaluations per run")
    ] = None,
    budget_seconds: Annotated[
        float | None, typer.Option("--budget-seconds", min=0.1, help="wall time per run")
    ] = None,
    workers: Annotated[
        int | None, typer.Option("--workers", min=1, help="run through the farm with N local workers")
    ] = None,
    inprocess: Annotated[bool, typer.Option("--inprocess", help="evaluate in the sweep's process")] = False,
    quick: Annotated[
        bool, typer.Option("--quick", help="the short form: 2 seeds, 2 settings, a tiny budget (a check)")
    ] = False,
) -> None:
    """Run one configuration over seeds and settings, record every run, compare them (table, plots)."""
    import shlex
    import sys

    from app.compare import write_comparison
    from app.sweep import SweepError, load_sweep, run_sweep

    _not_both("--workers N", workers is not None, "--inprocess", inprocess)
    _not_both(
        "--budget-evaluations", budget_evaluations is not None, "--budget-seconds", budget_seconds is not None
    )
    runner = "farm" if workers is not None else ("inprocess" if inprocess else None)
    stopped = (130, "interrupted: run the same command again to go on where it stopped")
    with _exits({SweepError: (2, ERROR), KeyboardInterrupt: stopped}):
        plan = load_sweep(
            config, set_ or [], seeds, budget_evaluations, budget_seconds, runner, workers, quick
        )
        run_sweep(plan, out, echo=typer.echo)
    command = "farm " + shlex.join(sys.argv[1:]) if sys.argv[1:2] == ["sweep"] else ""
    path, md = write_comparison(out, [s.name for s in plan.settings], list(plan.seeds), plan.levels, command)
    typer.echo(md)
    typer.echo(f"wrote {path} and its plots")


RunFile = Annotated[Path, typer.Argument(help="a run's MCAP file", exists=True, dir_okay=False)]


@app.command()
def inspect(
    paths: Annotated[
        list[Path],
        typer.Argument(help="a run's MCAP file, or its islands' files", exists=True, dir_okay=False),
    ],
    as_json: Annotated[bool, typer.Option("--json", help="one JSON object")] = False,
) -> None:
    """Summarise a recorded run: evaluations, best, terminated fraction, workers, losses. Given the
    files of a run's islands, each one and then the run as a whole."""
    import json

    from record.reader import load_run, run_summary_of, summary

    runs = [load_run(p) for p in paths]
    infos = [summary(r) for r in runs]
    if len(infos) > 1:
        whole = run_summary_of(infos)
        if as_json:
            typer.echo(json.dumps({"files": infos, "run": whole}))
            return
        for info, r in zip(infos, runs, strict=True):
            _print_summary(info, _recorded_task(r))
            typer.echo("")
        width = max(map(len, whole))
        typer.echo("the run as a whole:")
        for key, value in whole.items():
            typer.echo(f"{key:<{width}}  {value}")
        return
    if as_json:
        typer.echo(json.dumps(infos[0]))
        return
    _print_summary(infos[0], _recorded_task(runs[0]))


def _print_summary(info: dict[str, Any], task: dict[str, Any] | None = None) -> None:
    if not info["complete_file"]:
        typer.echo(
            f"note: the file is incomplete ({info['problem']}); `farm log recover` writes an indexed copy"
        )
    genome = info.pop("best_genome")
    per_worker = info.pop("evaluations_per_worker")
    width = max(map(len, info))
    for key, value in info.items():
        typer.echo(f"{key:<{width}}  {value}")
    for worker, n in sorted(per_worker.items()):
        typer.echo(f"{'':<{width}}  {worker}: {n} evaluations")
    if genome is not None:
        typer.echo(f"best genome ({genome['kind']}, {len(genome['joints'])} genes):")
        from farm.codec import genome_rows

        name = _gene_namer(genome["kind"], task)
        for j, row in zip(genome["joints"], genome_rows(genome), strict=True):
            typer.echo(f"  {name(j)}: " + ", ".join(f"{v:.6g}" for v in row))


def _recorded_task(run: Any) -> dict[str, Any] | None:
    try:
        task = run.task()
    except ValueError:  # damaged metadata: the summary still prints, genes by plain id
        return None
    return task if isinstance(task, dict) else None


def _gene_namer(kind: str, task: dict[str, Any] | None) -> Callable[[int], str]:
    """How ``farm inspect`` names a gene: a gait gene by what it drives, any other by its joint."""
    if kind == "gait" and task is not None:
        from farm.config import ConfigError, task_from_dict
        from farm.gait import gene_name
        from farm.task import WalkTask

        try:
            walk = task_from_dict(task, "the record")
        except (ConfigError, ValueError, TypeError, KeyError):  # a damaged description: plain ids
            walk = None
        if isinstance(walk, WalkTask):
            return lambda j: (
                f"gene {j}, {gene_name(j, walk)}" if 0 <= j < walk.bounds.n_joints else f"gene {j}"
            )
    return lambda j: f"joint {j}"


@app.command()
def report(
    paths: Annotated[
        list[Path],
        typer.Argument(help="a run's MCAP file, or its islands' files", exists=True, dir_okay=False),
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="folder for the PNGs and index.md")] = Path(
        "report"
    ),
) -> None:
    """Write PNG plots of a run (convergence, termination, throughput, best trajectory and forces);
    of several islands' files, each island's and the run as a whole."""
    from app.report import write_islands_report, write_report

    written = write_report(paths[0], out) if len(paths) == 1 else write_islands_report(paths, out)
    for p in written:
        typer.echo(str(p))


@app.command()
def replay(
    path: RunFile,
    best: Annotated[bool, typer.Option("--best", help="the best complete evaluation (default)")] = False,
    eval_id: Annotated[int | None, typer.Option("--eval", help="this evaluation id")] = None,
    gif: Annotated[Path | None, typer.Option("--gif", help="write an animated GIF here (headless)")] = None,
    gui: Annotated[
        bool, typer.Option("--gui", help="show it in PyBullet's window (needs a display)")
    ] = False,
) -> None:
    """Re-simulate a recorded genome, check that its fitness matches the log, and show it moving."""
    from app.replay import ReplayError, render_gif, show_gui
    from app.replay import replay as run_replay

    _not_both("--best", best, "--eval", eval_id is not None)
    with _exits({ReplayError: (2, ERROR)}):
        r, task, genome = run_replay(path, eval_id)
    if eval_id is not None and r.eval_id != eval_id:
        typer.echo(f"evaluation {eval_id} was answered from the cache with evaluation {r.eval_id}'s result")
    verdict = "matches" if r.exact else "DIFFERS from"
    typer.echo(
        f"evaluation {r.eval_id}: re-simulated fitness {r.reproduced!r} {verdict} the recorded {r.recorded!r}"
    )
    if gui:
        if not os.environ.get("DISPLAY"):
            _fail("error: --gui needs a display (DISPLAY is not set); use --gif")
        show_gui(task, genome)
    out = gif if gif is not None else (None if gui else path.with_suffix(f".eval{r.eval_id}.gif"))
    if out is not None:
        frames = render_gif(task, genome, out)
        typer.echo(f"wrote {out} ({frames} frames)")
    if not r.exact:
        raise typer.Exit(1)


@app.command()
def rerun(
    path: RunFile,
    simulate: Annotated[bool, typer.Option("--simulate", help="simulate every result again")] = False,
) -> None:
    """Drive a fresh engine through a recorded run, call by call, and check it ends the same."""
    from app.rerun import RerunError
    from app.rerun import rerun as run_rerun

    with _exits({RerunError: (1, ERROR)}):
        r = run_rerun(path, simulate)
    how = f"{r.simulated} simulated again" if simulate else "with the recorded results"
    typer.echo(f"replayed {r.calls} engine calls ({r.tells} results told, {how})")
    typer.echo(f"best fitness {r.best_fitness!r}; the run recorded {r.recorded_best!r}")
    typer.echo(f"state digest {r.digest}; the run recorded {r.recorded_digest}")
    typer.echo("the same run, bit for bit" if r.same else "DIFFERENT from the recorded run")
    if not r.same:
        raise typer.Exit(1)


log_app = typer.Typer(no_args_is_help=True, help="Maintenance of run files.")
app.add_typer(log_app, name="log")


@log_app.command("recover")
def log_recover(
    broken: RunFile,
    fixed: Annotated[Path, typer.Argument(help="where to write the complete, indexed copy")],
) -> None:
    """Write a complete, indexed MCAP file from what is readable in a damaged or unfinished one."""
    from record.reader import recover

    if fixed.exists():
        _fail(f"error: {fixed} exists; choose another name")
    r = recover(broken, fixed)
    state = "was complete" if r.was_complete else f"was incomplete ({r.problem})"
    typer.echo(f"{broken} {state}: wrote {r.messages} messages and {r.metadata} metadata records to {fixed}")


secure_app = typer.Typer(no_args_is_help=True, help="A TLS deployment: certificates, Zenoh configs, an ACL.")
app.add_typer(secure_app, name="secure")


@secure_app.command("init")
def secure_init(
    directory: Annotated[Path, typer.Argument(help="a new directory for the CA, certificates and configs")],
    host: Annotated[
        list[str] | None,
        typer.Option("--host", help="name or address workers reach the coordinator at (repeatable)"),
    ] = None,
    port: Annotated[int, typer.Option("--port", min=1, max=65535, help="the coordinator's TLS port")] = 7447,
    days: Annotated[int, typer.Option("--days", min=1, help="how long the certificates are valid")] = 825,
    prefix: Annotated[str, typer.Option("--prefix", help="key prefix of the farm (the ACL's keys)")] = "farm",
    workers: Annotated[
        int, typer.Option("--workers", min=0, help="worker bundles to make (one per worker process)")
    ] = 2,
) -> None:
    """Make a CA, certificates, a run key, a bundle per worker and Zenoh configs for mutual TLS with an
    ACL that binds each worker's certificate to its own worker id (deploy/README.md)."""
    from app.secure import SecureError, init

    with _exits({SecureError: (2, ERROR)}):
        written = init(directory, host or ["localhost"], port, days, prefix, workers)
    typer.echo(f"wrote {len(written)} files and bundles to {directory}:")
    for path in written:
        typer.echo(f"  {path.relative_to(directory)}")
    typer.echo(
        "copy one bundle (workers/wK, whole) to each worker process's host, never ca.key; run "
        "`farm coordinator --secure DIR` and `farm worker --secure workers/wK`"
    )


@secure_app.command("add-worker")
def secure_add_worker(
    directory: Annotated[Path, typer.Argument(help="a directory made by `farm secure init`")],
) -> None:
    """One more worker bundle, and the ACL rewritten to admit it (restart the coordinator to read it)."""
    from app.secure import SecureError, add_worker

    with _exits({SecureError: (2, ERROR)}):
        bundle = add_worker(directory)
    typer.echo(
        f"wrote {bundle}: copy it to the worker's host; the coordinator reads the new ACL at its start"
    )
