"""Decode a genome into "force on joint j at time t" (seed paper, sections 3.1 and 4.1, eq. 3 and 4).

Both representations compile to a *force table*: one row per integration step k (time ``k * dt``),
one column per joint, holding the torque that acts during that step (zero-order hold, because PyBullet
applies a torque for exactly one step).

B-spline curves. A joint's control points, sorted by time, get the paper's two fixed zero points at
``t = 0`` and ``t = t_end``. The points are 2-D, (time, value), and the curve is the uniform B-spline of
eq. (3) drawn through *both* coordinates: ``C(u) = sum_i P_i b_i(u)``. Because control times are sorted,
the time coordinate is monotone in ``u``, so the force at time ``t`` is the value where ``C_x(u) = t``;
the curve is C2 in ``t`` wherever ``dC_x/du > 0``, also when control points are unevenly spaced (a curve
parameterised per control interval would be only C0 in time). Eq. (4) as printed has two typos; we use
the standard basis ``b2 = -u^3/2 + u^2/2 + u/2 + 1/6`` and ``b3 = u^3/6`` (see docs/genomes.md).

With four or more points the curve is cubic, its ends clamped by anti-reflected phantom points
``2 P_0 - P_1``, which make it start at ``P_0`` with zero curvature. As the paper says, fewer points give
lower order: three points a quadratic (ends doubled), two points (no genes) the straight line between the
fixed zeros, i.e. no force.

Control times closer than ``min_gap`` (one integration step) are spread to ``min_gap`` apart, the fixed
zeros included. Coincident times would otherwise make the time coordinate flat over a segment (four
points at one time) and the force jump there, also at t = 0; spread, ``dC_x/du >= min_gap`` everywhere
(the quadratic basis of the derivative sums to one), so the force is continuous with
``|df/dt| <= (largest value step between neighbouring points) / min_gap``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from farm.compiled import twin
from farm.genome import Genome, GenomeKind

try:
    from farm import _forces as _compiled
except ImportError:  # not built (no compiler at install): the pure originals run
    _compiled = None  # type: ignore[assignment]

FloatArray = npt.NDArray[np.float64]

# Rows: powers u^0..u^p; columns: control points. C(u) = [1, u, .., u^p] @ BASIS[p] @ P.
BASIS: dict[int, FloatArray] = {
    1: np.array([[1.0, 0.0], [-1.0, 1.0]]),
    2: np.array([[1.0, 1.0, 0.0], [-2.0, 2.0, 0.0], [1.0, -2.0, 1.0]]) / 2.0,
    3: np.array([[1.0, 4.0, 1.0, 0.0], [-3.0, 0.0, 3.0, 0.0], [3.0, -6.0, 3.0, 0.0], [-1.0, 3.0, -3.0, 1.0]])
    / 6.0,
}


_LOOKUP_U = np.linspace(0.0, 1.0, 65)


def _horner(coef: FloatArray, u: FloatArray) -> FloatArray:
    """Evaluate polynomials with power-basis coefficients ``coef[..., p]`` at ``u`` (broadcast)."""
    out = coef[..., -1] * u
    for p in range(coef.shape[-1] - 2, 0, -1):
        out = (out + coef[..., p]) * u
    return out + coef[..., 0]


def cubic_weights(u: float) -> tuple[float, float, float, float]:
    """The uniform cubic B-spline weights b0..b3 of eq. (4), with the printed typos corrected."""
    return (
        -(u**3) / 6 + u**2 / 2 - u / 2 + 1 / 6,
        u**3 / 2 - u**2 + 2 / 3,
        -(u**3) / 2 + u**2 / 2 + u / 2 + 1 / 6,
        u**3 / 6,
    )


@dataclass(frozen=True)
class BSplineCurve:
    """One joint's force curve: uniform B-spline segments over 2-D control points (time, value)."""

    degree: int
    control: FloatArray  # extended control polygon incl. phantoms, shape (m, 2)
    coef_t: FloatArray  # power-basis coefficients of the time coordinate, shape (segments, degree + 1)
    coef_v: FloatArray  # same for the value coordinate
    t_end: float

    @classmethod
    def through(
        cls, times: npt.ArrayLike, values: npt.ArrayLike, t_end: float, min_gap: float = 0.0
    ) -> BSplineCurve:
        """The curve for a joint's control points (any order), plus the fixed zeros at 0 and t_end;
        consecutive control times end up at least ``min_gap`` apart (see the module docstring)."""
        t = np.asarray(times, dtype=np.float64)
        v = np.asarray(values, dtype=np.float64)
        order = np.lexsort((v, t))  # by time, ties by value: the genes' list order must not matter
        pts = np.vstack([[0.0, 0.0], np.column_stack([t[order], v[order]]), [t_end, 0.0]])
        if min_gap > 0:
            pts[:, 0] = spread_times(pts[:, 0], min_gap)
        n = len(pts)
        degree = min(3, n - 1)
        if degree == 3:
            ext = np.vstack([2 * pts[0] - pts[1], pts, 2 * pts[-1] - pts[-2]])
        elif degree == 2:
            ext = np.vstack([pts[0], pts, pts[-1]])
        else:
            ext = pts
        segments = len(ext) - degree
        windows = np.stack([ext[s : s + degree + 1] for s in range(segments)])  # (segments, degree+1, 2)
        coef = np.einsum("pk,skd->spd", BASIS[degree], windows)  # (segments, degree+1, 2)
        return cls(
            degree, ext, np.ascontiguousarray(coef[:, :, 0]), np.ascontiguousarray(coef[:, :, 1]), t_end
        )

    @property
    def segment_starts(self) -> FloatArray:
        return self.coef_t[:, 0]

    def parameter(self, t: npt.ArrayLike) -> tuple[npt.NDArray[np.intp], FloatArray]:
        """Segment index and local parameter u in [0, 1] with C_x(u) = t, for each time in ``t``."""
        return _solve_time(self.coef_t, np.asarray(t, dtype=np.float64))

    def __call__(self, t: npt.ArrayLike) -> FloatArray:
        t = np.asarray(t, dtype=np.float64)
        seg, u = self.parameter(t)
        # The fixed zeros hold exactly, also when a gene shares their time (the curve is vertical there).
        return np.where((t <= 0.0) | (t >= self.t_end), 0.0, _horner(self.coef_v[seg], u))

    def derivatives(self, seg: int, u: float) -> tuple[float, float, float, float, float]:
        """(value, dv/du, d2v/du2, df/dt, d2f/dt2) on segment ``seg`` at parameter ``u`` (for tests)."""
        cv, ct = self.coef_v[seg], self.coef_t[seg]
        pw = np.arange(self.degree + 1)
        v = float(np.sum(cv * u**pw))
        vu = float(np.sum(cv[1:] * pw[1:] * u ** (pw[1:] - 1)))
        tu = float(np.sum(ct[1:] * pw[1:] * u ** (pw[1:] - 1)))
        if self.degree >= 2:
            vuu = float(np.sum(cv[2:] * pw[2:] * (pw[2:] - 1) * u ** (pw[2:] - 2)))
            tuu = float(np.sum(ct[2:] * pw[2:] * (pw[2:] - 1) * u ** (pw[2:] - 2)))
        else:
            vuu = tuu = 0.0
        ft = vu / tu
        ftt = (vuu * tu - vu * tuu) / tu**3
        return v, vu, vuu, ft, ftt


