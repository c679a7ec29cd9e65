"""The engine's contract with fakes (pure logic), and a seeded run through real PyBullet."""

import dataclasses
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
from strategies import LEG_KINDS

from coordinator.engine import Engine
from coordinator.events import Evaluated, NewBest, Told, TournamentDone
from coordinator.inprocess import run_inprocess
from farm.config import EngineConfig, FarmConfig, load_config
from farm.genome import GeneBounds, GenomeKind, validate
from farm.task import ChannelSpec, PhysicsEngine
from farm.termination import Cut, ErrorProfile, ExitPenalty, complete_profile, profile_of
from sim import evaluate

ROOT = Path(__file__).parent.parent
BOUNDS = GeneBounds(3, 3.0, (3.0, 3.0, 3.0))
SMALL = EngineConfig(population=20, init_length_min=1, init_length_max=8, max_tournaments=300)
N = 100  # steps of the fake runs


def fake_fitness(genome):
    # pure stand-in for the simulator: prefers 10 genes with large forces on joint 1
    return abs(len(genome) - 10) + float(np.sum(3.0 - np.abs(genome.values[genome.joints == 1, -1])))


def fake(genome):
    return complete_profile(fake_fitness(genome), N)


def cut_profile(error, width, steps=10):
    """A run that left a channel of ``width`` at its last step, with the squared distance 2 width^2."""
    d2 = 2 * width * width
    return ErrorProfile(N, steps, error, Cut.CHANNEL, width, np.inf, (steps - 1,), (d2,), (error,))


def make(cfg=SMALL, kind=GenomeKind.INSTRUCTIONS, seed=1, channel=None):
    return Engine(cfg, kind, BOUNDS, channel or ChannelSpec(width=0.05), seed)


def test_tournaments_start_only_when_the_queue_is_full():
    eng = make()
    reqs = eng.ask(100)
    assert len(reqs) == 20 and len({r.eval_id for r in reqs}) == 20
    cap = SMALL.queue_capacity
    assert cap == 16
    for r in reqs[: cap - 1]:
        eng.tell(r.eval_id, fake(r.genome))
    assert eng.stats.tournaments == 0 and len(eng.queue) == cap - 1
    eng.tell(reqs[cap - 1].eval_id, complete_profile(1.0, N))
    assert eng.stats.tournaments == 1 and len(eng.queue) == cap - 2
    assert eng.waiting == 2  # the two offspring wait to be asked


def test_selection_replaces_the_two_worst_of_each_tournament_and_keeps_invariants():
    eng = make()
    tournaments = []
    eng.subscribe(lambda e: tournaments.append(e) if isinstance(e, TournamentDone) else None)
    told = {}  # individual -> fitness it was told with, or answered from the cache with
    eng.subscribe(
        lambda e: told.__setitem__(e.request.individual, e.fitness) if isinstance(e, Evaluated) else None
    )
    rng = np.random.default_rng(0)
    inflight = []
    while not eng.done():
        inflight += eng.ask(5)
        rng.shuffle(inflight)  # results in any order
        r = inflight.pop()
        eng.tell(r.eval_id, fake(r.genome))
        assert len(eng.queue) <= SMALL.queue_capacity
        assert len(eng.individuals) == SMALL.population  # constant
        queued = set(eng.queue)
        flying = {q.individual for q in [*eng.outstanding(), *eng._pending]}
        assert len(queued) == len(eng.queue) and not queued & flying  # no individual in two places
        assert queued | flying == set(eng.individuals)
    assert eng.stats.tournaments == SMALL.max_tournaments == len(tournaments)
    assert eng.stats.cache_hits > 0  # clones of parents were not evaluated again
    for ev in tournaments:
        ranked = sorted(ev.participants, key=lambda i: (told[i], i))
        assert set(ev.parents) == set(ranked[:2]) and set(ev.replaced) == set(ranked[2:])
        assert not set(ev.replaced) & set(eng.individuals)


