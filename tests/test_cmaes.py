"""The CMA-ES baseline behind the engine's seam: in process, through the real farm, recorded, rerun."""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
from farmkit import ROOT, record_farm_run
from typer.testing import CliRunner

from app.cli import app
from app.rerun import rerun
from coordinator.cmaes import CmaEs
from coordinator.inprocess import run_inprocess
from farm.config import ConfigError, Optimizer, config_from_dict, load_config
from farm.genome import GenomeKind
from farm.termination import complete_profile

CMA = {
    "run": {"optimizer": "cmaes", "seed": 3},
    "channel": {"enabled": False},
    "engine": {"adaptive_channel": False, "max_evaluations": 300},
    "cmaes": {"control_points": 4},
}


def test_the_config_refuses_cma_es_with_a_channel_and_never_bounds_it():
    with pytest.raises(ConfigError, match=r"\[channel\] enabled: the CMA-ES baseline evaluates completely"):
        config_from_dict({"run": {"optimizer": "cmaes"}})
    with pytest.raises(ConfigError, match=r"\[run\] genome: the CMA-ES baseline searches B-spline"):
        config_from_dict(
            {"run": {"optimizer": "cmaes", "genome": "instructions"}, "channel": {"enabled": False}}
        )
    # the GP's bound is not CMA-ES's: it evaluates completely, whatever [engine] bound says, so a
    # config switches optimiser by its [run] optimizer line alone
    both = {"run": {"optimizer": "cmaes"}, "channel": {"enabled": False}, "engine": {"bound": True}}
    assert config_from_dict(both).engine.bound is False
    both["run"]["optimizer"] = "gp"
    assert config_from_dict(both).engine.bound is True


def test_candidates_are_fixed_time_spline_genomes_and_generations_turn_over():
    cfg = config_from_dict(CMA)
    es = CmaEs(cfg.cmaes, cfg.engine, cfg.task.bounds, cfg.task.channel, seed=1)
    first = es.ask(100)
    assert len(first) == es.es.popsize and es.ask(5) == []  # one generation at a time
    g = first[0].genome
    assert g.kind is GenomeKind.SPLINE and len(g) == 12
    assert np.allclose(sorted(set(g.values[:, 0])), [0.6, 1.2, 1.8, 2.4])  # 4 fixed times in 3 s
    assert np.all(np.abs(g.values[:, 1]) <= 3.0)
    assert es.abandon(first[0].eval_id)  # a lost candidate is resampled in its place
    for r in first[1:]:
        es.tell(r.eval_id, complete_profile(float(np.sum(r.genome.values[:, 1] ** 2)), 720))
    assert es.stats.tournaments == 0
    (extra,) = es.ask(5)
    es.tell(extra.eval_id, complete_profile(1.0, 720))
    assert es.stats.tournaments == 1 and len(es.ask(100)) == es.es.popsize  # the next generation


def test_a_candidates_genome_is_the_one_its_definition_gives_and_an_old_checkpoints_too():
    """genome() makes the joints and times once and shares them: the genomes must be those of the
    definition (values beside the fixed times, from_arrays), bit for bit, read-only; a CmaEs from a
    checkpoint of the build before, which lacks the shared columns, makes the same ones."""
    import pickle

    from farm.genome import Genome

    cfg = config_from_dict(CMA)
    es = CmaEs(cfg.cmaes, cfg.engine, cfg.task.bounds, cfg.task.channel, seed=5)
    rng = np.random.default_rng(0)
    xs = [np.clip(rng.normal(size=len(es._scale)), -1, 1) for _ in range(50)]
    xs += [np.zeros(len(es._scale)), -np.zeros(len(es._scale)), np.ones(len(es._scale))]
    old = pickle.loads(pickle.dumps(es))
    del old.__dict__["_fixed_columns"]  # as a checkpoint of that build unpickles
    for x in xs:
        times = np.tile(es._times, es.bounds.n_joints)
        defined = Genome.from_arrays(GenomeKind.SPLINE, es._joints, np.column_stack([times, x * es._scale]))
        for made in (es.genome(x), old.genome(x)):
            assert made.content == defined.content
            assert made.joints.dtype == np.int64 and made.values.dtype == np.float64
            assert not made.values.flags.writeable and not made.joints.flags.writeable
    assert es.genome(xs[0]).joints is es.genome(xs[1]).joints  # shared


