"""Run configuration: TOML in ``configs/`` parsed into frozen dataclasses, validated once at load.

Every error names the file, the ``[section] key``, the value and what is allowed. Overrides are made by
copy (:func:`dataclasses.replace`), never by mutation.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import typing
from dataclasses import dataclass, field
from enum import Enum, StrEnum
from pathlib import Path
from typing import Any

from farm.gait import INIT_GAITS
from farm.genome import GenomeKind
from farm.geometry import MOUNTS_Y
from farm.task import (
    ChannelSpec,
    EvalTask,
    GaitMode,
    HexapodSpec,
    LegSpec,
    SimSettings,
    Task,
    TaskKind,
    TrajectorySpec,
    WalkSpec,
    WalkTask,
    task_of,
)


class ConfigError(ValueError):
    """A configuration that cannot be used; the message says where and why."""


class Optimizer(StrEnum):
    GP = "gp"  # the seed paper's steady-state GP (coordinator/engine.py)
    CMAES = "cmaes"  # a modern baseline: CMA-ES over fixed-time B-spline values (coordinator/cmaes.py)


@dataclass(frozen=True)
class RunSettings:
    name: str = "leg"
    seed: int = 1
    genome: GenomeKind = GenomeKind.INSTRUCTIONS
    optimizer: Optimizer = Optimizer.GP


@dataclass(frozen=True)
class CmaesConfig:
    """The CMA-ES baseline: each joint's force curve is a B-spline through ``control_points`` values
    at fixed, evenly spaced times (plus the fixed zeros at 0 and t_end); CMA-ES searches the values."""

    control_points: int = 8  # per joint
    sigma0: float = 0.1  # initial step size, as a fraction of each joint's max force
    popsize: int = 0  # 0: CMA-ES's default, 4 + 3 ln(dimension)


@dataclass(frozen=True)
class EngineConfig:
    """The GP run of Table 1 and section 4 (see docs/algorithm.md for the exact semantics)."""

    population: int = 600
    queue_fraction: float = 0.8  # result queue capacity, as a fraction of the population (section 4)
    tournament_size: int = 4
    init_length_min: int = 5  # genes of a random initial genome, uniform in [min, max]
    init_length_max: int = 40
    p_micro_mutation: float = 0.45
    p_macro_mutation: float = 0.45
    p_micro_crossover: float = 0.3
    p_macro_crossover: float = 0.3
    p_homologous_crossover: float = 0.3
    mutation_sigma: float = 1.0  # micro-mutation's step: in the element's units, or see mutation_scale
    # issue 13, docs/algorithm.md "Step sizes": Table 1 is absolute / none / 1.0 / random
    mutation_scale: str = "absolute"  # "absolute": in the element's units; "range": a share of its range
    # "one_fifth": Rechenberg's 1/5 rule on micro-mutation's success; "self": each individual's own step
    sigma_adaptation: str = "none"
    sigma_window: int = 50  # micro-mutated offspring between two step-size adaptations
    init_force: float = 1.0  # initial and inserted genes' forces: uniform within this share of the limit
    insertion: str = "random"  # macro-mutation's growth: "random" gene, or "split" an existing one
    # a shared-gait walk's initial phase offsets: "random", or a "tripod" / "wave" pattern (docs/tasks.md)
    init_gait: str = "random"
    adaptive_rates: bool = False
    rate_min: float = 0.05
    rate_max: float = 0.95
    rate_memory: float = 0.02  # weight of one offspring's outcome in an operator's success average
    adaptive_channel: bool = False
    target_terminated: float = 0.5  # wanted fraction of prematurely terminated evaluations
    channel_min: float = 0.01
    channel_max: float = 1.0
    channel_step: float = 0.05  # relative change of the width per adaptation
    channel_window: int = 50  # evaluations between adaptations
    bound: bool = (
        False  # stop a run once its error sum passes the queue's bound level (exact, docs/algorithm.md)
    )
    bound_quantile: float = 1.0  # the level: this quantile of the queue's exact scores (1: the worst)
    cache_size: int = 10_000  # evaluated genomes remembered, so that a clone is not simulated again; 0: off
    max_consecutive_losses: int = (
        0  # lost evaluations in a row before the run stops as stalled; 0: population
    )
    max_tournaments: int = 10_000
    max_evaluations: int = 0  # 0: no limit
    max_wall_time: float = 0.0  # seconds; 0: no limit
    target_fitness: float = -1.0  # stop once the honest best is at or below; negative: no target

    @property
    def queue_capacity(self) -> int:
        return max(self.tournament_size, round(self.queue_fraction * self.population))

    @property
    def stall_limit(self) -> int:
        return self.max_consecutive_losses or self.population


@dataclass(frozen=True)
class FarmSettings:
    """How the coordinator runs the farm over Zenoh (docs/protocol.md)."""

    prefix: str = "farm"
    long_poll: float = 1.0  # s an idle worker's request may be held until work appears
    min_deadline: float = 2.0  # s; an evaluation not back within its deadline goes to another worker
    deadline_factor: float = 20.0  # deadline = max(min_deadline, factor x mean evaluation time)
    max_attempts: int = 5  # dispatches of one evaluation before it is given up as lost
    worker_lease_ms: int = 3000  # lease local workers announce: a silent one is dropped after this
    # queries a second a coordinator aims at: past it, workers are asked to take tasks in batches (one
    # query for several evaluations). A query costs a coordinator more than a result does, and on
    # cores it shares with its workers what it spends they lack (make demo: benchmarks/demo.py). A
    # generational optimiser's (CMA-ES) batch is its generation at any rate (each worker gets its part)
    query_rate: float = 50.0
    # verification (coordinator/verify.py): results evaluated again by another worker before use
    verify_bests: bool = True  # every result that would be a new best
    verify_fraction: float = 0.02  # and this share of the others, drawn at random
    verify_tolerance: float = 1e-9  # relative difference of two errors that still agree
    # the results of the coordinator's own --local-workers are not checked (the same build on the same
    # host: a check between them shows nothing, and a held best holds up a CMA-ES generation); true
    # checks them too, as a test of the simulation's determinism on this host
    verify_local_workers: bool = False


@dataclass(frozen=True)
class RecordSettings:
    """The run's MCAP file (docs/recording.md)."""

    output: str = ""  # path; "{name}" and "{run}" are filled in; empty: no file unless --output
    trajectories: bool = True  # every evaluation's trajectory, not only the evaluation record
    flush_every: int = 200  # evaluations between flushes (what a killed coordinator can lose)
    flush_seconds: float = 1.0  # the file on disk holds every result more than about this old (2 s at most)
    overwrite: bool = False
    compression: str = "zstd"  # chunk compression: "zstd" (smallest), "lz4" (twice as fast), "none"
    checkpoint_seconds: float = 30.0  # s between checkpoints of the whole state (--resume); 0: only at exit
    # a recorder process (record/feed.py): record items it may fall behind by before no new work
    # goes out (back-pressure; about 0.4 KB each, so the default holds about 80 MB)
    max_backlog: int = 200_000


