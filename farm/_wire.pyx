# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False
"""The compiled twin of :func:`farm.wire.decoded_result_python`: a worker's result as the coordinator
decodes and checks it, for every result it is sent (about 7 us of Python a result, a fifth of the
demo coordinator's own Python). It takes the forms a worker sends (exact ints, floats, strings and
bytes; no trajectory) and returns None for anything else, good or bad: the original then decides,
and says why it refuses. tests/test_compiled.py holds the two to the same answers."""

from cpython.bytes cimport PyBytes_AS_STRING, PyBytes_GET_SIZE
from cpython.float cimport PyFloat_FromDouble
from cpython.long cimport PyLong_FromLong
from cpython.tuple cimport PyTuple_New, PyTuple_SET_ITEM
from cpython.ref cimport Py_INCREF
from libc.math cimport isnan
from libc.stdint cimport int32_t
from libc.string cimport memcpy

import sys

from farm.termination import Cut, ErrorProfile, ProfileError, check_profile

# farm.wire imports this module; what this one needs of it is read at the first call, so that either
# may be imported first (farm.wire would take a half-made module for one that was not built)
cdef object WireResult = None
cdef Py_ssize_t DIGEST_BYTES = 0, TOKEN_BYTES = 0
cdef dict _CUTS = {c.value: c for c in Cut}
cdef bint _LITTLE = sys.byteorder == "little"  # the columns are little-endian on the wire
cdef object _ID_MAX = 2**63 - 1
cdef object _N_MAX = 2**31 - 1
cdef double _INF = float("inf")


cdef inline bint _is_int(object v):  # an int, not a bool (bool is an int subclass: not exact int)
    return type(v) is int


cdef inline bint _real_in(object v, double lo, double hi):
    """An exact float within [lo, hi] (NaN never): the forms a worker sends; ints go to the original."""
    cdef double x
    if type(v) is not float:
        return False
    x = <double>v
    return not isnan(x) and lo <= x <= hi


cdef tuple _values(bytes raw, Py_ssize_t size):
    """A column's little-endian values as Python numbers: int32 (``size`` 4) or float64 (8)."""
    cdef Py_ssize_t count = PyBytes_GET_SIZE(raw) // size, i
    cdef tuple out = PyTuple_New(count)
    cdef const char* p = PyBytes_AS_STRING(raw)
    cdef int32_t k
    cdef double x
    cdef object item
    for i in range(count):
        if size == 4:
            memcpy(&k, p + 4 * i, 4)
            item = PyLong_FromLong(k)
        else:
            memcpy(&x, p + 8 * i, 8)
            item = PyFloat_FromDouble(x)
        Py_INCREF(item)  # the tuple takes this reference
        PyTuple_SET_ITEM(out, i, item)
    return out


cdef object _column(object raw, Py_ssize_t size, Py_ssize_t n):
    """The column's bytes, if they hold whole values and at most ``n`` of them; else None."""
    if type(raw) is not bytes:
        return None
    cdef Py_ssize_t length = PyBytes_GET_SIZE(raw)
    if length % size or length // size > n:
        return None
    return raw


cdef object _profile(object obj, object n_steps, object check_every, bint signed):
    if type(obj) is not dict:
        return None
    cdef dict d = <dict>obj
    cut = _CUTS.get(d.get("cut")) if type(d.get("cut")) is str else None
    n = d.get("n")
    steps = d.get("steps")
    if cut is None or not _is_int(n) or not _is_int(steps) or not (1 <= n <= _N_MAX) or not (0 <= steps <= n):
        return None
    cdef Py_ssize_t count = n
    k = _column(d.get("k"), 4, count)
    d2 = _column(d.get("d2"), 8, count)
    e = _column(d.get("e"), 8, count)
    error, width, bound = d.get("error"), d.get("width"), d.get("bound")
    if k is None or d2 is None or e is None:
        return None
    if not (
        _real_in(error, -_INF if signed else 0.0, _INF) and _real_in(width, 0.0, _INF) and _real_in(bound, 0.0, _INF)
    ):
        return None
    profile = ErrorProfile(
        n, steps, error, cut, width, bound,
        _values(k, 4), _values(d2, 8), _values(e, 8),
    )
    try:
        return check_profile(profile, n if n_steps is None else n_steps, check_every, signed)
    except ProfileError:
        return None


def decoded_result(object item, object n_steps, object check_every, str platform, bint signed):
    """The WireResult of ``item`` (a result's list off the wire), or None: refused, or not of the
    forms taken here (the original decides those)."""
    global WireResult, DIGEST_BYTES, TOKEN_BYTES
    if WireResult is None:
        from farm import wire

        WireResult, DIGEST_BYTES, TOKEN_BYTES = wire.WireResult, wire.DIGEST_BYTES, wire.TOKEN_BYTES
    if not _LITTLE or type(item) is not list or len(<list>item) != 8:
        return None
    eval_id, attempt, profile, wall, error, traj, token, traj_digest = <list>item
    if traj is not None or error is not None or profile is None:  # the original takes these
        return None
    if type(traj_digest) is not bytes or (len(traj_digest) != 0 and len(traj_digest) != DIGEST_BYTES):
        return None
    if type(token) is not bytes or len(token) != TOKEN_BYTES:
        return None
    if not _is_int(eval_id) or not (0 <= eval_id <= _ID_MAX) or not _is_int(attempt) or not (0 <= attempt <= 1_000_000):
        return None
    if not _real_in(wall, 0.0, 1e6):
        return None
    p = _profile(profile, n_steps, check_every, signed)
    if p is None:
        return None
    return WireResult(eval_id, attempt, p, wall, None, None, token, platform, traj_digest)