def spread_times(times: FloatArray, gap: float) -> FloatArray:
    """Sorted times with the first and last fixed, moved as little as the two passes below allow so
    that neighbours are at least ``gap`` apart (the gap shrinks if the points do not fit otherwise)."""
    m = len(times) - 1
    if m < 1:
        return times
    gap = min(gap, (times[-1] - times[0]) / m)
    k = np.arange(m + 1) * gap
    forward = np.maximum.accumulate(times - k) + k  # t'_i = max(t_i, t'_(i-1) + gap)
    forward[-1] = times[-1]
    backward = np.minimum.accumulate((forward - k)[::-1])[::-1] + k  # t''_i = min(t'_i, t''_(i+1) - gap)
    backward[0] = times[0]
    return backward


def _solve_time(coef_t: FloatArray, t: FloatArray) -> tuple[npt.NDArray[np.intp], FloatArray]:
    """For polynomial segments whose time coordinates run monotonically from one to the next, the
    segment and the parameter u with C_x(u) = t for every t; the left-most root where C_x is flat."""
    segments = len(coef_t)
    # A monotone lookup table of C_x gives a start within 1e-4 of the root; Newton steps, kept inside
    # the table's bracket, then converge to rounding in two or three steps (C_x is a cubic that can be
    # far from linear when control times are uneven, which defeats plain Newton from a linear guess).
    grid = _LOOKUP_U
    xs = _horner(coef_t[:, None, :], grid[None, :]).ravel()
    ss = (np.arange(segments)[:, None] + grid[None, :]).ravel()
    # The left-most root: where control points share a time the curve is vertical there, and its
    # value at that time is the one it arrives with (so the fixed zero at t = 0 always holds).
    i = np.clip(np.searchsorted(xs, t, side="left"), 1, len(xs) - 1)
    x_lo, x_hi = xs[i - 1], xs[i]
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(x_hi > x_lo, np.clip((t - x_lo) / (x_hi - x_lo), 0.0, 1.0), 0.0)
    s = ss[i - 1] + frac * (ss[i] - ss[i - 1])
    seg = np.minimum(s.astype(np.intp), segments - 1)
    u = s - seg
    lo = np.clip(ss[i - 1] - seg, 0.0, 1.0)
    hi = np.clip(ss[i] - seg, 0.0, 1.0)
    c = coef_t[seg]
    dc = c[:, 1:] * np.arange(1, c.shape[1])
    for _ in range(40):
        f = _horner(c, u) - t
        if not np.any(np.abs(f) > 1e-12):
            break
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.clip(u - f / _horner(dc, u), lo, hi)
        u = np.where(np.isfinite(u), u, 0.5 * (lo + hi))
    return seg, u