@dataclass(frozen=True)
class IslandSettings:
    """Several coordinators, one population each, exchanging their best (docs/algorithm.md, "Islands")."""

    count: int = 1  # islands of the run; 1: one population, no migration
    migration_interval: int = 200  # tournaments of an island between two emigrations
    migrants: int = 2  # its best genomes sent each time; each replaces an offspring where it arrives
    topology: str = "ring"  # "ring": to the next island; "all": to every other island


@dataclass(frozen=True)
class FarmConfig:
    run: RunSettings = field(default_factory=RunSettings)
    task: Task = field(default_factory=EvalTask)
    engine: EngineConfig = field(default_factory=EngineConfig)
    farm: FarmSettings = field(default_factory=FarmSettings)
    record: RecordSettings = field(default_factory=RecordSettings)
    cmaes: CmaesConfig = field(default_factory=CmaesConfig)
    islands: IslandSettings = field(default_factory=IslandSettings)
    source: str = "<defaults>"

    def with_seed(self, seed: int) -> FarmConfig:
        return dataclasses.replace(self, run=dataclasses.replace(self.run, seed=seed))


# (lower, upper, lower_inclusive, upper_inclusive); None for an open side.
Range = tuple[float | None, float | None, bool, bool]
POSITIVE: Range = (0.0, None, False, True)
NON_NEGATIVE: Range = (0.0, None, True, True)
UNIT: Range = (0.0, 1.0, True, True)  # probabilities and shares

