"""cma's CMA-ES at the options CmaEs gives it, its arithmetic without its bookkeeping (pure, no I/O).

CMA-ES is generational: the next generation is sampled only once the last one is told, so every
worker waits while the coordinator tells cma a generation and asks the next. cma (pycma) spends most of
that time on what a farm does not use: per-candidate archives, checks, logs and options. In `make
demo` its tell and ask were 1.9-2.3 ms of a 40-50-ms generation, with both workers idle through
them, and a busy millisecond added there cost the demo 1-4 % of its evaluations (docs/benchmarks.md,
"The generation's turn").

:class:`LeanCma` takes its state and constants from a fresh ``cma.CMAEvolutionStrategy`` (its
weights as cma finalizes them at its first tell, its learning rates, damping and limits) and then
runs cma's update itself: the same numpy operations in the same order, so the same numbers to the bit
(tests/test_leancma.py runs both side by side, generation by generation, to 1,200 generations,
through cma's coordinate rescaling of an ill-conditioned problem). Where the order of a sum decides
the last bit it keeps cma's: a left-to-right sum, one matrix-vector product per vector.

It answers what :class:`~coordinator.cmaes.CmaEs` asks of cma (``ask``, ``tell``, ``popsize``,
``mean``, ``C``, ``pc``, ``ps``, ``sigma``, ``countiter``), so a checkpoint holding cma's own object
goes on with it. Options beyond CmaEs's are refused (:func:`check_options`); it is told whole
generations only, as CmaEs tells them. One limit is not followed: where the condition number of C
passes ``conditioncov_alleviate``'s second value (1e12), cma moves the conditioning into its
genotype-phenotype map; this one samples on from C.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

# cma options whose values this update assumes: anything else would be a different algorithm
_ASSUMED: dict[str, object] = {
    "CMA_active": True,
    "CMA_diagonal": 0,
    "CMA_diagonal_decoding": 0,
    "CMA_mirrors": 0,
    "CMA_elitist": False,
    "CMA_const_trace": False,
    "CMA_on": 1,
    "CMA_rankone": 1.0,
    "CMA_rankmu": 1.0,
    "CMA_cmean": 1,
    "CMA_active_injected": 0,
    "CSA_squared": False,
    "CSA_invariant_path": False,
    "CSA_clip_length_value": None,
    "CSA_dampfac": 1,
    "stall_sigma_change_on_divergence_iterations": False,
    "mean_shift_line_samples": False,
    "integer_variables": [],
}


def check_options(es: Any) -> None:
    """Refuses a cma instance whose options or state this update does not reproduce."""
    for key, value in _ASSUMED.items():
        given = es.opts[key]
        if given != value and not (value == 0 and not given):
            raise ValueError(f"LeanCma reproduces cma with {key}={value!r}, not {given!r}")
    if type(es.adapt_sigma).__name__ != "CMAAdaptSigmaCSA":
        raise ValueError(f"LeanCma reproduces cma's CSA step size, not {type(es.adapt_sigma).__name__}")
    if type(es.sm).__name__ != "GaussFullSampler" or not es.gp.isidentity or es.countiter:
        raise ValueError("LeanCma starts from a fresh cma with a full sampler and no transformation")
    if es.sp.lam_mirr or any(x is not None for x in (es.c1_dynamic, es.cc_dynamic, es.cmu_dynamic)):
        raise ValueError("LeanCma reproduces cma without mirrored samples or dynamic learning rates")
    if np.any(np.asarray(es.opts["minstd"]) > 0) or np.isfinite(es.sm.condition_limit):
        raise ValueError("LeanCma reproduces cma without minstd and without a condition limit")


class LeanCma:
    def __init__(self, es: Any) -> None:
        """From ``es``, a fresh ``cma.CMAEvolutionStrategy`` (nothing asked yet): its state, its
        constants and its random numbers (its ``randn`` option)."""
        from cma.utilities.math import Mh

        check_options(es)
        sp, a = es.sp, es.adapt_sigma
        self.N = int(es.N)
        self.popsize = int(sp.popsize)
        self.mu = int(sp.weights.mu)
        self.mueff = float(sp.weights.mueff)
        # the learning rates as cma's tell takes them: its sampler's (summed in another order than
        # sp.cmu, so they may differ in the last bit), by its CMA_on and CMA_rank* factors
        rates = es.sm.parameters(mueff=sp.weights.mueff, lam=sp.weights.lambda_)
        on = es.opts["CMA_on"]
        self.c1 = float(on * es.opts["CMA_rankone"] * rates.get("c1", sp.c1))
        self.cmu = float(on * es.opts["CMA_rankmu"] * rates.get("cmu", sp.cmu))
        self.cc, self.cmean = float(sp.cc), float(sp.cmean)
        # cma finalizes its negative weights at its first tell, from these learning rates
        weights = copy.deepcopy(sp.weights)
        weights.finalize_negative_weights(self.N, self.c1, self.cmu, pos_def=True)
        self.weights = np.asarray(weights, dtype=float)
        self.positive_weights = np.asarray(weights.positive_weights, dtype=float)
        self.cs, self.damps = float(a.cs), float(a.damps)
        self.dampdown_fac, self.max_delta_log_sigma = float(a.dampdown_fac), float(a.max_delta_log_sigma)
        self.chiN = float(Mh.chiN(self.N))
        self.alleviate_coordinates = float(es.opts["conditioncov_alleviate"][0])
        self.lazy_update_gap = float(es.sm.lazy_update_gap)
        self.maxstd = np.broadcast_to(np.asarray(es.opts["maxstd"], dtype=float), (self.N,)).copy()
        self.randn: Callable[[int, int], np.ndarray] = es.opts["randn"]
        self.mean = np.array(es.mean, dtype=float)
        self.sigma = float(es.sigma)
        self.sigma0 = float(es.sigma0)
        self.C = np.array(es.sm.C, dtype=float)
        self.B = np.array(es.sm.B, dtype=float)
        self.D = np.array(es.sm.D, dtype=float)
        self.scaling = np.ones(self.N) * np.asarray(es.sigma_vec.scaling, dtype=float)  # cma's sigma_vec
        self.pc = np.zeros(self.N)
        self.ps = np.zeros(self.N)
        self.countiter = 0
        self.count_tell = 0  # the sampler's: updates of C, and the last one decomposed
        self.last_update = 0

    # -- cma's sampler ----------------------------------------------------------------------------------
    def _update_now(self, gap: float | None = None) -> None:
        gap = self.lazy_update_gap if gap is None else gap
        if self.count_tell < self.last_update + gap or gap == self.count_tell - self.last_update == 0:
            return
        self._decompose()
        self.last_update = self.count_tell

    def _decompose(self) -> None:
        self.C = (self.C + self.C.T) / 2
        D_old = self.D
        try:
            D, B = np.linalg.eigh(self.C)
            if np.any(D <= 0):
                raise ValueError(f"covariance matrix not positive definite, smallest eigenvalue {min(D):e}")
        except (ValueError, np.linalg.LinAlgError):  # cma's repair: the last eigenvalues' least added
            min_di2 = min(D_old) ** 2
            for i in range(self.N):
                self.C[i][i] += min_di2
            self.D = (D_old**2 + min_di2) ** 0.5
            self._decompose()
            return
        order = np.argsort(D)
        self.D, self.B = D[order] ** 0.5, B[:, order]

    def _to_correlation(self) -> None:
        """cma's alleviate_conditioning_in_coordinates: C's variances go into the scaling."""
        self._update_now(0)
        factors = np.diag(self.C) ** 0.5
        c = self.C.copy()
        for i in range(self.N):
            fac = c[i, i] ** 0.5
            c[:, i] /= fac
            c[i, :] /= fac
        self.C = (c + c.T) / 2.0
        self._decompose()
        if not np.all(factors == 1):
            self.scaling = self.scaling * factors
        self.pc = self.pc / factors

    # -- what CmaEs asks of cma ---------------------------------------------------------------------------
    def ask(self, number: int | None = None) -> list[np.ndarray]:
        """``number`` candidates (a generation if None), rows of one new array."""
        if number is None or number < 1:
            number = self.popsize
        dC = np.diag(self.C)
        if np.max(dC) / np.min(dC) >= self.alleviate_coordinates:
            self._to_correlation()
        self._update_now()
        arz = self.randn(number, self.N)
        ary = self.scaling * np.dot(self.B, (self.D * arz).T).T
        return list(self.mean + self.sigma * ary)

    def tell(
        self, solutions: Sequence[np.ndarray], function_values: Sequence[float], check_points: bool = False
    ) -> None:
        """A whole generation's candidates (as asked) and their values, lower is better."""
        del check_points  # cma's: the candidates are told as they were asked
        lam = len(solutions)
        if lam != self.popsize:  # cma would reweight; CmaEs tells whole generations only
            raise ValueError(f"LeanCma is told generations of {self.popsize}, not {lam}")
        values = np.asarray(function_values, dtype=float)
        missing = np.isnan(values)
        if missing.any():  # as cma: the median of the others in their place
            values = values.copy()
            values[missing] = np.median(values[~missing])
        self.countiter += 1
        pop = np.asarray(solutions)[np.argsort(np.zeros(lam) + values)]
        mold = self.mean
        self.mean = np.dot(self.positive_weights, pop[: self.mu])
        if self.cmean != 1:
            self.mean *= self.cmean
            self.mean += (1 - self.cmean) * mold
        # the step-size path, from the mean's shift under the C of the last ask
        shift = np.dot(self.B, np.dot(self.B.T, (self.mean - mold) / self.scaling) / self.D)
        shift *= self.mueff**0.5 / self.sigma / self.cmean
        cs = self.cs
        self.ps *= 1 - cs
        self.ps += (cs * (2 - cs)) ** 0.5 * shift
        squared_sum = np.sum(self.ps**2) / (1 - (1 - cs) ** (2 * self.countiter))
        hsig = squared_sum / self.N - 1 < 1 + 4.0 / (self.N + 1)
        c1, cmu, cc = self.c1, self.cmu, self.cc
        c1a = c1 * (1 - (1 - hsig**2) * cc * (2 - cc))
        self.pc = (1 - cc) * self.pc + hsig * (
            (cc * (2 - cc) * self.mueff) ** 0.5 / self.sigma / self.cmean
        ) * (self.mean - mold) / self.scaling
        # rank-one and rank-mu (active) update of C
        weights = np.concatenate(([c1a], cmu * self.weights))
        vectors = np.vstack(
            ((c1 / (c1a + 1e-23)) ** 0.5 * self.pc, (pop - mold) / (self.sigma * self.scaling))
        )
        self.C *= 1 - np.cumsum(weights)[-1]  # cma's sum(): left to right
        negative = np.nonzero(weights < 0)[0]
        BT = self.B.T
        # Mahalanobis norms as cma takes them: a matrix-vector product each (a matrix product sums in
        # another order), and each weight on its own (numpy's array power rounds its own way)
        z = np.array([np.dot(BT, vectors[k]) for k in negative]) / self.D
        totals = np.cumsum(z**2, axis=1)[:, -1]
        for i, k in enumerate(negative):
            weights[k] *= self.N / (totals[i] ** 0.5 + 1e-9) ** 2
        self.C += np.dot(weights * vectors.T, vectors)
        self.count_tell += 1
        # cumulative step-size adaptation
        s = np.sqrt(np.sum(np.square(self.ps))) / self.chiN - 1
        s *= cs / self.damps
        if s < 0:
            s /= self.dampdown_fac
        self.sigma *= np.exp(min(max(s, -self.max_delta_log_sigma), self.max_delta_log_sigma))
        # maxstd: a coordinate's standard deviation capped through the scaling
        fix = np.exp(1e-4) if self.countiter <= 2 else 1
        stds = self.sigma * (self.scaling * np.sqrt(np.diag(self.C)))
        for j in np.nonzero(stds > self.maxstd * fix)[0]:
            if stds[j] > 0 and np.isfinite(self.scaling[j] * self.maxstd[j]):
                self.scaling[j] = self.scaling[j] * self.maxstd[j] / stds[j]
        # a step size grown a billionfold goes half into C (cma's _redistribute_sigma_above)
        if self.sigma > 1e9 * self.sigma0:
            alpha = float(self.sigma / max(np.diag(self.C)) ** 0.5)
            if alpha > 1:
                self.C *= alpha
                self.D *= alpha**0.5
                self.sigma /= alpha**0.5
