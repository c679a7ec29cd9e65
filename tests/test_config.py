import dataclasses
from pathlib import Path

import pytest

from farm.config import ConfigError, FarmConfig, load_config
from farm.genome import GenomeKind

CONFIGS = Path(__file__).parent.parent / "configs"


def test_leg_toml_loads_and_equals_the_defaults():
    cfg = load_config(CONFIGS / "leg.toml")
    defaults = FarmConfig()
    # the one difference: leg.toml turns the paper's channel off for the bound, the benchmark's winner
    channel_off = dataclasses.replace(defaults.task.channel, enabled=False)
    assert cfg.task == dataclasses.replace(defaults.task, channel=channel_off)
    assert cfg.engine == dataclasses.replace(defaults.engine, bound=True, bound_quantile=0.5)
    assert cfg.run.genome is GenomeKind.INSTRUCTIONS


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_config_loads(path):
    assert load_config(path).source == str(path)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[sim]\ndt = 0\n", r"\[sim\] dt: 0.0 is outside the allowed range \(0, 0.1\]"),
        ("[islands]\ncount = 0\n", r"\[islands\] count: 0 is outside the allowed range \[1, 64\]"),
        ("[islands]\ntopology = 'star'\n", r"\[islands\] topology: 'star' is not one of 'ring', 'all'"),
        ("[islands]\nmigrants = 500\n", r"\[islands\] migrants: 500 is more than a quarter of"),
        ("[sim]\nrecord_every = 0\n", r"\[sim\] record_every: 0 is outside the allowed range \[1, inf\)"),
        ("[sim]\ndt = 'fast'\n", r"\[sim\] dt: 'fast' must be a finite number"),
        ("[channel]\nwidht = 0.1\n", r"\[channel\] widht: unknown key; known keys are enabled, width"),
        ("[channel]\npenalty = 'none'\n", r"\[channel\] penalty: 'none' is not one of 'hold', 'channel'"),
        ("[leg]\nmax_force = [1.0, 2.0]\n", r"\[leg\] max_force: \[1.0, 2.0\] must have 3 entries"),
        (
            "[leg]\nmax_force = [1.0, -2.0, 1.0]\n",
            r"\[leg\] max_force: -2.0 is outside the allowed range \(0, inf\)",
        ),
        (
            "[leg]\njoint_lower = [0.0, 0.0, 0.0]\njoint_upper = [1.0, 0.0, 1.0]\n",
            r"\[leg\] joint_lower: joint 1: lower limit 0.0 must be below",
        ),
        ("[run]\ngenome = 'tree'\n", r"\[run\] genome: 'tree' is not one of 'instructions', 'spline'"),
        ("[run]\nseed = true\n", r"\[run\] seed: True must be an integer"),
        ("[runn]\n", r"\[runn\]: unknown section"),
        ("[sim]\nt_end = 0.001\n", r"\[sim\] t_end: 0.001 must be at least one step"),
        ("[genome]\nmax_genes = 0\n", r"\[genome\] max_genes: 0 is outside"),
        (
            "[engine]\ntournament_size = 3\n",
            r"\[engine\] tournament_size: 3 is outside the allowed range \[4, 1000\]",
        ),
        ("[record]\ncompression = 'gzip'\n", r"\[record\] compression: 'gzip' is not one of"),
        ("[record]\noutput = 'runs/{when}.mcap'\n", r"\[record\] output: .* may only use"),
        ("sim = 3\n", r"\[sim\]: must be a table"),
        ("[sim\n", r"not valid TOML"),
    ],
)
def test_bad_config_names_file_key_and_allowed_range(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(
        ConfigError,
        match=str(path).replace(".", r"\.") + ": " + message if "TOML" not in message else message,
    ):
        load_config(path)


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.toml")


def test_overrides_copy_instead_of_mutating():
    cfg = load_config(CONFIGS / "leg.toml")
    other = cfg.with_seed(99)
    assert other.run.seed == 99 and cfg.run.seed == 1