def test_duplicate_and_unknown_results_are_refused_and_counted():
    eng = make()
    r = eng.ask(1)[0]
    assert eng.tell(r.eval_id, complete_profile(1.0, N)) is Told.ACCEPTED
    assert eng.tell(r.eval_id, complete_profile(0.5, N)) is Told.DUPLICATE
    assert eng.tell(10_000, complete_profile(0.5, N)) is Told.UNKNOWN
    pending_id = eng.ask(1)[0].eval_id + 1  # created but never asked
    assert eng.tell(pending_id, complete_profile(0.5, N)) is Told.UNKNOWN
    assert (eng.stats.duplicates, eng.stats.unknown) == (1, 2)
    assert eng.individuals[r.individual].score == 1.0  # the first result wins


@pytest.mark.parametrize("queue_fraction", [0.8, 1.0])
def test_lost_individuals_are_replaced_so_the_queue_always_fills(queue_fraction):
    cfg = dataclasses.replace(SMALL, queue_fraction=queue_fraction)
    eng = make(cfg)
    reqs = eng.ask(20)
    for r in reqs[:8]:  # more than population - queue: without replacement the queue could never fill
        assert eng.abandon(r.eval_id)
    assert len(eng.individuals) == cfg.population and eng.stats.replaced == 8
    for r in reqs[8:]:
        eng.tell(r.eval_id, fake(r.genome))
    rng = np.random.default_rng(0)
    while not eng.done():
        for r in eng.ask(4):
            if rng.random() < 0.2:
                eng.abandon(r.eval_id)  # a fifth of everything is lost, all run long
            else:
                eng.tell(r.eval_id, fake(r.genome))
        assert len(eng.individuals) == cfg.population
    assert eng.stats.tournaments == cfg.max_tournaments and eng.stats.stalled is None
    assert eng.stats.lost == eng.stats.replaced > 100


def test_a_run_that_loses_everything_stops_as_stalled():
    eng = make(dataclasses.replace(SMALL, max_consecutive_losses=50))
    asked = 0
    while not eng.done():
        batch = eng.ask(1)
        assert batch, "an unfinished engine always has work"
        for r in batch:
            eng.abandon(r.eval_id)
            asked += 1
    assert asked == 50 and "the last 50 evaluations were all lost" in eng.stats.stalled


def test_terminated_leaders_are_confirmed_by_complete_runs_without_changing_the_queues_scale():
    eng = make()
    best = []
    eng.subscribe(lambda e: best.append(e) if isinstance(e, NewBest) else None)
    reqs = eng.ask(20)
    estimate = cut_profile(0.5, 0.05)
    eng.tell(reqs[0].eval_id, estimate)
    assert eng.stats.best_fitness == np.inf and not best
    confirm = eng.ask(1)[0]
    assert confirm.complete and confirm.individual == reqs[0].individual and confirm.bound == np.inf
    # the complete run of the same genome: the same first 10 steps, then more error
    d2 = estimate.record_d2
    full = ErrorProfile(N, N, 7.0, Cut.COMPLETE, np.inf, np.inf, (9, 50), (*d2, 1.0), (0.5, 3.0))
    eng.tell(confirm.eval_id, full)
    assert best[-1].fitness == 7.0 and eng.stats.best_fitness == 7.0
    # the queue keeps scoring it at the rank width, as every other member: its estimate there
    ind = eng.individuals[reqs[0].individual]
    assert ind.score == estimate.score(0.05, eng.channel.penalty) == full.score(0.05, eng.channel.penalty)


def test_adaptive_channel_moves_towards_the_target_fraction():
    cfg = dataclasses.replace(SMALL, adaptive_channel=True, channel_window=10, target_terminated=0.5)
    eng = make(cfg)
    widths = []
    for _ in range(6):
        for r in eng.ask(10):
            widths.append(r.channel_width)
            eng.tell(r.eval_id, cut_profile(1.0, r.channel_width))  # all cut: the channel must widen
    assert eng.channel_width > 0.05 and widths == sorted(widths)
    assert eng.channel_width <= cfg.channel_max


