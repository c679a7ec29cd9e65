"""The engine's contract with fakes (pure logic), and a seeded run through real PyBullet."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from coordinator.engine import Engine, Evaluated, NewBest, Told, TournamentDone
from coordinator.inprocess import run_inprocess
from farm.config import EngineConfig, FarmConfig, load_config
from farm.genome import GeneBounds, GenomeKind, validate
from farm.task import ChannelSpec
from sim import evaluate

ROOT = Path(__file__).parent.parent
BOUNDS = GeneBounds(3, 3.0, (3.0, 3.0, 3.0))
SMALL = EngineConfig(population=20, init_length_min=1, init_length_max=8, max_tournaments=300)


def fake_fitness(genome):
    # pure stand-in for the simulator: prefers 10 genes with large forces on joint 1
    return abs(len(genome) - 10) + float(np.sum(3.0 - np.abs(genome.values[genome.joints == 1, -1])))


def make(cfg=SMALL, kind=GenomeKind.INSTRUCTIONS, seed=1):
    return Engine(cfg, kind, BOUNDS, 0.05, seed)


def test_tournaments_start_only_when_the_queue_is_full():
    eng = make()
    reqs = eng.ask(100)
    assert len(reqs) == 20 and len({r.eval_id for r in reqs}) == 20
    cap = SMALL.queue_capacity
    assert cap == 16
    for r in reqs[: cap - 1]:
        eng.tell(r.eval_id, fake_fitness(r.genome))
    assert eng.stats.tournaments == 0 and len(eng.queue) == cap - 1
    eng.tell(reqs[cap - 1].eval_id, 1.0)
    assert eng.stats.tournaments == 1 and len(eng.queue) == cap - 2
    assert eng.waiting == 2  # the two offspring wait to be asked


def test_selection_replaces_the_two_worst_of_each_tournament_and_keeps_invariants():
    eng = make()
    tournaments = []
    eng.subscribe(lambda e: tournaments.append(e) if isinstance(e, TournamentDone) else None)
    told = {}  # individual -> fitness it was told with (fake results are never terminated)
    rng = np.random.default_rng(0)
    inflight = []
    while not eng.done():
        inflight += eng.ask(5)
        rng.shuffle(inflight)  # results in any order
        r = inflight.pop()
        told[r.individual] = fake_fitness(r.genome)
        eng.tell(r.eval_id, told[r.individual])
        assert len(eng.queue) <= SMALL.queue_capacity
        assert len(eng.individuals) == SMALL.population  # constant
        queued = set(eng.queue)
        flying = {q.individual for q in [*eng.outstanding(), *eng._pending]}
        assert len(queued) == len(eng.queue) and not queued & flying  # no individual in two places
        assert queued | flying == set(eng.individuals)
    assert eng.stats.tournaments == SMALL.max_tournaments == len(tournaments)
    for ev in tournaments:
        ranked = sorted(ev.participants, key=lambda i: (told[i], i))
        assert set(ev.parents) == set(ranked[:2]) and set(ev.replaced) == set(ranked[2:])
        assert not set(ev.replaced) & set(eng.individuals)


def test_duplicate_and_unknown_results_are_refused_and_counted():
    eng = make()
    r = eng.ask(1)[0]
    assert eng.tell(r.eval_id, 1.0) is Told.ACCEPTED
    assert eng.tell(r.eval_id, 0.5) is Told.DUPLICATE
    assert eng.tell(10_000, 0.5) is Told.UNKNOWN
    pending_id = eng.ask(1)[0].eval_id + 1  # created but never asked
    assert eng.tell(pending_id, 0.5) is Told.UNKNOWN
    assert (eng.stats.duplicates, eng.stats.unknown) == (1, 2)
    assert eng.individuals[r.individual].fitness == 1.0  # the first result wins


def test_lost_individuals_are_tolerated_while_the_queue_can_fill():
    eng = make()
    reqs = eng.ask(20)
    for r in reqs[:3]:
        assert eng.abandon(r.eval_id)
    for r in reqs[3:]:
        eng.tell(r.eval_id, fake_fitness(r.genome))
    assert eng.stats.lost == 3 and eng.stats.tournaments >= 1
    while not eng.done():
        for r in eng.ask(4):
            eng.tell(r.eval_id, fake_fitness(r.genome))
    assert eng.stats.tournaments == SMALL.max_tournaments


def test_terminated_leaders_are_confirmed_by_complete_runs_before_being_reported():
    eng = make()
    best = []
    eng.subscribe(lambda e: best.append(e) if isinstance(e, NewBest) else None)
    reqs = eng.ask(20)
    eng.tell(reqs[0].eval_id, 0.5, terminated=True)
    assert eng.stats.best_fitness == np.inf and not best
    confirm = eng.ask(1)[0]
    assert confirm.complete and confirm.individual == reqs[0].individual
    eng.tell(confirm.eval_id, 7.0)
    assert best[-1].fitness == 7.0 and eng.stats.best_fitness == 7.0
    assert eng.individuals[reqs[0].individual].fitness == 7.0  # the estimate is corrected in the queue


def test_adaptive_channel_moves_towards_the_target_fraction():
    cfg = dataclasses.replace(SMALL, adaptive_channel=True, channel_window=10, target_terminated=0.5)
    eng = make(cfg)
    widths = []
    for _ in range(6):
        for r in eng.ask(10):
            widths.append(r.channel_width)
            eng.tell(r.eval_id, 1.0, terminated=True)  # everything terminated: the channel must widen
    assert eng.channel_width > 0.05 and widths == sorted(widths)
    assert eng.channel_width <= cfg.channel_max


def test_adaptive_rates_follow_operator_success_within_bounds():
    cfg = dataclasses.replace(SMALL, adaptive_rates=True, max_tournaments=400)
    eng = make(cfg)
    while not eng.done():
        for r in eng.ask(4):
            eng.tell(r.eval_id, fake_fitness(r.genome))
    assert eng.rates != eng._base_rates
    assert all(cfg.rate_min <= p <= cfg.rate_max for p in eng.rates.values())


@pytest.mark.parametrize("kind", list(GenomeKind))
def test_same_seed_same_run(kind):
    def trace(seed):
        eng = make(kind=kind, seed=seed)
        out = []
        while not eng.done():
            for r in eng.ask(3):
                out.append((r.eval_id, r.genome.values.tobytes()))
                eng.tell(r.eval_id, fake_fitness(r.genome))
        return out, eng.stats.best_fitness

    assert trace(5) == trace(5)
    assert trace(5) != trace(6)


def test_offspring_are_valid_genomes():
    eng = make(kind=GenomeKind.SPLINE)
    while not eng.done():
        for r in eng.ask(4):
            validate(r.genome, BOUNDS)
            eng.tell(r.eval_id, fake_fitness(r.genome))


GOLDEN = ROOT / "tests" / "golden" / "smoke_first_results.json"


def _smoke_head():
    cfg = load_config(ROOT / "configs" / "smoke.toml")
    cfg = dataclasses.replace(cfg, engine=dataclasses.replace(cfg.engine, max_tournaments=20))
    seen = []
    run_inprocess(cfg, listener=lambda e: seen.append(e) if isinstance(e, Evaluated) else None)
    return [
        [e.request.eval_id, e.request.individual, len(e.request.genome), e.fitness.hex(), e.terminated]
        for e in seen[:80]
    ]


def test_seeded_run_matches_the_golden_file():
    """Pins a seeded run's first results: an accidental change to the algorithm or simulator shows up.
    Regenerate with: python -c 'import tests.test_engine as t; t.write_golden()'"""
    assert _smoke_head() == json.loads(GOLDEN.read_text())


def write_golden():  # pragma: no cover
    GOLDEN.parent.mkdir(exist_ok=True)
    GOLDEN.write_text(json.dumps(_smoke_head(), indent=0) + "\n")


def test_smoke_run_improves_clearly_on_the_initial_population():
    cfg = load_config(ROOT / "configs" / "smoke.toml")
    initial = []
    summary = run_inprocess(
        cfg,
        listener=lambda e: (
            initial.append(e.request.genome)
            if isinstance(e, Evaluated)
            and e.request.individual < cfg.engine.population
            and not e.request.complete
            else None
        ),
    )
    complete = dataclasses.replace(cfg.task, channel=ChannelSpec(enabled=False))
    initial_best = min(evaluate(complete, g, record=False).fitness for g in initial)
    assert summary.evaluations >= 2000
    assert summary.best_fitness < 0.7 * initial_best
    # the reported best is honest: its genome's complete evaluation gives that fitness
    best = summary.engine.stats.best_genome
    assert evaluate(complete, best, record=False).fitness == summary.best_fitness


def test_default_config_is_table_1():
    e = FarmConfig().engine
    assert (e.population, e.tournament_size, e.queue_capacity) == (600, 4, 480)
    assert (e.p_micro_crossover, e.p_macro_crossover, e.p_homologous_crossover) == (0.3, 0.3, 0.3)
    assert (e.p_micro_mutation, e.p_macro_mutation, e.mutation_sigma) == (0.45, 0.45, 1.0)