RANGES: dict[str, dict[str, Range]] = {
    "run": {"seed": (0, 2**63 - 1, True, True)},
    "leg": {
        "coxa_length": POSITIVE,
        "femur_length": POSITIVE,
        "tibia_length": POSITIVE,
        "coxa_mass": POSITIVE,
        "femur_mass": POSITIVE,
        "tibia_mass": POSITIVE,
        "radius": POSITIVE,
        "max_force": POSITIVE,
        "joint_damping": NON_NEGATIVE,
        "joint_lower": (-math.pi, math.pi, True, True),
        "joint_upper": (-math.pi, math.pi, True, True),
    },
    "trajectory": {
        "delay": NON_NEGATIVE,
        "accel": NON_NEGATIVE,
        "cruise": NON_NEGATIVE,
        "decel": NON_NEGATIVE,
    },
    "channel": {"width": POSITIVE, "check_interval": NON_NEGATIVE},
    "hexapod": {
        "tolerance": (0.0, 0.5, True, False),
        "body_size": (0.01, 2.0, True, True),
        "body_mass": (0.01, 1000.0, True, True),
        "robot_seed": (0, 2**31 - 1, True, True),
    },
    "walk": {
        "direction": (-360.0, 360.0, True, True),
        "robots": (1, 64, True, True),
        "min_height": NON_NEGATIVE,
        "max_tilt": (0.0, 180.0, False, True),
        "fall_penalty": (0.0, 1e6, True, True),
        "energy_weight": (0.0, 1e6, True, True),
        "period_min": (0.01, 60.0, True, True),
        "period_max": (0.01, 60.0, True, True),
    },
    "sim": {
        "dt": (0.0, 0.1, False, True),
        "t_end": (0.0, 600.0, False, True),
        "record_every": (1, None, True, True),
    },
    "genome": {"max_genes": (1, 250_000, True, True)},  # a genome must fit a work reply (farm/wire.py)
    "engine": {
        "population": (4, 10_000_000, True, True),
        "queue_fraction": (0.0, 1.0, False, True),
        "tournament_size": (4, 1000, True, True),  # 2 parents and 2 replaced must be different
        "init_length_min": (0, None, True, True),
        "init_length_max": (0, None, True, True),
        "p_micro_mutation": UNIT,
        "p_macro_mutation": UNIT,
        "p_micro_crossover": UNIT,
        "p_macro_crossover": UNIT,
        "p_homologous_crossover": UNIT,
        "mutation_sigma": NON_NEGATIVE,
        "sigma_window": (1, None, True, True),
        "init_force": UNIT,
        "rate_min": UNIT,
        "rate_max": UNIT,
        "rate_memory": (0.0, 1.0, False, True),
        "target_terminated": UNIT,
        "channel_min": POSITIVE,
        "channel_max": POSITIVE,
        "channel_step": (0.0, 1.0, False, False),
        "channel_window": (1, None, True, True),
        "bound_quantile": (0.0, 1.0, False, True),
        "cache_size": (0, 10_000_000, True, True),
        "max_consecutive_losses": (0, None, True, True),
        "max_tournaments": (1, None, True, True),
        "max_evaluations": (0, None, True, True),
        "max_wall_time": NON_NEGATIVE,
    },
    "farm": {
        "long_poll": (0.0, 60.0, False, True),
        "min_deadline": (0.0, None, False, True),
        "deadline_factor": (1.0, None, True, True),
        "max_attempts": (1, 1000, True, True),
        "worker_lease_ms": (500, 600_000, True, True),
        "query_rate": (1.0, None, True, True),
        "verify_fraction": UNIT,
        "verify_tolerance": UNIT,
    },
    "record": {
        "flush_every": (1, None, True, True),
        "flush_seconds": (0.0, None, False, True),
        "checkpoint_seconds": (0.0, None, True, True),
        "max_backlog": (1000, None, True, True),
    },
    "islands": {
        "count": (1, 64, True, True),
        "migration_interval": (1, None, True, True),
        "migrants": (1, 1000, True, True),
    },
    "cmaes": {
        "control_points": (1, 1000, True, True),
        "sigma0": (0.0, 10.0, False, True),
        "popsize": (0, 1_000_000, True, True),
    },
}