def _solve_time_compiled(coef_t: FloatArray, t: FloatArray) -> tuple[npt.NDArray[np.intp], FloatArray]:
    return _compiled.solve_time(coef_t, t, _LOOKUP_U)


solve_time = twin("farm.forces.solve_time", _solve_time_compiled if _compiled else None, _solve_time)

SOLVES_KEPT = 8  # time axes whose solution is kept: a CMA-ES run has one, a GP run's rarely repeat


@functools.lru_cache(maxsize=SOLVES_KEPT)
def _solved(coef_t: bytes, segments: int, queries: bytes) -> tuple[npt.NDArray[np.intp], FloatArray]:
    """:func:`_solve_time` of the time coordinates ``coef_t`` (bytes of a (segments, 4) array) at
    ``queries``. The time axis depends on the control times alone, and CMA-ES's candidates all share
    theirs (only the values move), so each of its evaluations would solve the same axis again: a
    third of the force table's cost. Read-only: every caller shares the arrays."""
    seg, u = solve_time(np.frombuffer(coef_t).reshape(segments, 4), np.frombuffer(queries))
    seg.setflags(write=False)
    u.setflags(write=False)
    return seg, u


def spline_coefficients_numpy(
    joints: npt.NDArray[np.int64], values: FloatArray, n_joints: int, t_end: float, min_gap: float
) -> tuple[FloatArray, FloatArray]:
    """Every joint's curve (:meth:`BSplineCurve.through`) laid end to end, (coef_t, coef_v) of shape
    (segments, 4): joint j's time coordinate shifted by j x (t_end + 1), so that one lookup and one
    Newton loop serve every joint; lower orders zero-padded. The pure twin of farm/_forces.pyx."""
    mine = [joints == j for j in range(n_joints)]
    curves = [BSplineCurve.through(values[m, 0], values[m, 1], t_end, min_gap) for m in mine]
    span = t_end + 1.0
    coef_t = np.zeros((sum(len(c.coef_t) for c in curves), 4))
    coef_v = np.zeros_like(coef_t)
    row = 0
    for j, c in enumerate(curves):
        k, width = c.coef_t.shape  # lower orders fill fewer power-basis columns
        coef_t[row : row + k, :width] = c.coef_t
        coef_t[row : row + k, 0] += j * span
        coef_v[row : row + k, :width] = c.coef_v
        row += k
    return coef_t, coef_v