def test_cma_es_improves_in_process_and_is_told_the_true_fitness():
    cfg = config_from_dict(CMA)
    summary = run_inprocess(cfg)
    st = summary.engine.stats
    assert st.evaluations == 300 and st.history[0][1] > st.best_fitness
    from farm.task import ChannelSpec
    from sim import evaluate

    complete = dataclasses.replace(cfg.task, channel=ChannelSpec(enabled=False))
    assert evaluate(complete, st.best_genome, record=False).fitness == st.best_fitness


def test_cma_es_runs_through_the_real_farm_recorded_and_rerun(tmp_path):
    cfg = config_from_dict({**CMA, "engine": {**CMA["engine"], "max_evaluations": 200}}, "cma")
    path = tmp_path / "cma.mcap"
    summary = record_farm_run(cfg, path)
    assert summary.evaluations >= 200 and len(summary.stats.per_worker) == 2
    for simulate in (False, True):
        assert rerun(path, simulate=simulate).same
    out = CliRunner().invoke(app, ["inspect", str(path), "--json"])
    assert out.exit_code == 0 and '"genome_kind": "spline"' in out.output


def test_an_experiment_compares_cma_es_with_the_gp(tmp_path):
    # the shipped experiment, its quick form shorter still: the sweep's mechanism, not its numbers
    experiment = tmp_path / "cmaes-evaluations.toml"
    text = (ROOT / "configs/experiments/cmaes-evaluations.toml").read_text()
    text = text.replace('base = "../leg.toml"', f'base = "{ROOT / "configs/leg.toml"}"')
    experiment.write_text(text + '\n[sweep.quick]\nbudget_evaluations = 150\n"sim.t_end" = 1.5\n')
    out = CliRunner().invoke(
        app,
        [
            "sweep",
            str(experiment),
            "--quick",
            "--inprocess",
            "-o",
            str(tmp_path / "out"),
        ],
    )
    assert out.exit_code == 0, out.output
    assert "| GP | 2 |" in out.output and "| CMA-ES | 2 |" in out.output
    assert load_config(ROOT / "configs/leg.toml").run.optimizer.value == "gp"


def test_a_cma_es_coordinator_does_not_load_matplotlib_and_a_report_still_can():
    """cma imports pyplot for plots we never draw: a second of every CMA-ES coordinator's start."""
    script = (
        "import sys\n"
        "from coordinator.optimizer import make_optimizer\n"
        "from farm.config import load_config\n"
        f"assert make_optimizer(load_config({str(ROOT / 'configs/demo.toml')!r})).ask(2)\n"
        "assert 'matplotlib' not in sys.modules, 'cma loaded matplotlib'\n"
        "import matplotlib.pyplot\n"
        "assert matplotlib.pyplot.figure\n"
    )
    got = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT)
    assert got.returncode == 0, got.stderr


@pytest.mark.parametrize(("optimizer", "batch"), [("cmaes", 13), ("gp", 5)])
def test_workers_batches_are_a_share_of_what_the_optimiser_has_in_flight(optimizer, batch):
    """The demo's config: CMA-ES has its generation of 52 out at once, the GP its population less its
    queue (100 - 80); a batch is at most a quarter of that with two workers. CMA-ES's batches were
    once cut to the GP's share (5 tasks): 2.6 times the demo's queries."""
    from coordinator.coordinator import Coordinator

    cfg = load_config(ROOT / "configs" / "demo.toml")
    cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, optimizer=Optimizer(optimizer)))
    c = Coordinator(cfg, None, "run-by-hand", clock=lambda: 0.0, run_key=bytes(32))
    c.stats.workers_alive.update({"w1", "w2"})
    c.engine.stats.evaluations = 5_000  # told in the first 2 s: far past [farm] query_rate
    c.dispatch.adapt_batch(2.0)
    assert c.engine.in_flight_capacity == {"cmaes": 52, "gp": 20}[optimizer]
    assert c.dispatch.batch == batch