def _describe(r: Range) -> str:
    lo, hi, lo_in, hi_in = r
    left = "(-inf" if lo is None else ("[" if lo_in else "(") + f"{lo:g}"
    right = "inf)" if hi is None else f"{hi:g}" + ("]" if hi_in else ")")
    return f"{left}, {right}"


def _in_range(x: float, r: Range) -> bool:
    lo, hi, lo_in, hi_in = r
    if lo is not None and (x < lo or (x == lo and not lo_in)):
        return False
    return not (hi is not None and (x > hi or (x == hi and not hi_in)))


class _Loader:
    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, section: str, key: str | None, msg: str) -> typing.NoReturn:
        where = f"[{section}] {key}" if key else f"[{section}]"
        raise ConfigError(f"{self.source}: {where}: {msg}")

    def coerce(self, section: str, key: str, value: Any, hint: Any) -> Any:
        origin = typing.get_origin(hint)
        if hint is bool:
            if not isinstance(value, bool):
                self.fail(section, key, f"{value!r} must be true or false")
            return value
        if hint is int:
            if isinstance(value, bool) or not isinstance(value, int):
                self.fail(section, key, f"{value!r} must be an integer")
            return self.check_range(section, key, value)
        if hint is float:
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                self.fail(section, key, f"{value!r} must be a finite number")
            return self.check_range(section, key, float(value))
        if hint is str:
            if not isinstance(value, str):
                self.fail(section, key, f"{value!r} must be a string")
            return value
        if isinstance(hint, type) and issubclass(hint, Enum):
            allowed = [m.value for m in hint]
            if value not in allowed:
                self.fail(section, key, f"{value!r} is not one of {', '.join(map(repr, allowed))}")
            return hint(value)
        if origin is tuple:
            args = typing.get_args(hint)
            if not isinstance(value, list):
                self.fail(section, key, f"{value!r} must be a list")
            if len(args) == 2 and args[1] is Ellipsis:
                args = (args[0],) * len(value)
            if len(value) != len(args):
                self.fail(section, key, f"{value!r} must have {len(args)} entries")
            return tuple(self.coerce(section, key, v, a) for v, a in zip(value, args, strict=True))
        raise TypeError(f"config field type {hint!r} not handled")  # a programming error, not bad input

    def check_range(self, section: str, key: str, value: float) -> float:
        r = RANGES.get(section, {}).get(key)
        if r is not None and not _in_range(value, r):
            self.fail(section, key, f"{value!r} is outside the allowed range {_describe(r)}")
        return value

    def build(self, cls: type, table: Any, section: str, skip: tuple[str, ...] = ()) -> Any:
        if not isinstance(table, dict):
            self.fail(section, None, "must be a table")
        hints = typing.get_type_hints(cls)
        names = [f.name for f in dataclasses.fields(cls) if f.name not in skip]
        unknown = sorted(set(table) - set(names))
        if unknown:
            self.fail(section, unknown[0], f"unknown key; known keys are {', '.join(names)}")
        kwargs = {k: self.coerce(section, k, v, hints[k]) for k, v in table.items()}
        return cls(**kwargs)

    def only_key(self, data: dict[str, Any], section: str, key: str, default: Any, hint: Any) -> Any:
        """The value of ``key`` in a section that has no other key (``default`` where it is not given)."""
        table = data.get(section, {})
        if not isinstance(table, dict):
            self.fail(section, None, "must be a table")
        unknown = sorted(set(table) - {key})
        if unknown:
            self.fail(section, unknown[0], f"unknown key; known keys are {key}")
        return self.coerce(section, key, table.get(key, default), hint)


