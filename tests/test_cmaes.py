"""The CMA-ES baseline behind the engine's seam: in process, through the real farm, recorded, rerun."""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
from farmkit import ROOT, as_builds_before, bounded_by_cma, record_farm_run
from typer.testing import CliRunner

from app.cli import app
from app.rerun import rerun
from coordinator.cmaes import CmaEs
from coordinator.inprocess import run_inprocess
from coordinator.leancma import LeanCma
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


def test_a_generation_bounded_at_once_is_cmas_own_bounding_to_the_bit():
    """IntoBounds against cma's transformation candidate by candidate, on genotypes inside, near,
    beyond and far beyond the bounds (the periodic shift); cma's step-size cap under "bounds" is ours."""
    from coordinator.cmaes import MAXSTD_BOUNDRANGE, IntoBounds, _import_cma

    cma = _import_cma()
    n = 24
    ours = IntoBounds(cma, n, -1.0, 1.0)
    theirs = cma.transformations.BoxConstraintsLinQuadTransformation([[-1.0, 1.0]])
    rng = np.random.default_rng(1)
    for scale in (0.3, 0.98, 1.05, 3.0, 40.0):
        genotypes = rng.normal(scale=scale, size=(60, n))
        genotypes[0] = [-1.0, 1.0, -0.95, 0.95, -1.05, 1.05, -1.1, 1.1, -3.2, 3.2, 0.0, -0.0] * 2
        bounded = ours(genotypes)
        for g, b in zip(genotypes, bounded, strict=True):
            assert np.array_equal(theirs(np.array(g)), b), (scale, g)
        assert np.all((bounded >= -1.0) & (bounded <= 1.0))
    es = bounded_by_cma(1, n, 0.3, 10)
    assert np.array_equal(es.opts["maxstd"], np.full(n, 2.0 * MAXSTD_BOUNDRANGE))


# the optimum inside the bounds, far beyond them, and there with a first step size over cma's cap
@pytest.mark.parametrize(("target", "sigma0"), [(0.4, None), (3.0, None), (3.0, 1.5)])
def test_cma_es_asks_and_learns_what_cma_bounding_itself_would_to_the_bit(target, sigma0):
    """The same seed, told the same fitness: every candidate of 120 generations (and a resampled
    lost one), the mean, the step size and the covariance are cma's own under its "bounds" option,
    with cma's update made by LeanCma; so is a CmaEs from a checkpoint of the build before, whose
    cma bounds its asks itself."""
    cfg = config_from_dict(CMA)
    if sigma0 is not None:
        cfg = dataclasses.replace(cfg, cmaes=dataclasses.replace(cfg.cmaes, sigma0=sigma0))
    es = CmaEs(cfg.cmaes, cfg.engine, cfg.task.bounds, cfg.task.channel, seed=7)
    n, popsize = len(es._scale), int(es.es.popsize)
    ref = bounded_by_cma(7, n, cfg.cmaes.sigma0, popsize)
    assert isinstance(es.es, LeanCma)  # cma's update without cma (coordinator/leancma.py), to the bit
    assert np.array_equal(es.es.maxstd, ref.opts["maxstd"])
    old = as_builds_before(CmaEs(cfg.cmaes, cfg.engine, cfg.task.bounds, cfg.task.channel, seed=7))
    es.limits = old.limits = dataclasses.replace(cfg.engine, max_evaluations=10**9)
    for generation in range(120):
        asked = list(ref.ask())
        if generation == 3:  # a candidate lost: resampled in its place, after the generation
            for e in (es, old):
                assert e.abandon(e.ask(1)[0].eval_id)
            asked = [*asked[1:], ref.ask(1)[0]]
        fitness = [float(np.sum((x - target) ** 2)) for x in asked]
        for e in (es, old):
            reqs = e.ask(1000)
            assert len(reqs) == popsize
            for r, x, f in zip(reqs, asked, fitness, strict=True):
                assert np.array_equal(r.genome.values, e.genome(np.clip(x, -1.0, 1.0)).values)
                e.tell(r.eval_id, complete_profile(f, cfg.task.sim.n_steps))
        ref.tell(asked, fitness)
        for e in (es, old):
            assert e.stats.tournaments == generation + 1
            assert np.array_equal(e.es.mean, ref.mean) and e.es.sigma == ref.sigma
            assert np.array_equal(e.es.C, ref.C)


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


@pytest.mark.parametrize(
    ("optimizer", "told", "batch"), [("cmaes", 5_000, 52), ("cmaes", 20, 52), ("gp", 5_000, 5)]
)
def test_workers_batches_are_a_share_of_what_the_optimiser_has_in_flight(optimizer, told, batch):
    """The demo's config: CMA-ES has its generation of 52 out at once, the GP its population less its
    queue (100 - 80). The GP's batch is at most a quarter of that with two workers, and only past
    [farm] query_rate results a second. CMA-ES's is its generation at any rate (nothing new comes
    before it is all told; the tail share gives each worker its part, within half a deadline:
    test_verify's slow worker). CMA-ES's batches were once cut to the GP's
    share (5 tasks): 2.6 times the demo's queries, and then to a quarter of a generation: twice them."""
    from coordinator.coordinator import Coordinator

    cfg = load_config(ROOT / "configs" / "demo.toml")
    cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, optimizer=Optimizer(optimizer)))
    c = Coordinator(cfg, None, "run-by-hand", clock=lambda: 0.0, run_key=bytes(32))
    c.stats.workers_alive.update({"w1", "w2"})
    c.engine.stats.evaluations = told  # told in the first 2 s: 5,000 is far past [farm] query_rate
    c.dispatch.adapt_batch(2.0)
    assert c.engine.in_flight_capacity == {"cmaes": 52, "gp": 20}[optimizer]
    assert c.dispatch.batch == batch