def test_adaptive_rates_follow_operator_success_within_bounds():
    cfg = dataclasses.replace(SMALL, adaptive_rates=True, max_tournaments=400)
    eng = make(cfg)
    while not eng.done():
        for r in eng.ask(4):
            eng.tell(r.eval_id, fake(r.genome))
    assert eng.rates != eng._base_rates
    assert all(cfg.rate_min <= p <= cfg.rate_max for p in eng.rates.values())


@pytest.mark.parametrize("kind", LEG_KINDS)
def test_same_seed_same_run(kind):
    def trace(seed):
        eng = make(kind=kind, seed=seed)
        out = []
        while not eng.done():
            for r in eng.ask(3):
                out.append((r.eval_id, r.genome.values.tobytes()))
                eng.tell(r.eval_id, fake(r.genome))
        return out, eng.stats.best_fitness

    assert trace(5) == trace(5)
    assert trace(5) != trace(6)


def test_offspring_are_valid_genomes():
    eng = make(kind=GenomeKind.SPLINE)
    while not eng.done():
        for r in eng.ask(4):
            validate(r.genome, BOUNDS)
            eng.tell(r.eval_id, fake(r.genome))


GOLDEN = ROOT / "tests" / "golden" / "smoke_first_results.json"


def _smoke_head():
    cfg = load_config(ROOT / "configs" / "smoke.toml")
    cfg = dataclasses.replace(
        cfg,
        engine=dataclasses.replace(cfg.engine, max_tournaments=20),
        task=cfg.task.with_engine(PhysicsEngine.PYBULLET),  # the paper's engine pins the file
    )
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
    st = summary.engine.stats
    assert st.results >= 2000 and st.evaluations == summary.evaluations == st.results - st.cache_hits
    assert st.cache_hits > 50  # clones of their parents, answered without simulating
    assert summary.best_fitness < 0.7 * initial_best
    # the reported best is honest: its genome's complete evaluation gives that fitness
    best = summary.engine.stats.best_genome
    assert evaluate(complete, best, record=False).fitness == summary.best_fitness


def test_default_config_is_table_1():
    e = FarmConfig().engine
    assert (e.population, e.tournament_size, e.queue_capacity) == (600, 4, 480)
    assert (e.p_micro_crossover, e.p_macro_crossover, e.p_homologous_crossover) == (0.3, 0.3, 0.3)
    assert (e.p_micro_mutation, e.p_macro_mutation, e.mutation_sigma) == (0.45, 0.45, 1.0)


def fake_run(genome, width, bound, complete, n=N):
    """A stand-in simulation with real profiles: a squared distance that grows at a rate set by the
    genome, cut by the channel or the bound as the worker's loop would cut it."""
    rate = 0.002 + (fake_fitness(genome) % 7) / 700
    errors = (rate * np.arange(1, n + 1)) ** 2
    if complete:
        width, bound = np.inf, np.inf
    outside = np.flatnonzero(errors > width * width)
    over = np.flatnonzero(np.cumsum(errors) > bound)
    stops = [(int(outside[0]), Cut.CHANNEL)] if outside.size else []
    stops += [(int(over[0]), Cut.BOUND)] if over.size else []
    k, cut = min(stops, key=lambda s: (s[0], s[1] is Cut.BOUND)) if stops else (n - 1, Cut.COMPLETE)
    return profile_of(errors[: k + 1], n, cut, width, bound, 1)