def load_config(path: str | Path) -> FarmConfig:
    """Read and validate a TOML run configuration; raises :class:`ConfigError` naming what is wrong."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return config_from_dict(data, str(path))


SECTIONS = (
    "run", "task", "leg", "trajectory", "channel", "hexapod", "walk", "sim", "genome", "engine", "farm",
    "record", "cmaes", "islands",
)  # fmt: skip
LEG_ONLY = ("trajectory", "channel")  # sections a walk has no use for
WALK_ONLY = ("hexapod", "walk")


MAX_STEPS = 1_000_000  # steps of one evaluation: a bound on what a task may ask a worker to simulate


def _task_kind(ld: _Loader, data: dict[str, Any]) -> TaskKind:
    kind: TaskKind = ld.only_key(data, "task", "kind", TaskKind.LEG_TRAJECTORY.value, TaskKind)
    wrong = LEG_ONLY if kind is TaskKind.HEXAPOD_WALK else WALK_ONLY
    for section in wrong:
        if section in data:
            ld.fail(section, None, f"has no meaning for a {kind.value} task ([task] kind)")
    return kind


def _task(ld: _Loader, data: dict[str, Any]) -> Task:
    if _task_kind(ld, data) is TaskKind.HEXAPOD_WALK:
        return _walk_task(ld, data)
    return _leg_task(ld, data)


def _sim(ld: _Loader, data: dict[str, Any], default: SimSettings) -> SimSettings:
    table = data.get("sim", {})
    if not isinstance(table, dict):
        ld.fail("sim", None, "must be a table")
    given = ld.build(SimSettings, table, "sim")
    sim = dataclasses.replace(default, **{k: getattr(given, k) for k in table})
    if sim.t_end < sim.dt:
        ld.fail("sim", "t_end", f"{sim.t_end} must be at least one step (dt = {sim.dt})")
    if sim.n_steps > MAX_STEPS:
        ld.fail(
            "sim",
            "dt",
            f"t_end / dt = {sim.n_steps} steps, more than the {MAX_STEPS:,} an evaluation may take",
        )
    return sim


def _max_genes(ld: _Loader, data: dict[str, Any], default: int) -> int:
    max_genes: int = ld.only_key(data, "genome", "max_genes", default, int)
    return max_genes


def _leg_spec(ld: _Loader, data: dict[str, Any]) -> LegSpec:
    leg: LegSpec = ld.build(LegSpec, data.get("leg", {}), "leg")
    for i, (lo, hi) in enumerate(zip(leg.joint_lower, leg.joint_upper, strict=True)):
        if lo >= hi:
            ld.fail("leg", "joint_lower", f"joint {i}: lower limit {lo} must be below upper limit {hi}")
    return leg


def _walk_task(ld: _Loader, data: dict[str, Any]) -> WalkTask:
    defaults = WalkTask()
    hexapod = ld.build(HexapodSpec, data.get("hexapod", {}), "hexapod", skip=("leg",))
    hexapod = dataclasses.replace(hexapod, leg=_leg_spec(ld, data))
    if hexapod.body_size[1] < 2 * (MOUNTS_Y[0] + hexapod.leg.radius):
        ld.fail(
            "hexapod", "body_size", f"its length (y) must hold the legs mounted at y = 0, +-{MOUNTS_Y[0]} m"
        )
    walk: WalkSpec = ld.build(WalkSpec, data.get("walk", {}), "walk")
    if walk.period_min > walk.period_max:
        ld.fail("walk", "period_min", f"{walk.period_min} exceeds period_max {walk.period_max}")
    standing = hexapod.leg.femur_length + hexapod.leg.tibia_length
    if walk.min_height >= standing:
        ld.fail("walk", "min_height", f"{walk.min_height} m: the robot stands at most {standing:g} m high")
    sim = _sim(ld, data, defaults.sim)
    if sim.n_steps * walk.robots > MAX_STEPS:
        ld.fail(
            "walk",
            "robots",
            f"{walk.robots} robots x {sim.n_steps} steps, more than the {MAX_STEPS:,} an evaluation may take",
        )
    return WalkTask(hexapod=hexapod, walk=walk, sim=sim, max_genes=_max_genes(ld, data, defaults.max_genes))


def _leg_task(ld: _Loader, data: dict[str, Any]) -> EvalTask:
    leg = _leg_spec(ld, data)
    trajectory = ld.build(TrajectorySpec, data.get("trajectory", {}), "trajectory")
    channel = ld.build(ChannelSpec, data.get("channel", {}), "channel")
    sim = _sim(ld, data, SimSettings())
    max_genes = _max_genes(ld, data, EvalTask().max_genes)
    return EvalTask(leg=leg, trajectory=trajectory, channel=channel, sim=sim, max_genes=max_genes)


def task_from_dict(d: Any, source: str) -> Task:
    """A task description as it travels (``to_dict`` of a task), checked with the config's own ranges;
    :class:`ConfigError` names what is wrong (workers get theirs from the bus)."""
    if not isinstance(d, dict):
        raise ConfigError(f"{source}: a task description must be a map")
    kind = d.get("kind", TaskKind.LEG_TRAJECTORY.value)
    ld = _Loader(source)
    if kind == TaskKind.HEXAPOD_WALK.value:
        parts: tuple[str, ...] = ("hexapod", "walk", "sim")  # fmt: skip
    elif kind == TaskKind.LEG_TRAJECTORY.value and "kind" not in d:
        parts = ("leg", "trajectory", "channel", "sim")
    else:
        allowed = ", ".join(repr(k.value) for k in TaskKind if k is not TaskKind.LEG_TRAJECTORY)
        raise ConfigError(f"{source}: task kind {kind!r} is unknown; known: {allowed} or none (the leg)")
    unknown = sorted(set(d) - set(parts) - {"max_genes", "kind"})
    if unknown:
        raise ConfigError(f"{source}: unknown part {unknown[0]!r}")
    data: dict[str, Any] = {k: d[k] for k in parts if k in d}
    if "max_genes" in d:
        data["genome"] = {"max_genes": d["max_genes"]}
    for section in data:
        if not isinstance(data[section], dict):
            ld.fail(section, None, "must be a table")
    if kind == TaskKind.HEXAPOD_WALK.value:
        hexapod = dict(data.get("hexapod", {}))
        if "leg" in hexapod:
            data["leg"] = hexapod.pop("leg")
            if not isinstance(data["leg"], dict):
                ld.fail("hexapod", "leg", "must be a table")
        data["hexapod"] = hexapod
        data["task"] = {"kind": kind}
    return _task(ld, data)


def config_from_dict(data: dict[str, Any], source: str = "<dict>") -> FarmConfig:
    """A parsed TOML configuration (its tables as dictionaries) checked and turned into a
    :class:`FarmConfig`; :class:`ConfigError` names ``source``, the ``[section] key`` and what is allowed."""
    ld = _Loader(source)
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise ConfigError(
            f"{source}: [{unknown[0]}]: unknown section; known sections are {', '.join(SECTIONS)}"
        )
    run = ld.build(RunSettings, data.get("run", {}), "run")
    task = _task(ld, data)
    engine = ld.build(EngineConfig, data.get("engine", {}), "engine")
    run = _fitting_genome(ld, data, run, task)
    if isinstance(task, WalkTask):
        engine = _walk_engine(ld, run, engine)
    _check_initial_genomes(ld, engine, task)
    _check_engine(ld, engine, task.channel)
    farm = _farm_settings(ld, data)
    record = _record_settings(ld, data)
    cmaes = ld.build(CmaesConfig, data.get("cmaes", {}), "cmaes")
    if run.optimizer is Optimizer.CMAES:
        run, engine = _cmaes_baseline(ld, data, run, engine, task.channel)
    islands = _island_settings(ld, data, run, engine)
    return FarmConfig(
        run=run,
        task=task,
        engine=engine,
        farm=farm,
        record=record,
        cmaes=cmaes,
        islands=islands,
        source=source,
    )


def _fitting_genome(ld: _Loader, data: dict[str, Any], run: RunSettings, task: Task) -> RunSettings:
    """``run`` with the task's first genome kind where ``[run] genome`` is not given and the default
    does not fit; fails where the GP would search a genome the task does not take (the CMA-ES baseline
    sets its own)."""
    kinds = task.bounds.kinds
    if "genome" not in data.get("run", {}) and run.genome not in kinds:
        run = dataclasses.replace(run, genome=kinds[0])  # a walk's genome is a gait unless said
    if run.genome not in kinds and run.optimizer is Optimizer.GP:
        allowed = " or ".join(repr(k.value) for k in kinds)
        ld.fail(
            "run",
            "genome",
            f"{run.genome.value!r} does not fit a {task.kind.value} task, which takes {allowed}",
        )
    return run


def _walk_engine(ld: _Loader, run: RunSettings, engine: EngineConfig) -> EngineConfig:
    """A walk's engine: no fitness target, the GP, and no bound."""
    if engine.target_fitness >= 0:  # a walk's fitness is signed: a target there would mean little
        ld.fail("engine", "target_fitness", "a walk's fitness is minus metres walked: no target for walks")
    if run.optimizer is not Optimizer.GP:
        ld.fail("run", "optimizer", "the CMA-ES baseline searches the leg's force curves; a walk needs 'gp'")
    # a walk's score is final when it ends (complete or fallen): there is no error sum to bound
    return dataclasses.replace(engine, bound=False)


