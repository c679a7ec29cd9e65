"""Run configuration: TOML in ``configs/`` parsed into frozen dataclasses, validated once at load.

Every error names the file, the ``[section] key``, the value and what is allowed. Overrides are made by
copy (:func:`dataclasses.replace`), never by mutation.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

from farm.genome import GenomeKind
from farm.task import ChannelSpec, EvalTask, LegSpec, SimSettings, TrajectorySpec


class ConfigError(ValueError):
    """A configuration that cannot be used; the message says where and why."""


@dataclass(frozen=True)
class RunSettings:
    name: str = "leg"
    seed: int = 1
    genome: GenomeKind = GenomeKind.INSTRUCTIONS


@dataclass(frozen=True)
class FarmConfig:
    run: RunSettings = field(default_factory=RunSettings)
    task: EvalTask = field(default_factory=EvalTask)
    source: str = "<defaults>"

    def with_seed(self, seed: int) -> FarmConfig:
        return dataclasses.replace(self, run=dataclasses.replace(self.run, seed=seed))


# (lower, upper, lower_inclusive, upper_inclusive); None for an open side.
Range = tuple[float | None, float | None, bool, bool]
POSITIVE: Range = (0.0, None, False, True)
NON_NEGATIVE: Range = (0.0, None, True, True)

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
    "sim": {
        "dt": (0.0, 0.1, False, True),
        "t_end": (0.0, 600.0, False, True),
        "record_every": (1, None, True, True),
    },
    "genome": {"max_genes": (1, 10_000_000, True, True)},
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
        if origin in (types.UnionType, typing.Union):
            return value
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


SECTIONS = ("run", "leg", "trajectory", "channel", "sim", "genome")


def config_from_dict(data: dict[str, Any], source: str = "<dict>") -> FarmConfig:
    ld = _Loader(source)
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise ConfigError(
            f"{source}: [{unknown[0]}]: unknown section; known sections are {', '.join(SECTIONS)}"
        )
    run = ld.build(RunSettings, data.get("run", {}), "run")
    leg = ld.build(LegSpec, data.get("leg", {}), "leg")
    for i, (lo, hi) in enumerate(zip(leg.joint_lower, leg.joint_upper, strict=True)):
        if lo >= hi:
            ld.fail("leg", "joint_lower", f"joint {i}: lower limit {lo} must be below upper limit {hi}")
    trajectory = ld.build(TrajectorySpec, data.get("trajectory", {}), "trajectory")
    channel = ld.build(ChannelSpec, data.get("channel", {}), "channel")
    sim = ld.build(SimSettings, data.get("sim", {}), "sim")
    if sim.t_end < sim.dt:
        ld.fail("sim", "t_end", f"{sim.t_end} must be at least one step (dt = {sim.dt})")
    genome = data.get("genome", {})
    if not isinstance(genome, dict):
        ld.fail("genome", None, "must be a table")
    unknown_genome = sorted(set(genome) - {"max_genes"})
    if unknown_genome:
        ld.fail("genome", unknown_genome[0], "unknown key; known keys are max_genes")
    max_genes = ld.coerce("genome", "max_genes", genome.get("max_genes", EvalTask().max_genes), int)
    task = EvalTask(leg=leg, trajectory=trajectory, channel=channel, sim=sim, max_genes=max_genes)
    return FarmConfig(run=run, task=task, source=source)