@pytest.mark.parametrize("penalty", list(ExitPenalty))
def test_every_queue_member_is_scored_at_one_width_that_all_of_them_cover(penalty):
    """Checked against each member's profile after every result: the engine rescores only the members
    whose score a move of the rank width can change, and keeps the channel-cut ones by width."""
    cfg = dataclasses.replace(
        SMALL, adaptive_channel=True, channel_window=10, bound=True, max_tournaments=600
    )
    eng = make(cfg, channel=ChannelSpec(width=0.1, penalty=penalty))
    widths, ranks = set(), set()
    while not eng.done():
        for r in eng.ask(5):
            widths.add(r.channel_width)
            eng.tell(r.eval_id, fake_run(r.genome, r.channel_width, r.bound, r.complete))
            w = eng.rank_width
            ranks.add(w)
            for pos, ident in enumerate(eng.queue):
                p = eng.individuals[ident].profile
                assert p.covers(w)  # the score below is what a run at w would have scored
                assert (
                    eng.individuals[ident].score == eng.queue_scores()[pos] == p.score(w, eng.channel.penalty)
                )
            cut = [
                eng.individuals[i].profile.width
                for i in eng.queue
                if eng.individuals[i].profile.cut is Cut.CHANNEL
            ]
            assert w == min(cut, default=eng.channel_width)
            by_width: dict[float, set[int]] = {}
            for i in eng.queue:
                if eng.individuals[i].profile.cut is Cut.CHANNEL:
                    by_width.setdefault(eng.individuals[i].profile.width, set()).add(i)
            assert eng._cut_at == by_width
    assert len(widths) > 5 and len(ranks) > 5  # the channel adapted, and the rank width followed it
    assert eng.stats.terminated > 0 and eng.stats.refreshes > 0  # pinned members were run completely


def test_the_bound_is_the_queues_worst_exact_score_and_cut_runs_are_worse_than_it():
    cfg = dataclasses.replace(SMALL, bound=True, max_tournaments=300)
    eng = make(cfg, channel=ChannelSpec(enabled=False))
    first = eng.ask(20)
    assert all(r.bound == np.inf for r in first)  # no level before tournaments run
    for r in first:
        eng.tell(r.eval_id, fake_run(r.genome, np.inf, r.bound, r.complete))
    while not eng.done():
        for r in eng.ask(1):  # the level is set when a request is asked
            exact = [
                eng.individuals[i].score for i in eng.queue if eng.individuals[i].profile.cut is not Cut.BOUND
            ]
            assert r.bound == max(exact)
            p = fake_run(r.genome, np.inf, r.bound, r.complete)
            complete = fake_run(r.genome, np.inf, np.inf, True)
            if p.cut is Cut.BOUND:
                assert r.bound < p.error <= complete.error  # truly worse than the level
            else:
                assert p.error == complete.error
            eng.tell(r.eval_id, p)
    assert eng.stats.bound_cuts > 0


def test_a_clone_is_answered_from_the_cache_only_when_the_cached_run_covers_the_request():
    eng = make(channel=ChannelSpec(width=0.05))
    g = eng.ask(1)[0].genome
    seen = []
    eng.subscribe(lambda e: seen.append(e) if isinstance(e, Evaluated) else None)

    def req(width, bound=np.inf, complete=False):
        from coordinator.events import EvalRequest

        return EvalRequest(999, 0, g, width, complete, 0, bound)

    narrow_cut = fake_run(g, 0.001, np.inf, False)
    assert narrow_cut.cut is Cut.CHANNEL
    eng._cache_store(g, narrow_cut, 7)
    assert eng._cache_lookup(req(0.001)) is not None and eng._cache_lookup(req(0.0005)) is not None
    assert eng._cache_lookup(req(0.05)) is None  # a wider channel would have let the run go further
    assert eng._cache_lookup(req(0.0005, complete=True)) is None
    bounded = fake_run(g, np.inf, 1e-4, False)
    assert bounded.cut is Cut.BOUND
    eng._cache_store(g, bounded, 8)
    assert eng._cache_lookup(req(0.05, bound=1e-5)) is not None  # a lower level cuts no later
    assert eng._cache_lookup(req(0.05, bound=1e-3)) is None
    full = fake_run(g, 0.05, np.inf, True)
    eng._cache_store(g, full, 9)
    eng._cache_store(g, narrow_cut, 10)  # a complete result is kept: it answers everything
    assert eng._cache_lookup(req(0.05, bound=1.0, complete=True))[1] == 9
    cfg = dataclasses.replace(SMALL, cache_size=0)
    assert make(cfg)._cache_lookup(req(0.05)) is None


