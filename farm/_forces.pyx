# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The compiled twins of farm/forces.py's spline force table: the curves' power-basis coefficients
(:func:`farm.forces.spline_coefficients_numpy`, BSplineCurve.through for every joint), the solve of
their time axis (:func:`farm.forces._solve_time`, cached by its caller) and their values there
(:func:`farm.forces.spline_values_numpy`). Every operation is the originals', in the same order (no
fused multiply-add: setup.py), so the tables are the same to the bit (tests/test_compiled.py). In
NumPy the force table is some 60 small array operations a genome: 127 us of a 1.8-ms MuJoCo
evaluation, 330 us where the time axis is solved again."""

import numpy as np

from libc.math cimport fabs, isfinite
from libc.stdlib cimport free, malloc

# farm.forces.BASIS, the same divisions: rows are powers u^0..u^p, columns control points
cdef double B1[2][2]
cdef double B2[3][3]
cdef double B3[4][4]


cdef void _fill() noexcept:
    cdef int p, k
    one = ((1.0, 0.0), (-1.0, 1.0))
    two = ((1.0, 1.0, 0.0), (-2.0, 2.0, 0.0), (1.0, -2.0, 1.0))
    three = ((1.0, 4.0, 1.0, 0.0), (-3.0, 0.0, 3.0, 0.0), (3.0, -6.0, 3.0, 0.0), (-1.0, 3.0, -3.0, 1.0))
    for p in range(2):
        for k in range(2):
            B1[p][k] = one[p][k]
    for p in range(3):
        for k in range(3):
            B2[p][k] = two[p][k] / 2.0
    for p in range(4):
        for k in range(4):
            B3[p][k] = three[p][k] / 6.0


_fill()


cdef inline double basis(int degree, int p, int k) noexcept nogil:
    if degree == 3:
        return B3[p][k]
    if degree == 2:
        return B2[p][k]
    return B1[p][k]


cdef inline bint before(double t0, double v0, double t1, double v1) noexcept nogil:
    """np.lexsort((v, t))'s order: by time, ties by value (equal points: either, they are equal)."""
    return t0 < t1 or (t0 == t1 and v0 < v1)


cdef void spread(double* t, Py_ssize_t count, double gap, double* k) noexcept nogil:
    """farm.forces.spread_times in place, ``k`` scratch of ``count`` doubles."""
    cdef Py_ssize_t m = count - 1, i
    cdef double first = t[0], last = t[m], run, x
    if m < 1:
        return
    x = (last - first) / m
    if x < gap:
        gap = x
    for i in range(count):
        k[i] = <double> i * gap
    run = t[0] - k[0]
    t[0] = run + k[0]
    for i in range(1, count):  # forward = np.maximum.accumulate(times - k) + k
        x = t[i] - k[i]
        if x > run:
            run = x
        t[i] = run + k[i]
    t[m] = last
    run = t[m] - k[m]
    t[m] = run + k[m]
    for i in range(m - 1, -1, -1):  # backward = np.minimum.accumulate((forward - k)[::-1])[::-1] + k
        x = t[i] - k[i]
        if x < run:
            run = x
        t[i] = run + k[i]
    t[0] = first


cdef Py_ssize_t joint_points(const long[::1] joints, const double[:, ::1] values, long j, double t_end,
                             double* pt, double* pv) noexcept:
    """Joint j's points at pt[1..m], pv[1..m] (m returned): the fixed zero, its genes sorted as
    np.lexsort((v, t)) sorts them (by time, ties by value; insertion sort, stable as lexsort: a
    joint has few points), the fixed zero at t_end. pt[0] and pt[m + 1] are left for the phantoms."""
    cdef Py_ssize_t n = 1, g, i
    cdef double tt, vv
    pt[1] = 0.0
    pv[1] = 0.0
    for g in range(joints.shape[0]):
        if joints[g] != j:
            continue
        tt, vv = values[g, 0], values[g, 1]
        i = n
        while i > 1 and before(tt, vv, pt[i], pv[i]):
            pt[i + 1] = pt[i]
            pv[i + 1] = pv[i]
            i -= 1
        pt[i + 1] = tt
        pv[i + 1] = vv
        n += 1
    n += 1
    pt[n] = t_end
    pv[n] = 0.0
    return n