def _check_initial_genomes(ld: _Loader, engine: EngineConfig, task: Task) -> None:
    """The initial genomes' gait and lengths fit the task and its ``[genome] max_genes``."""
    max_genes = task.max_genes
    shared_gait = isinstance(task, WalkTask) and task.walk.gait is GaitMode.SHARED
    if engine.init_gait != "random" and not shared_gait:
        ld.fail("engine", "init_gait", "sets phase offsets: only a walk with [walk] gait = 'shared' has them")
    if engine.init_length_min > engine.init_length_max:
        ld.fail(
            "engine",
            "init_length_min",
            f"{engine.init_length_min} exceeds init_length_max {engine.init_length_max}",
        )
    if engine.init_length_max > max_genes:
        ld.fail(
            "engine", "init_length_max", f"{engine.init_length_max} exceeds [genome] max_genes {max_genes}"
        )
    if engine.init_gait != "random" and engine.init_length_max + 6 > max_genes:  # its six offset genes
        ld.fail(
            "engine",
            "init_gait",
            f"adds an offset gene per leg: init_length_max {engine.init_length_max} + 6 exceeds "
            f"the walk's max_genes {max_genes}",
        )


# engine keys whose value is a string naming one of a few ways (the loader checks only its type)
ENGINE_CHOICES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("mutation_scale", ("absolute", "range")),
    ("sigma_adaptation", ("none", "one_fifth", "self")),
    ("insertion", ("random", "split")),
    ("init_gait", tuple(INIT_GAITS)),
)


