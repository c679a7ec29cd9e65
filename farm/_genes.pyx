# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False
"""The compiled twin of :func:`farm.genome.first_bad_gene_numpy`: the same answer in one pass over a
genome's genes instead of a dozen NumPy calls (a worker checks every genome it is sent, twice: when
the work arrives and when it is simulated, 9 us each for a demo genome in NumPy).
tests/test_compiled.py holds the two to the same answer."""

from libc.math cimport isfinite
from libc.stdint cimport int64_t


def first_bad_gene(
    const int64_t[:] joints, const double[:, :] values, const double[:, :] lo, const double[:, :] hi
):
    """(-1, -1) if every joint is known and every value is finite and within its joint's bounds;
    else the first bad gene: (i, -1) for an unknown joint (all joints are checked before any value),
    (i, c) for the value in column c (row by row)."""
    cdef Py_ssize_t n = joints.shape[0], k = values.shape[1], n_joints = lo.shape[0], i, c
    cdef int64_t j
    cdef double x
    if values.shape[0] != n or lo.shape[1] != k or hi.shape[0] != n_joints or hi.shape[1] != k:
        raise ValueError("the genome's and the bounds' shapes do not fit")
    for i in range(n):
        if joints[i] < 0 or joints[i] >= n_joints:
            return i, -1
    for i in range(n):
        j = joints[i]
        for c in range(k):
            x = values[i, c]
            if not (isfinite(x) and x >= lo[j, c] and x <= hi[j, c]):
                return i, c
    return -1, -1