def spline_values_numpy(
    coef_v: FloatArray,
    seg: npt.NDArray[np.intp],
    u: FloatArray,
    times: FloatArray,
    t_end: float,
    n_joints: int,
) -> FloatArray:
    """The table (len(times), n_joints) of the joints' curves at their solved (segment, parameter),
    zero outside (0, t_end). The pure twin of farm/_forces.pyx."""
    values = _horner(coef_v[seg], u).reshape(n_joints, len(times)).T
    inside = (times > 0.0) & (times < t_end)
    return np.where(inside[:, None], values, 0.0)


spline_coefficients = twin(
    "farm.forces.spline_coefficients",
    getattr(_compiled, "spline_coefficients", None),
    spline_coefficients_numpy,
)
spline_values = twin(
    "farm.forces.spline_values", getattr(_compiled, "spline_values", None), spline_values_numpy
)


@functools.lru_cache(maxsize=SOLVES_KEPT)
def _time_axis(dt: float, n_steps: int, t_end: float, n_joints: int) -> tuple[FloatArray, bytes]:
    """The step times and every joint's query times on the common axis (joint j shifted by
    j x (t_end + 1)), as bytes: the same for every genome of a task, and the one bytes object keeps
    its hash, so that the solve's cache does not hash 17 KB a genome."""
    times = step_times(dt, n_steps)
    times.setflags(write=False)
    queries = (times[None, :] + (t_end + 1.0) * np.arange(n_joints)[:, None]).ravel()
    return times, queries.tobytes()


def _spline_table(genome: Genome, dt: float, n_steps: int, t_end: float, n_joints: int) -> FloatArray:
    """All joints' curves at once, on one time axis (:func:`spline_coefficients`)."""
    times, queries = _time_axis(dt, n_steps, t_end, n_joints)
    values = np.ascontiguousarray(genome.values)
    coef_t, coef_v = spline_coefficients(genome.joints, values, n_joints, t_end, dt)
    seg, u = _solved(coef_t.tobytes(), len(coef_t), queries)
    return spline_values(coef_v, seg, u, times, t_end, n_joints)


def step_times(dt: float, n_steps: int) -> FloatArray:
    return np.arange(n_steps, dtype=np.float64) * dt


# Times are compared on the step grid to this fraction of a step: a gene whose start and duration are
# whole multiples of dt covers exactly those steps, whichever way k * dt happens to round.
GRID_TOLERANCE = 1e-6


def first_step_at_or_after(t_in_steps: FloatArray, n_steps: int) -> npt.NDArray[np.intp]:
    """The first step ``k`` with ``k >= t_in_steps`` (a time divided by dt), clipped to [0, n]."""
    return np.clip(np.ceil(t_in_steps - GRID_TOLERANCE), 0, n_steps).astype(np.intp)


def force_table(
    genome: Genome, dt: float, n_steps: int, t_end: float, max_force: tuple[float, ...]
) -> FloatArray:
    """Torque per step and joint, shape (n_steps, n_joints), saturated at each joint's ``max_force``.

    Instructions act on the steps whose start time lies in ``[start, start + duration)`` (compared on
    the step grid, see :data:`GRID_TOLERANCE`); overlapping instructions on one joint add up. The sum
    is then clipped to the actuator's limit, as a real motor saturates. The result does not depend on
    the order of the genes.
    """
    n_joints = len(max_force)
    table = np.zeros((n_steps, n_joints))
    if genome.kind is GenomeKind.INSTRUCTIONS:
        if len(genome):
            v = genome.values
            order = np.lexsort((v[:, 2], v[:, 1], v[:, 0], genome.joints))
            start = v[order, 0] / dt
            first = first_step_at_or_after(start, n_steps)
            last = first_step_at_or_after(start + v[order, 1] / dt, n_steps)
            for j, k0, k1, f in zip(genome.joints[order], first, last, v[order, 2], strict=True):
                table[k0:k1, j] += f
    else:
        table = _spline_table(genome, dt, n_steps, t_end, n_joints)
    limit = np.asarray(max_force, dtype=np.float64)
    return np.clip(table, -limit, limit)