def _check_engine(ld: _Loader, engine: EngineConfig, channel: ChannelSpec) -> None:
    """The engine's named choices, its rate and channel-width limits and its queue's capacity."""
    for key, options in ENGINE_CHOICES:
        if getattr(engine, key) not in options:
            ld.fail("engine", key, f"{getattr(engine, key)!r} is not one of {', '.join(map(repr, options))}")
    if engine.rate_min > engine.rate_max:
        ld.fail("engine", "rate_min", f"{engine.rate_min} exceeds rate_max {engine.rate_max}")
    if not engine.channel_min <= channel.width <= engine.channel_max:
        ld.fail("channel", "width", f"{channel.width} must lie in [engine] channel_min..channel_max")
    if engine.queue_capacity > engine.population:
        ld.fail("engine", "queue_fraction", "the result queue cannot hold more than the population")


def _farm_settings(ld: _Loader, data: dict[str, Any]) -> FarmSettings:
    farm: FarmSettings = ld.build(FarmSettings, data.get("farm", {}), "farm")
    if not farm.prefix or any(c in farm.prefix for c in "*$?#") or farm.prefix.strip("/") != farm.prefix:
        ld.fail("farm", "prefix", f"{farm.prefix!r} must be a Zenoh key without wildcards or edge slashes")
    return farm