def test_migrants_take_the_places_of_offspring_and_are_evaluated_here():
    """Islands (docs/algorithm.md): a migrant replaces the next offspring, is asked like one, and
    the engine's random stream is the same with or without migration."""
    source = make(seed=7)
    for r in source.ask(100):
        source.tell(r.eval_id, fake(r.genome))
    migrants = source.best_genomes(3)
    assert len(migrants) == 3
    scores = sorted(source.individuals[i].score for i in source.queue)
    assert fake_fitness(migrants[0]) == scores[0]
    with_them, without = make(seed=2), make(seed=2)
    with_them.immigrate(migrants)
    for eng in (with_them, without):
        for r in eng.ask(100):
            eng.tell(r.eval_id, fake(r.genome))
    asked = [r.genome for r in with_them.ask(100)]
    assert with_them.stats.immigrants == 3 and without.stats.immigrants == 0
    assert [g.content for g in asked[:3]] == [g.content for g in migrants]
    assert with_them.rng.bit_generator.state == without.rng.bit_generator.state
    born = [ind for ind in with_them.individuals.values() if ind.genome in migrants]
    assert born and all(ind.parents == () and ind.operators == () for ind in born)


def test_a_flood_of_migrants_cannot_replace_the_population():
    eng = make()
    eng.immigrate([eng.individuals[0].genome] * 1000)
    assert len(eng._immigrants) == SMALL.population // 4


# -- issue 13: the 1/5 rule and small initial forces (docs/algorithm.md, "Step sizes and growth") --


def _run_with(cfg, profile_of_genome, kind=GenomeKind.INSTRUCTIONS):
    eng = make(cfg, kind=kind)
    sigmas = []
    eng.subscribe(lambda e: sigmas.append(e.sigma) if type(e).__name__ == "SigmaAdapted" else None)
    while not eng.done():
        for r in eng.ask(4):
            eng.tell(r.eval_id, profile_of_genome(r.genome))
    return eng, sigmas


def test_the_one_fifth_rule_shrinks_steps_that_fail_and_grows_steps_that_succeed():
    cfg = dataclasses.replace(
        SMALL, mutation_scale="range", mutation_sigma=0.1, sigma_adaptation="one_fifth", sigma_window=10,
        max_tournaments=600,
    )  # fmt: skip
    # every genome scores alike: no offspring beats its parent, so every window shrinks the step
    flat, shrinking = _run_with(cfg, lambda g: complete_profile(1.0, N))
    assert len(shrinking) >= 5 and all(b < a for a, b in itertools.pairwise(shrinking))
    assert flat.sigma == pytest.approx(0.1 * 0.82 ** len(shrinking))
    # each result better than every earlier one: every offspring beats its parents, so steps grow
    told = iter(range(10**6))
    lucky, growing = _run_with(cfg, lambda g: complete_profile(1.0 / (2 + next(told)), N))
    assert growing[0] > 0.1 and all(b >= a for a, b in itertools.pairwise(growing))
    assert lucky.sigma == 1.0  # grown to the cap: a step of the whole range at most


def test_table_1_leaves_the_step_alone_and_small_initial_forces_stay_small():
    eng, sigmas = _run_with(SMALL, fake)
    assert sigmas == [] and eng.sigma == SMALL.mutation_sigma
    cfg = dataclasses.replace(SMALL, init_force=0.05)
    eng = make(cfg)
    first = [eng.individuals[i].genome for i in sorted(eng.individuals)]
    forces = np.concatenate([g.values[:, 2] for g in first])
    assert len(forces) > 20 and np.abs(forces).max() <= 0.05 * 3.0 + 1e-12


@pytest.mark.parametrize(
    ("key", "value"),
    [("mutation_scale", "percent"), ("sigma_adaptation", "cma"), ("insertion", "copy"), ("init_force", 1.5)],
)
def test_a_bad_step_or_growth_setting_is_a_config_error_naming_it(tmp_path, key, value):
    from farm.config import ConfigError

    path = tmp_path / "bad.toml"
    path.write_text(f"[engine]\n{key} = {json.dumps(value)}\n")
    with pytest.raises(ConfigError, match=rf"\[engine\] {key}"):
        load_config(path)