cdef Py_ssize_t joint_segments(double* pt, double* pv, Py_ssize_t m, double shift, double[:, ::1] coef_t,
                               double[:, ::1] coef_v, Py_ssize_t row) noexcept:
    """BSplineCurve.through's coefficients of the points pt[1..m] into rows ``row`` on (returns the
    next free row), the time coordinate's constant term shifted by ``shift``."""
    cdef int degree = 3 if m >= 4 else m - 1
    cdef Py_ssize_t a, b, s, p, kk
    cdef double acc_t, acc_v, w
    if degree == 3:  # ext = [2 P0 - P1, points, 2 Pm - Pm-1]
        pt[0] = 2 * pt[1] - pt[2]
        pv[0] = 2 * pv[1] - pv[2]
        pt[m + 1] = 2 * pt[m] - pt[m - 1]
        pv[m + 1] = 2 * pv[m] - pv[m - 1]
        a, b = 0, m + 1
    elif degree == 2:  # ext = [P0, points, Pm]
        pt[0] = pt[1]
        pv[0] = pv[1]
        pt[m + 1] = pt[m]
        pv[m + 1] = pv[m]
        a, b = 0, m + 1
    else:
        a, b = 1, m
    for s in range(b - a + 1 - degree):
        for p in range(degree + 1):
            acc_t = 0.0
            acc_v = 0.0
            for kk in range(degree + 1):  # einsum's order: k ascending from 0.0
                w = basis(degree, p, kk)
                acc_t = acc_t + w * pt[a + s + kk]
                acc_v = acc_v + w * pv[a + s + kk]
            coef_t[row, p] = acc_t
            coef_v[row, p] = acc_v
        coef_t[row, 0] += shift
        row += 1
    return row


def spline_coefficients(const long[::1] joints, const double[:, ::1] values, int n_joints, double t_end,
                        double min_gap):
    """(coef_t, coef_v): every joint's curve segments end to end, shape (segments, 4), joint j's time
    coordinate shifted by j x (t_end + 1); as farm.forces.spline_coefficients_numpy."""
    cdef Py_ssize_t genes = joints.shape[0], g, j, n, m, row = 0, total = 0
    cdef double span = t_end + 1.0
    for j in range(n_joints):  # a joint's segments: its points (genes and the 2 fixed zeros) less one
        n = 2
        for g in range(genes):
            n += joints[g] == j
        total += 3 if n == 3 else n - 1  # a quadratic's ends are doubled: 3 segments
    coef_t_a = np.zeros((total, 4))
    coef_v_a = np.zeros((total, 4))
    cdef double[:, ::1] coef_t = coef_t_a
    cdef double[:, ::1] coef_v = coef_v_a
    cdef double* pt = <double*> malloc((genes + 4) * sizeof(double))
    cdef double* pv = <double*> malloc((genes + 4) * sizeof(double))
    cdef double* scratch = <double*> malloc((genes + 4) * sizeof(double))
    if pt == NULL or pv == NULL or scratch == NULL:
        free(pt)
        free(pv)
        free(scratch)
        raise MemoryError()
    try:
        for j in range(n_joints):
            m = joint_points(joints, values, j, t_end, pt, pv)
            if min_gap > 0:
                spread(pt + 1, m, min_gap, scratch)
            row = joint_segments(pt, pv, m, j * span, coef_t, coef_v, row)
    finally:
        free(pt)
        free(pv)
        free(scratch)
    if row != total:
        raise AssertionError(f"{row} segments written, {total} counted")
    return coef_t_a, coef_v_a


def spline_values(const double[:, ::1] coef_v, const long[::1] seg, const double[::1] u,
                  const double[::1] times, double t_end, int n_joints):
    """The table (len(times), n_joints): each joint's values on its solved parameters, zero outside
    (0, t_end); as farm.forces.spline_values_numpy."""
    cdef Py_ssize_t steps = times.shape[0], j, k, q, sg
    cdef double x, uu
    table_a = np.empty((steps, n_joints))
    cdef double[:, ::1] table = table_a
    for j in range(n_joints):
        for k in range(steps):
            q = j * steps + k
            sg = seg[q]
            uu = u[q]
            x = coef_v[sg, 3] * uu  # farm.forces._horner, degree 3 (lower orders are zero-padded)
            x = (x + coef_v[sg, 2]) * uu
            x = (x + coef_v[sg, 1]) * uu
            x = x + coef_v[sg, 0]
            table[k, j] = x if times[k] > 0.0 and times[k] < t_end else 0.0
    return table_a


