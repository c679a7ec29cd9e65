"""LeanCma against cma itself: the same candidates and the same state, to the bit, generation by
generation (coordinator/leancma.py)."""

from __future__ import annotations

import dataclasses
import io
import pickle
from pathlib import Path

import numpy as np
import pytest

from coordinator.checkpoint import _Unpickler
from coordinator.cmaes import CmaEs
from coordinator.leancma import LeanCma, check_options
from coordinator.optimizer import make_optimizer
from farm.config import load_config

ROOT = Path(__file__).resolve().parent.parent


def _pair(sigma0: float | None = None, control_points: int = 8, popsize: int | None = 52):
    """cma as the demo's CmaEs builds it, and a LeanCma made from a second such build (the same seed);
    ``popsize`` None: cma's default for the dimension."""
    cfg = load_config(ROOT / "configs" / "demo.toml")
    cmaes = dataclasses.replace(cfg.cmaes, control_points=control_points, popsize=popsize)
    if sigma0 is not None:
        cmaes = dataclasses.replace(cmaes, sigma0=sigma0)
    cfg = dataclasses.replace(cfg, cmaes=cmaes)
    theirs, ours = make_optimizer(cfg), make_optimizer(cfg)
    assert isinstance(theirs, CmaEs) and isinstance(ours, CmaEs)
    assert isinstance(ours.es, LeanCma)  # what a new run uses
    return theirs.new_cma(), ours.es, theirs


def _side_by_side(cma_es, lean: LeanCma, f, generations: int, replace_every: int = 0) -> None:
    for g in range(generations):
        xs, ys = cma_es.ask(), lean.ask()
        if replace_every and g % replace_every == 3:  # a lost candidate's fresh sample (CmaEs.abandon)
            xs[5], ys[5] = cma_es.ask(1)[0], lean.ask(1)[0]
        assert all(np.array_equal(x, y) for x, y in zip(xs, ys, strict=True)), f"candidates, generation {g}"
        values = f(np.asarray(xs))
        cma_es.tell(xs, values, check_points=False)
        lean.tell(ys, values)
        for name, theirs, ours in (
            ("mean", cma_es.mean, lean.mean),
            ("C", cma_es.sm.C, lean.C),
            ("pc", cma_es.pc, lean.pc),
            ("ps", cma_es.adapt_sigma.ps, lean.ps),
            ("scaling", np.broadcast_to(cma_es.sigma_vec.scaling, (lean.N,)), lean.scaling),
        ):
            assert np.array_equal(theirs, ours), f"{name} differs after generation {g}"
        assert cma_es.sigma == lean.sigma and cma_es.countiter == lean.countiter, g


def _ellipsoid(orders: float, n: int = 24):
    scales = 10.0 ** np.linspace(0.0, orders, n) * np.arange(1, n + 1)
    return lambda xs: [float(np.sum((np.clip(x, -1, 1) - 0.3) ** 2 * scales)) for x in xs]


def test_the_same_candidates_and_state_as_cma_with_lost_candidates_replaced():
    cma_es, lean, _ = _pair()
    _side_by_side(cma_es, lean, _ellipsoid(0.0), 400, replace_every=7)
    assert lean.sigma < 1e-3  # it converged: the comparison covered the whole run


# dimensions (3 joints x control points) and populations whose learning rates cma's sampler sums in
# another order than its parameters do (the last bit of cmu differs), and cma's default population
@pytest.mark.parametrize(("control_points", "popsize"), [(8, None), (16, None), (8, 64), (6, 14)])
def test_the_same_at_other_dimensions_and_populations(control_points, popsize):
    cma_es, lean, _ = _pair(control_points=control_points, popsize=popsize)
    _side_by_side(cma_es, lean, _ellipsoid(1.0, 3 * control_points), 60, replace_every=9)


def test_the_same_with_missing_values_and_a_step_size_grown_a_billionfold():
    """NaN values (cma puts the median of the others in their place) on a slope long enough that
    cma moves the grown step size into C (past 1e9 times sigma0)."""
    cma_es, lean, _ = _pair()

    def slope(xs):
        values = [float(np.sum(x)) for x in xs]
        values[7] = float("nan")
        return values

    _side_by_side(cma_es, lean, slope, 200)
    assert lean.sigma < 1e9 * lean.sigma0 < np.max(np.diag(lean.C))  # it was moved


def test_the_same_through_cmas_rescaling_of_an_ill_conditioned_problem():
    """Axis scales over nine orders of magnitude: cma moves C's variances into its scaling (its
    coordinate alleviation, at a variance ratio of 1e8); the lean update does the same."""
    cma_es, lean, _ = _pair()
    _side_by_side(cma_es, lean, _ellipsoid(9.0), 1200)
    assert np.ndim(cma_es.sigma_vec.scaling) == 1 and np.ptp(lean.scaling) > 0  # it was rescaled


def test_the_same_where_the_step_size_runs_into_maxstd():
    """A slope: the step size grows until the coordinates' standard deviations reach maxstd."""
    cma_es, lean, _ = _pair(sigma0=0.5)
    _side_by_side(cma_es, lean, lambda xs: [float(np.sum(x)) for x in xs], 60)
    assert np.any(lean.scaling < 1.0)  # capped


def test_a_lean_cma_read_back_as_a_checkpoint_goes_on_as_the_original():
    cma_es, lean, _ = _pair()
    f = _ellipsoid(2.0)
    _side_by_side(cma_es, lean, f, 20)
    copy = _Unpickler(io.BytesIO(pickle.dumps(lean))).load()  # as a checkpoint is read
    for _ in range(20):
        a, b = lean.ask(), copy.ask()
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
        lean.tell(a, f(np.asarray(a)))
        copy.tell(b, f(np.asarray(b)))
    assert np.array_equal(lean.C, copy.C) and lean.sigma == copy.sigma


def test_it_refuses_a_cma_it_does_not_reproduce():
    import cma

    es = cma.CMAEvolutionStrategy(np.zeros(4), 0.3, {"verbose": -9, "CMA_diagonal": True})
    with pytest.raises(ValueError, match="CMA_diagonal"):
        check_options(es)
    es = cma.CMAEvolutionStrategy(np.zeros(4), 0.3, {"verbose": -9, "CMA_active": False})
    with pytest.raises(ValueError, match="CMA_active"):
        check_options(es)
    asked = cma.CMAEvolutionStrategy(np.zeros(4), 0.3, {"verbose": -9})
    asked.tell(asked.ask(), [1.0] * asked.popsize)
    with pytest.raises(ValueError, match="fresh"):
        LeanCma(asked)
