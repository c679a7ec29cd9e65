"""The ideal TCP trajectory x_s(t) of the fitness function (seed paper, section 3.1.3)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from farm.task import TrajectorySpec

FloatArray = npt.NDArray[np.float64]


def path_fraction(spec: TrajectorySpec, t: npt.ArrayLike) -> FloatArray:
    """Fraction of the straight line covered at time ``t``: a trapezoidal speed profile in [0, 1].

    Accelerate uniformly for ``accel`` s, cruise for ``cruise`` s, decelerate uniformly for ``decel`` s,
    then rest at the target. Zero-length phases are allowed.
    """
    tau = np.asarray(t, dtype=np.float64) - spec.delay
    ta, tc, td = spec.accel, spec.cruise, spec.decel
    total = ta / 2 + tc + td / 2
    if total <= 0:
        return np.where(tau >= 0, 1.0, 0.0)
    v = 1.0 / total  # cruise speed, in path fractions per second
    s = np.zeros_like(tau)
    acc = (tau > 0) & (tau < ta)
    s[acc] = 0.5 * v / ta * tau[acc] ** 2
    cru = (tau >= ta) & (tau < ta + tc)
    s[cru] = 0.5 * v * ta + v * (tau[cru] - ta)
    dec = (tau >= ta + tc) & (tau < ta + tc + td)
    s[dec] = 1.0 - 0.5 * v / td * (ta + tc + td - tau[dec]) ** 2
    s[tau >= ta + tc + td] = 1.0
    return s


def ideal_path(spec: TrajectorySpec, rest_tcp: npt.ArrayLike, t: npt.ArrayLike) -> FloatArray:
    """x_s(t), shape (len(t), 3): from ``rest_tcp`` to ``rest_tcp + target_offset``."""
    start = np.asarray(rest_tcp, dtype=np.float64)
    offset = np.asarray(spec.target_offset, dtype=np.float64)
    return start + path_fraction(spec, t)[:, None] * offset
