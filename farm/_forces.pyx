# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The compiled twins of farm/forces.py's spline force table, the two ends of its pipeline: the
curves' power-basis coefficients (:func:`farm.forces.spline_coefficients_numpy`, BSplineCurve.through
for every joint) and their values on the solved time axis (:func:`farm.forces.spline_values_numpy`).
The time axis' solve between them stays NumPy and cached. Every operation is the originals', in the
same order (no fused multiply-add: setup.py), so the tables are the same to the bit
(tests/test_compiled.py). In NumPy the two ends are some 60 small array operations a genome: 127 us
of a 1.8-ms MuJoCo evaluation."""

import numpy as np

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


def spline_coefficients(const long[::1] joints, const double[:, ::1] values, int n_joints, double t_end,
                        double min_gap):
    """(coef_t, coef_v): every joint's curve segments end to end, shape (segments, 4), joint j's time
    coordinate shifted by j x (t_end + 1); as farm.forces.spline_coefficients_numpy."""
    cdef Py_ssize_t genes = joints.shape[0], g, j, i, a, b, n, m, s, p, kk, row = 0, total = 0
    cdef int degree
    cdef double span = t_end + 1.0, acc_t, acc_v, w, tt, vv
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
            # the points after the leading phantom's place: fixed zero, sorted genes, fixed zero
            n = 1
            pt[1] = 0.0
            pv[1] = 0.0
            for g in range(genes):
                if joints[g] != j:
                    continue
                tt, vv = values[g, 0], values[g, 1]
                i = n  # insertion sort: a joint has few points, and it is stable as lexsort is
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
            m = n  # points at pt[1..m]
            if min_gap > 0:
                spread(pt + 1, m, min_gap, scratch)
            degree = 3 if m >= 4 else m - 1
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
                coef_t[row, 0] += j * span
                row += 1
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
