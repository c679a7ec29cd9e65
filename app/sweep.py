"""``farm sweep``: one configuration over seeds and settings, every run recorded, then compared.

A sweep is a base run configuration, a list of *settings* (each a set of overrides of the base's keys,
``engine.queue_fraction = 0.4`` say) and a list of seeds. It is given either on the command line (a run
configuration and ``--set section.key=v1,v2,...`` options, whose values make a grid) or as an experiment
file (``configs/experiments/*.toml``: a ``[sweep]`` table naming the base file, the seeds, the budget
and the settings). Every setting's configuration is built and validated before anything runs.

Runs go one after another, in process or through the real coordinator with local workers, each
recorded to ``DIR/<setting>/<seed>.mcap``. A finished run (its file complete, with its summary) is
never run again, so re-running the same command picks an interrupted sweep up where it stopped; a file
an interruption left half written is run again. ``DIR/sweep.json`` keeps the plan, and a different
plan in the same folder is refused. The comparison (app/compare.py) is written at the end.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import json
import math
import re
import time
import tomllib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from farm.config import ConfigError, FarmConfig, config_from_dict

RUNNERS = ("inprocess", "farm")
DEFAULT_LEVELS = (1.0, 0.1, 0.01)


class SweepError(ValueError):
    """A sweep that cannot run; the message names the file, the setting and the key."""


@dataclass(frozen=True)
class Setting:
    name: str  # also its folder's name
    overrides: dict[str, Any]  # "section.key" -> value, applied over the base configuration
    runner: str | None = None  # this setting's own runner and workers (an experiment file may say)
    workers: int | None = None


@dataclass(frozen=True)
class Sweep:
    source: str  # the base configuration's path, or the experiment file's
    base: dict[str, Any]  # the base configuration as TOML data
    base_source: str
    settings: tuple[Setting, ...]
    seeds: tuple[int, ...]
    budget_evaluations: int = 0  # simulated evaluations per run; 0: the configuration's own end
    budget_seconds: float = 0.0  # wall time per run; 0: the configuration's own end
    runner: str = "inprocess"
    workers: int = 2  # local worker processes with the farm runner
    levels: tuple[float, ...] = DEFAULT_LEVELS
    configs: dict[str, FarmConfig] = field(default_factory=dict, compare=False, repr=False)

    def config(self, setting: Setting, seed: int) -> FarmConfig:
        return self.configs[setting.name].with_seed(seed)

    def runner_of(self, setting: Setting) -> tuple[str, int]:
        """(runner, local workers) of a setting: its own, else the sweep's."""
        return setting.runner or self.runner, setting.workers or self.workers

    def runs(self) -> list[tuple[Setting, int]]:
        """Seeds outermost: an interrupted sweep has every setting at the seeds it finished."""
        return [(s, seed) for seed in self.seeds for s in self.settings]

    def plan(self) -> dict[str, Any]:
        """What makes two sweeps the same (kept in ``DIR/sweep.json``)."""
        return {
            "base": self.base,
            "settings": {s.name: {**s.overrides, "runner": list(self.runner_of(s))} for s in self.settings},
            "seeds": list(self.seeds),
            "budget_evaluations": self.budget_evaluations,
            "budget_seconds": self.budget_seconds,
        }