def test_the_improved_gp_evolves_the_real_leg_and_records_its_step(tmp_path):
    """Through the real parts: PyBullet evaluations in process, the run recorded to MCAP and read back,
    the 1/5 rule moving the step that /population reports."""
    from mcap.reader import make_reader

    from app.run_inprocess import run as run_here

    cfg = load_config(ROOT / "configs" / "leg.toml")
    engine = dataclasses.replace(
        cfg.engine, population=24, init_length_min=2, init_length_max=6, max_evaluations=240,
        max_wall_time=0.0, mutation_scale="range", mutation_sigma=0.1, sigma_adaptation="one_fifth",
        sigma_window=10, init_force=0.1, insertion="split",
    )  # fmt: skip
    cfg = dataclasses.replace(cfg, engine=engine)
    out = tmp_path / "run.mcap"
    summary = run_here(cfg, echo=lambda _l: None, quiet=True, output=out, overwrite=True)
    assert summary.engine.stats.evaluations >= 240 and math.isfinite(summary.best_fitness)
    with out.open("rb") as f:
        steps = [
            json.loads(m.data)["mutation_sigma"]
            for _, ch, m in make_reader(f).iter_messages(topics=["/population"])
        ]
    assert summary.engine.sigma != 0.1  # the rule moved it
    assert steps and all(0 < s <= 1 for s in steps)  # and /population shows it (written on ticks)


def test_self_adapted_steps_are_inherited_with_log_normal_noise_and_selected_with_their_genomes():
    cfg = dataclasses.replace(
        SMALL, mutation_scale="range", mutation_sigma=0.1, sigma_adaptation="self", max_tournaments=400
    )
    eng, _ = _run_with(cfg, fake)
    made = [ind for ind in eng.individuals.values() if ind.parents]
    assert made and all(1e-6 <= ind.sigma <= 1.0 for ind in made)
    assert len({round(ind.sigma, 12) for ind in made}) > 5  # each its own step, not one for all
    assert 0 < eng.mutation_step() <= 1.0 and eng.mutation_step() != 0.1
    # a child's step is its parent's times exp(0.3 N(0, 1)): from one parent, the log-steps spread
    # with a standard deviation of 0.3
    parent = dataclasses.replace(made[0], sigma=0.05)  # far from the floor and the cap
    logs = [math.log(eng._inherit(parent) / parent.sigma) for _ in range(4000)]
    assert abs(float(np.mean(logs))) < 0.03 and abs(float(np.std(logs)) - 0.3) < 0.03


def test_pinning_members_are_refreshed_in_queue_order_as_a_scan_of_the_queue_sends_them():
    """The refresh takes the channel-cut members at the rank width from an index by width; it must send
    them in the order a scan of the queue did, or a run's eval ids (and so its results) would move."""
    cfg = dataclasses.replace(SMALL, adaptive_channel=True, channel_window=10, max_tournaments=600)
    eng = make(cfg, channel=ChannelSpec(width=0.1))
    refresh, batches = eng._refresh_narrowest, []

    def checked() -> None:
        scan = [
            i
            for i in eng.queue
            if eng.individuals[i].profile.cut is Cut.CHANNEL
            and eng.individuals[i].profile.width == eng.rank_width
            and i not in eng._completing
        ]
        pending = len(eng._pending)
        refresh()
        sent = [r.individual for r in list(eng._pending)[pending:]]
        assert sent == scan
        batches.append(len(sent))

    eng._refresh_narrowest = checked
    while not eng.done():
        for r in eng.ask(5):
            eng.tell(r.eval_id, fake_run(r.genome, r.channel_width, r.bound, r.complete))
    assert sum(b > 1 for b in batches) > 0  # some refreshes sent several members: their order was checked