cdef inline double horner4(const double[:, ::1] c, Py_ssize_t r, double u) noexcept nogil:
    """farm.forces._horner of row ``r``'s four power-basis coefficients."""
    cdef double x = c[r, 3] * u
    x = (x + c[r, 2]) * u
    x = (x + c[r, 1]) * u
    return x + c[r, 0]


cdef inline double clip(double x, double lo, double hi) noexcept nogil:
    """np.clip: np.minimum(np.maximum(x, lo), hi), NaN kept."""
    if x != x:
        return x
    if x < lo:
        x = lo
    if x > hi:
        x = hi
    return x


cdef void newton(const double[:, ::1] coef_t, const double[::1] t, const long[::1] seg, double[::1] u,
                 const double[::1] lo, const double[::1] hi, double[::1] fs) noexcept:
    """The original's Newton steps: every query at once, until none is off by more than 1e-12 (at
    most 40), each step kept inside its bracket and a step that is not finite replaced by the
    bracket's middle."""
    cdef Py_ssize_t n = t.shape[0], q, s, it
    cdef double f, d, x, uu
    cdef bint moving
    for it in range(40):
        moving = False
        for q in range(n):
            f = horner4(coef_t, seg[q], u[q]) - t[q]
            fs[q] = f
            if fabs(f) > 1e-12:
                moving = True
        if not moving:
            break
        for q in range(n):
            s = seg[q]
            uu = u[q]
            d = (coef_t[s, 3] * 3) * uu  # _horner of dc = c[1:] * (1, 2, 3)
            d = (d + coef_t[s, 2] * 2) * uu
            d = d + coef_t[s, 1] * 1
            x = clip(uu - fs[q] / d, lo[q], hi[q])
            u[q] = x if isfinite(x) else 0.5 * (lo[q] + hi[q])


def solve_time(const double[:, ::1] coef_t, const double[::1] t, const double[::1] grid):
    """(seg, u) with C_x(u) = t on segment seg for every t, as farm.forces._solve_time: the
    same lookup table on ``grid``, NumPy's own binary search (its bounds carried from one key to the
    next, so that a table that rounding made not quite monotone gives NumPy's index), then Newton
    steps for every query at once until none moves by more than 1e-12 (at most 40)."""
    cdef Py_ssize_t segments = coef_t.shape[0], points = grid.shape[0], total = segments * points
    cdef Py_ssize_t n = t.shape[0], q, s, g, i, lo_i, hi_i, mid
    cdef double key, last, x_lo, x_hi, frac, sv
    xs_a = np.empty(total)
    ss_a = np.empty(total)
    seg_a = np.empty(n, dtype=np.intp)
    u_a = np.empty(n)
    lo_a = np.empty(n)
    hi_a = np.empty(n)
    f_a = np.empty(n)
    cdef double[::1] xs = xs_a, ss = ss_a, u = u_a, lo = lo_a, hi = hi_a, fs = f_a
    cdef long[::1] seg = seg_a
    for s in range(segments):
        for g in range(points):
            xs[s * points + g] = horner4(coef_t, s, grid[g])
            ss[s * points + g] = <double> s + grid[g]
    lo_i, hi_i = 0, total
    last = t[0] if n else 0.0
    for q in range(n):
        key = t[q]
        if last < key:  # numpy's npy_binsearch, side="left"
            hi_i = total
        else:
            lo_i = 0
            hi_i = hi_i + 1 if hi_i < total else total
        last = key
        while lo_i < hi_i:
            mid = lo_i + ((hi_i - lo_i) >> 1)
            if xs[mid] < key:
                lo_i = mid + 1
            else:
                hi_i = mid
        i = lo_i
        if i < 1:
            i = 1
        if i > total - 1:
            i = total - 1
        x_lo, x_hi = xs[i - 1], xs[i]
        frac = clip((key - x_lo) / (x_hi - x_lo), 0.0, 1.0) if x_hi > x_lo else 0.0
        sv = ss[i - 1] + frac * (ss[i] - ss[i - 1])
        s = <Py_ssize_t> sv
        if s > segments - 1:
            s = segments - 1
        seg[q] = s
        u[q] = sv - <double> s
        lo[q] = clip(ss[i - 1] - <double> s, 0.0, 1.0)
        hi[q] = clip(ss[i] - <double> s, 0.0, 1.0)
    newton(coef_t, t, seg, u, lo, hi, fs)
    return seg_a, u_a