def parse_value(text: str) -> Any:
    """A value from the command line as TOML reads it (``0.4``, ``true``, ``[1, 2]``), else a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _split_values(text: str) -> list[str]:
    """``a,b,[1,2],c`` -> a, b, [1,2], c: commas inside brackets or quotes do not split."""
    out, depth, quote, cur = [], 0, "", ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur)
            cur = ""
            continue
        cur += ch
    out.append(cur)
    return [v.strip() for v in out]


def _key(key: str, where: str) -> str:
    if not re.fullmatch(r"[a-z_]+\.[a-z_0-9]+", key):
        raise SweepError(f"{where}: {key!r} must be section.key, e.g. engine.queue_fraction")
    return key


def grid(sets: Iterable[str]) -> tuple[Setting, ...]:
    """The settings of ``--set section.key=v1,v2`` options: every combination of their values."""
    axes: list[list[tuple[str, str, Any]]] = []
    for option in sets:
        key, sep, values = option.partition("=")
        if not sep or not values.strip():
            raise SweepError(f"--set {option!r}: expected section.key=value[,value...]")
        key = _key(key.strip(), f"--set {option!r}")
        texts = _split_values(values)
        if any(not t for t in texts):
            raise SweepError(f"--set {option!r}: an empty value")
        axes.append([(key, t, parse_value(t)) for t in texts])
    if not axes:
        return (Setting("base", {}),)
    settings = []
    for combo in itertools.product(*axes):
        name = ",".join(f"{key.split('.')[1]}={text}" for key, text, _ in combo)
        settings.append(Setting(_folder_name(name), {key: value for key, _, value in combo}))
    return tuple(settings)


def _folder_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.,=+-]", "_", name)[:120] or "setting"


def apply(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    data = copy.deepcopy(base)
    for key, value in overrides.items():
        section, name = key.split(".", 1)
        table = data.setdefault(section, {})
        if not isinstance(table, dict):
            raise SweepError(f"[{section}] is not a table in the base configuration")
        table[name] = value
    return data


def _with_budget(data: dict[str, Any], evaluations: int, seconds: float) -> dict[str, Any]:
    engine = data.setdefault("engine", {})
    if evaluations or seconds:
        engine["max_tournaments"] = 10**12  # the budget ends the run
        engine["max_evaluations"] = evaluations
        engine["max_wall_time"] = seconds
    # sweeps keep evaluation records, not trajectories: 9 MB per 1,000 evaluations would add up
    data.setdefault("record", {}).setdefault("trajectories", False)
    return data


BUDGET_KEYS = ("engine.max_evaluations", "engine.max_wall_time", "engine.max_tournaments")
RESERVED_NAMES = ("sweep.json", "summary.md")


def build(sweep: Sweep) -> Sweep:
    """``sweep`` with every setting's configuration built and checked; :class:`SweepError` names the
    setting and the key of the first that cannot be used."""
    configs = {}
    if len({s.name for s in sweep.settings}) != len(sweep.settings):
        raise SweepError(f"{sweep.source}: two settings have the same name")
    budget = sweep.budget_evaluations or sweep.budget_seconds
    for s in sweep.settings:
        where = f"{sweep.source}: setting {s.name!r}"
        if s.name.startswith(".") or s.name in RESERVED_NAMES or s.name.endswith(".png"):
            raise SweepError(f"{where}: the name cannot be a folder of its own")
        for key in s.overrides:
            _key(key, where)
            if key == "run.seed":
                raise SweepError(f"{where}: run.seed is the sweep's to set (--seeds, or seeds =)")
            if budget and key in BUDGET_KEYS:
                raise SweepError(f"{where}: {key} is set by the sweep's budget; give the budget there")
        data = _with_budget(apply(sweep.base, s.overrides), sweep.budget_evaluations, sweep.budget_seconds)
        try:
            configs[s.name] = config_from_dict(data, f"{sweep.base_source} with setting {s.name!r}")
        except ConfigError as exc:
            raise SweepError(str(exc)) from None
    return dataclasses.replace(sweep, configs=configs)


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text())
    except OSError as exc:
        raise SweepError(f"{path}: cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{path}: not valid TOML: {exc}") from None


def load_sweep(
    path: str | Path,
    sets: Iterable[str] = (),
    seeds: int | None = None,
    budget_evaluations: int | None = None,
    budget_seconds: float | None = None,
    runner: str | None = None,
    workers: int | None = None,
    quick: bool = False,
) -> Sweep:
    """A sweep from a run configuration and ``--set`` grids, or from an experiment file; the
    command line's options override the file's. Every configuration is built and checked.

    ``quick``: the experiment's short form, to check that it runs end to end (numbers mean little):
    two seeds, its first two settings, and the file's ``[sweep.quick]`` overrides (by default a
    population of 60 and 400 evaluations a run)."""
    path = Path(path)
    spec, base, base_source, settings = _sources(path, list(sets))
    evaluations, seconds = _chosen_budget(spec, budget_evaluations, budget_seconds)
    sweep = Sweep(
        source=str(path),
        base=base,
        base_source=base_source,
        settings=settings,
        seeds=tuple(range(1, _count(_chosen(seeds, spec, "seeds", 5), "seeds", path) + 1)),
        budget_evaluations=_count(evaluations, "budget_evaluations", path, zero=True),
        budget_seconds=_seconds(seconds, path),
        runner=_runner(_chosen(runner, spec, "runner", "inprocess"), path),
        workers=_count(_chosen(workers, spec, "workers", 2), "workers", path),
        levels=_levels(spec.get("levels", list(DEFAULT_LEVELS)), path),
    )
    if sweep.budget_evaluations and sweep.budget_seconds:
        raise SweepError(f"{path}: give a budget in evaluations or in seconds, not both")
    if quick:
        sweep = _quick(sweep, spec.get("quick", {}), path)
    return build(sweep)


# the keys a [sweep] table may have
SWEEP_KEYS = ("base", "seeds", "budget_evaluations", "budget_seconds", "runner", "workers", "levels",
              "settings", "quick")  # fmt: skip


def _sources(path: Path, sets: list[str]) -> tuple[dict[str, Any], dict[str, Any], str, tuple[Setting, ...]]:
    """(the file's [sweep] table, the base configuration, the base's file, the settings) of a run
    configuration (no [sweep]: its table is empty) or of an experiment file; ``sets``: --set options."""
    data = _read_toml(path)
    spec = data.get("sweep")
    if spec is None:
        return {}, data, str(path), grid(sets)
    if not isinstance(spec, dict):
        raise SweepError(f"{path}: [sweep] must be a table")
    unknown = sorted(set(spec) - set(SWEEP_KEYS))
    if unknown:
        raise SweepError(
            f"{path}: [sweep] {unknown[0]}: unknown key; known keys are {', '.join(sorted(SWEEP_KEYS))}"
        )
    base_path = (path.parent / str(spec.get("base", ""))).resolve()
    if "base" not in spec or not base_path.is_file():
        raise SweepError(
            f"{path}: [sweep] base must name a run configuration file (got {spec.get('base')!r})"
        )
    base = _read_toml(base_path)
    settings = _file_settings(path, spec.get("settings", []))
    return spec, base, str(base_path), (_crossed(settings, grid(sets)) if sets else settings)


def _crossed(settings: tuple[Setting, ...], grid_settings: tuple[Setting, ...]) -> tuple[Setting, ...]:
    """Every setting of the file with every one of the --set grid's, the grid's overrides on top."""
    return tuple(
        dataclasses.replace(
            s,
            name=f"{s.name},{g.name}" if g.name != "base" else s.name,
            overrides={**s.overrides, **g.overrides},
        )
        for s in settings
        for g in grid_settings
    )


def _chosen(given: Any, spec: dict[str, Any], key: str, default: Any) -> Any:
    """The command line's value if given, else the file's, else ``default`` (checked by the caller)."""
    return given if given is not None else spec.get(key, default)


def _chosen_budget(spec: dict[str, Any], evaluations: int | None, seconds: float | None) -> tuple[Any, Any]:
    """(evaluations, seconds), unchecked: a budget on the command line replaces the file's, whichever
    kind it is."""
    if evaluations is None and seconds is None:
        return spec.get("budget_evaluations", 0), spec.get("budget_seconds", 0.0)
    return (0 if evaluations is None else evaluations), (0.0 if seconds is None else seconds)


QUICK = {"engine.population": 60}


def _quick(sweep: Sweep, raw: Any, path: Path) -> Sweep:
    if not isinstance(raw, dict):
        raise SweepError(f"{path}: [sweep.quick] must be a table")
    raw = dict(raw)
    evaluations = _count(raw.pop("budget_evaluations", 400), "quick budget_evaluations", path)
    overrides = {**QUICK, **raw}
    for key in overrides:
        _key(key, f"{path}: [sweep.quick]")
    settings = tuple(
        dataclasses.replace(s, overrides={**s.overrides, **overrides}) for s in sweep.settings[:2]
    )
    return dataclasses.replace(
        sweep, settings=settings, seeds=sweep.seeds[:2], budget_evaluations=evaluations, budget_seconds=0.0
    )


def _file_settings(path: Path, raw: Any) -> tuple[Setting, ...]:
    if not isinstance(raw, list) or not raw or not all(isinstance(s, dict) for s in raw):
        raise SweepError(f"{path}: [[sweep.settings]] must list at least one setting table")
    out = []
    for i, s in enumerate(raw):
        name = s.get("name")
        if not isinstance(name, str) or not name:
            raise SweepError(f"{path}: setting {i + 1} needs a name")
        runner = _runner(s["runner"], path) if "runner" in s else None
        workers = _count(s["workers"], "workers", path) if "workers" in s else None
        overrides = {k: v for k, v in s.items() if k not in ("name", "runner", "workers")}
        out.append(Setting(_folder_name(name), overrides, runner, workers))
    return tuple(out)


def _count(value: Any, name: str, path: Path, zero: bool = False) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < (0 if zero else 1):
        raise SweepError(f"{path}: {name} = {value!r} must be an integer of at least {0 if zero else 1}")
    return value


def _seconds(value: Any, path: Path) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
        raise SweepError(f"{path}: budget_seconds = {value!r} must be a number of seconds, at least 0")
    return float(value)


def _runner(value: Any, path: Path) -> str:
    if value not in RUNNERS:
        raise SweepError(f"{path}: runner = {value!r} is not one of {', '.join(RUNNERS)}")
    return str(value)


def _levels(value: Any, path: Path) -> tuple[float, ...]:
    if not isinstance(value, list) or not all(isinstance(v, int | float) and v > 0 for v in value):
        raise SweepError(f"{path}: levels must be a list of positive fitness values")
    return tuple(float(v) for v in value)


# -- running ---------------------------------------------------------------------------------------
def run_path(out: Path, setting: Setting, seed: int) -> Path:
    return out / setting.name / f"{seed}.mcap"


def finished(path: Path) -> bool:
    """A run counts as done once its file is complete (it has its summary section) and holds the
    summary record of a normal end; anything else an interruption left is run again."""
    from mcap.reader import make_reader

    if not path.exists():
        return False
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            if reader.get_summary() is None:
                return False
            return any(m.name == "summary" for m in reader.iter_metadata())
    except Exception:  # truncated or damaged: the run did not finish
        return False


def _check_plan(out: Path, sweep: Sweep) -> None:
    plan_file = out / "sweep.json"
    plan = sweep.plan()
    if plan_file.exists():
        try:
            old = dict(json.loads(plan_file.read_text())["plan"])
        except (ValueError, KeyError, TypeError):
            raise SweepError(f"{plan_file} cannot be read; remove it, or choose another -o folder") from None
        new = json.loads(json.dumps(plan))
        old.pop("seeds", None)
        new.pop("seeds", None)  # more (or fewer) seeds of the same sweep: the finished runs still count
        if old != new:
            raise SweepError(
                f"{out} holds a sweep with another plan (its base, settings, budget or runner differ); "
                "choose another -o folder, or remove that one"
            )
    out.mkdir(parents=True, exist_ok=True)
    partial = plan_file.with_suffix(".json.partial")
    partial.write_text(json.dumps({"source": sweep.source, "plan": plan}, indent=1))
    partial.replace(plan_file)


def made_with(path: Path, cfg: FarmConfig) -> str | None:
    """Why a finished run's file was not made with ``cfg`` (the configuration as its record keeps
    it: task, engine, optimiser and seed), or None if it was."""
    from record.reader import metadata

    meta = metadata(path)
    run, recorded = meta.get("run", {}), meta.get("config", {})
    wanted = {
        "seed": str(cfg.run.seed),
        "genome": cfg.run.genome.value,
        "task_hash": cfg.task.content_hash(),
        "engine": json.dumps(cfg.engine.__dict__),
        "optimizer": cfg.run.optimizer.value,
    }
    found = {
        **{k: run.get(k) for k in ("seed", "genome")},
        **{k: recorded.get(k) for k in ("task_hash", "engine", "optimizer")},
    }
    differ = [k for k in wanted if found[k] is not None and found[k] != wanted[k]]
    if not differ:
        return None
    return f"its {', '.join(differ)} {'differs' if len(differ) == 1 else 'differ'}"


def run_sweep(sweep: Sweep, out: str | Path, echo: Callable[[str], None] = print) -> list[Path]:
    """Run every (setting, seed) not finished yet; return every run's file, finished or new."""
    out = Path(out)
    _check_plan(out, sweep)
    todo = []
    for s, seed in sweep.runs():
        path = run_path(out, s, seed)
        if not finished(path):
            todo.append((s, seed))
        elif (why := made_with(path, sweep.config(s, seed))) is not None:
            raise SweepError(
                f"{path} was made with another configuration ({why}); remove it, or choose another -o"
            )
    total = len(sweep.runs())
    echo(
        f"sweep of {sweep.source}: {len(sweep.settings)} settings x {len(sweep.seeds)} seeds = {total} runs, "
        f"{total - len(todo)} already finished"
    )
    durations: list[float] = []
    for i, (setting, seed) in enumerate(todo, start=1):
        path = run_path(out, setting, seed)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists():
            echo(f"  {path} was left unfinished: running it again")
            path.unlink()
        t0 = time.perf_counter()
        best = _run_one(*sweep.runner_of(setting), sweep.config(setting, seed), path)
        durations.append(time.perf_counter() - t0)
        left = len(todo) - i
        per_run = sweep.budget_seconds + 3.0 if sweep.budget_seconds else sum(durations) / len(durations)
        eta = f"; ETA {_clock(left * per_run)}" if left else ""
        echo(
            f"  [{total - len(todo) + i}/{total}] {setting.name} seed {seed}: best {best:.4g} "
            f"in {durations[-1]:.0f} s{eta}"
        )
    return [run_path(out, s, seed) for s, seed in sweep.runs()]


def _clock(seconds: float) -> str:
    minutes = round(seconds / 60)
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{max(minutes, 1)} min"


def _run_one(runner: str, workers: int, cfg: FarmConfig, path: Path) -> float:
    from coordinator.events import RunStalled

    quiet: Callable[[str], None] = lambda _line: None  # noqa: E731
    try:
        if runner == "inprocess":
            from app.run_inprocess import run as run_here

            return run_here(cfg, echo=quiet, quiet=True, output=path, overwrite=True).best_fitness
        from app.bus_options import BusRunOptions
        from app.run_bus import run as run_farm

        opts = BusRunOptions(local_workers=workers, quiet=True, echo=quiet, output=path, overwrite=True)
        return run_farm(cfg, opts).best_fitness
    except RunStalled:
        return math.inf  # recorded, with the reason in its summary