def _record_settings(ld: _Loader, data: dict[str, Any]) -> RecordSettings:
    record: RecordSettings = ld.build(RecordSettings, data.get("record", {}), "record")
    if record.compression not in ("zstd", "lz4", "none"):
        ld.fail("record", "compression", f"{record.compression!r} is not one of 'zstd', 'lz4', 'none'")
    try:
        record.output.format(name="x", run="x")
    except (KeyError, IndexError, ValueError) as exc:
        ld.fail("record", "output", f"{record.output!r} may only use {{name}} and {{run}} ({exc})")
    return record


def _cmaes_baseline(
    ld: _Loader, data: dict[str, Any], run: RunSettings, engine: EngineConfig, channel: ChannelSpec
) -> tuple[RunSettings, EngineConfig]:
    """The run and the engine of the CMA-ES baseline: a spline genome, complete evaluations, no bound."""
    if data.get("run", {}).get("genome", "spline") != "spline":
        ld.fail("run", "genome", "the CMA-ES baseline searches B-spline force curves: 'spline'")
    run = dataclasses.replace(run, genome=GenomeKind.SPLINE)
    if channel.enabled:
        ld.fail("channel", "enabled", "the CMA-ES baseline evaluates completely: set it to false")
    # the bound is the GP's (the queue's level): CMA-ES ranks complete runs, so it never bounds,
    # and a config switches between the two by its [run] optimizer line alone
    return run, dataclasses.replace(engine, bound=False)


def _island_settings(
    ld: _Loader, data: dict[str, Any], run: RunSettings, engine: EngineConfig
) -> IslandSettings:
    islands: IslandSettings = ld.build(IslandSettings, data.get("islands", {}), "islands")
    if islands.topology not in ("ring", "all"):
        ld.fail("islands", "topology", f"{islands.topology!r} is not one of 'ring', 'all'")
    if islands.migrants > engine.population // 4:
        ld.fail("islands", "migrants", f"{islands.migrants} is more than a quarter of the population")
    if islands.count > 1 and run.optimizer is not Optimizer.GP:
        ld.fail("islands", "count", "islands exchange genomes between GP populations: [run] optimizer = 'gp'")
    return islands


def config_of(meta: dict[str, dict[str, str]]) -> FarmConfig:
    """The run's configuration, from a record's ``run`` and ``config`` metadata (what
    record/writer.py's ``run_metadata`` wrote); ConfigError if it cannot be read."""
    run, config = meta.get("run", {}), meta.get("config", {})
    if "task" not in config or "engine" not in config:
        raise ConfigError("the record has no configuration metadata (not a legfarm run?)")
    try:
        return FarmConfig(
            run=RunSettings(
                name=run.get("name", "rerun"),
                seed=int(run["seed"]),
                genome=GenomeKind(run["genome"]),
                optimizer=Optimizer(config.get("optimizer", "gp")),
            ),
            task=task_of(json.loads(config["task"])),
            engine=EngineConfig(**json.loads(config["engine"])),
            farm=FarmSettings(**json.loads(config.get("farm", "{}"))),
            cmaes=CmaesConfig(**json.loads(config.get("cmaes", "{}"))),
            islands=IslandSettings(**json.loads(config.get("islands", "{}"))),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"the record's configuration cannot be read: {exc!r}") from None
