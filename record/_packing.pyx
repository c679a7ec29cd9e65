# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False
"""The compiled twin of :func:`record.trajectory.packed_values_numpy`: the same bytes, one pass a
column instead of a dozen NumPy passes over the whole table (a worker packs every trajectory it
simulates: 126 us of a 1.8-ms MuJoCo evaluation in NumPy). tests/test_compiled.py holds the two to
the same bytes and the same errors."""

from libc.math cimport copysign, fabs, isfinite
from libc.stdint cimport int64_t, uint64_t
from libc.stdlib cimport free, malloc
from libc.string cimport memcpy
from cpython.unicode cimport PyUnicode_DecodeUTF8

cdef double LARGEST = 2.0 ** 53  # as record.trajectory._LARGEST: integers stay exact in float64
cdef double SHIFT = 2.0 ** 52  # every double at or past it is an integer


cdef inline double round_half_even(double x) noexcept nogil:
    """np.rint in the default rounding mode, without a call into libm (rint is not inlined for the
    baseline x86-64): adding 2^52 rounds the fraction away, to even on a tie, as rint does."""
    cdef double a = fabs(x)
    if a >= SHIFT:
        return x
    return copysign((a + SHIFT) - SHIFT, x)


def packed_values(const double[:, ::1] rows, const double[::1] quanta, int order):
    """The protobuf zigzag varints of each row's ``order``-th differences (``np.diff`` with a zero
    prepended, ``order`` times) of ``rint(row / quantum)``, rows one after another; ValueError for a
    value that is not finite or too large for its quantum."""
    cdef Py_ssize_t ncols = rows.shape[0], n = rows.shape[1], c, i, k, at = 0
    cdef double x, q
    cdef int64_t v
    cdef uint64_t zz
    if quanta.shape[0] != ncols:
        raise ValueError("one quantum a column")
    if ncols == 0 or n == 0:
        return b""
    cdef int64_t* ints = <int64_t*> malloc(n * sizeof(int64_t))
    cdef unsigned char* out = <unsigned char*> malloc(ncols * n * 10)  # a varint is at most 10 bytes
    if ints == NULL or out == NULL:
        free(ints)
        free(out)
        raise MemoryError()
    try:
        for c in range(ncols):
            q = quanta[c]
            for i in range(n):
                x = rows[c, i] / q
                if not isfinite(x) or fabs(x) >= LARGEST:
                    raise ValueError("a value is not finite, or too large for its column's quantum")
                ints[i] = <int64_t> round_half_even(x)
            for k in range(order):
                for i in range(n - 1, 0, -1):
                    ints[i] -= ints[i - 1]
            for i in range(n):
                v = ints[i]
                zz = (<uint64_t> v << 1) ^ <uint64_t> (v >> 63)
                while zz >= 0x80:
                    out[at] = <unsigned char> ((zz & 0x7F) | 0x80)
                    at += 1
                    zz >>= 7
                out[at] = <unsigned char> zz
                at += 1
        return out[:at]
    finally:
        free(ints)
        free(out)


# -- reading: the recorder checks every trajectory's structure (record/trajectory.py, ``layout``) ------
cdef inline object read_uvarint(const unsigned char[::1] b, Py_ssize_t n, Py_ssize_t* at):
    """As record.trajectory._read_uvarint: at most 10 bytes, "a varint is cut off" past the end or
    past them; the value exact (a Python int) even where the tenth byte takes it past 64 bits."""
    cdef Py_ssize_t i = at[0]
    cdef uint64_t result = 0
    cdef unsigned int shift = 0
    cdef unsigned char byte
    while True:
        if i >= n or shift > 63:
            raise ValueError("a varint is cut off")
        byte = b[i]
        i += 1
        if shift == 63 and (byte & 0x7F) > 1:  # beyond 64 bits: Python's ints, as the original
            at[0] = i
            if byte & 0x80:
                raise ValueError("a varint is cut off")  # the original's next pass: shift 70 > 63
            return int(result) | (int(byte & 0x7F) << 63)
        result |= (<uint64_t> (byte & 0x7F)) << shift
        if not byte & 0x80:
            at[0] = i
            return result
        shift += 7


def protobuf_fields(data):
    """The compiled twin of record.trajectory.protobuf_fields_python: (number, value) of each field of
    a protobuf message, in order; an int for a varint, a memoryview of the bytes of a
    length-delimited field; fixed-width fields passed over. ValueError as the original's."""
    cdef const unsigned char[::1] b = data
    cdef Py_ssize_t n = b.shape[0], i = 0
    cdef object key, length
    cdef Py_ssize_t size
    view = memoryview(data)
    out = []
    while i < n:
        key = read_uvarint(b, n, &i)
        number = key >> 3
        wire = key & 7
        if wire == 0:
            out.append((number, read_uvarint(b, n, &i)))
        elif wire == 2:
            length = read_uvarint(b, n, &i)
            if i + length > n:
                raise ValueError("a field is cut off")
            size = length
            out.append((number, view[i : i + size]))
            i += size
        elif wire == 1 or wire == 5:
            i += 8 if wire == 1 else 4
        else:
            raise ValueError(f"unexpected wire type {wire}")
    return out


def varint_count(values):
    """The compiled twin of record.trajectory.varint_count_numpy: how many varints ``values`` holds,
    one after another; -1 when one is cut off at the end or longer than 10 bytes."""
    cdef const unsigned char[::1] b = values
    cdef Py_ssize_t n = b.shape[0], i, count = 0, run = 0
    for i in range(n):
        run += 1
        if b[i] < 0x80:
            count += 1
            run = 0
        elif run >= 10:
            return -1
    if run:
        return -1
    return count


cdef inline double le_double(const unsigned char[::1] b, Py_ssize_t i) noexcept nogil:
    """The little-endian double at b[i:i+8], on any host."""
    cdef uint64_t bits = 0
    cdef int k
    for k in range(8):
        bits |= (<uint64_t> b[i + k]) << (8 * k)
    cdef double x
    memcpy(&x, &bits, 8)
    return x


cdef inline bint read_short(
    const unsigned char[::1] b, Py_ssize_t n, Py_ssize_t* at, uint64_t* out
) noexcept nogil:
    """A varint of at most 9 bytes (under 2^63) at at[0], in C: True and ``at`` moved past it; False,
    and nothing moved, for anything else (longer, or cut off): read_uvarint then reads it, or says why."""
    cdef Py_ssize_t i = at[0]
    cdef uint64_t result = 0
    cdef unsigned int shift = 0
    cdef unsigned char byte
    while i < n and shift < 63:
        byte = b[i]
        i += 1
        result |= (<uint64_t> (byte & 0x7F)) << shift
        if not byte & 0x80:
            at[0] = i
            out[0] = result
            return True
        shift += 7
    return False


def layout_fields(data):
    """The compiled twin of record.trajectory.layout_fields_python: (eval id, column names, samples,
    differences' order, quanta, the values' bytes) of a legfarm.PackedTrajectory, its varints counted
    and not decoded, in one pass; ValueError in the original's words, and for the original's reasons
    in its order (a message that cannot be read at all before a field it reads wrongly)."""
    cdef const unsigned char[::1] b = data
    cdef Py_ssize_t n = b.shape[0], i = 0, size, k, start = 0, end = 0, count = 0, run = 0
    cdef uint64_t short_key, short_value, number, word
    cdef int wire
    cdef object key, length, value
    cdef object problem = None  # the first field read wrongly, raised once the whole message reads
    view = memoryview(data)
    eval_id = samples = order = 0
    names = []
    quanta = []
    try:
        while i < n:
            if read_short(b, n, &i, &short_key):
                number, wire = short_key >> 3, short_key & 7
            else:  # a key of ten bytes: past 2^63, or a small one padded out (protobuf allows it)
                key = read_uvarint(b, n, &i)
                number = key >> 3 if key >> 3 < 7 else 7  # 7: a number this message does not read
                wire = key & 7
            if wire == 0:
                if read_short(b, n, &i, &short_value):
                    value = short_value
                else:
                    value = read_uvarint(b, n, &i)
                if number == 1:
                    eval_id = value
                elif number == 2:
                    samples = value
                elif number == 3:
                    order = value
            elif wire == 2:
                if read_short(b, n, &i, &short_value):
                    length = short_value
                else:
                    length = read_uvarint(b, n, &i)
                if i + length > n:
                    raise ValueError("a field is cut off")
                size = length
                if problem is None:
                    if number == 4:
                        names.append(PyUnicode_DecodeUTF8(<const char*> &b[i], size, "replace"))
                    elif number == 5:
                        if size % 8:
                            problem = "quanta are not doubles"
                        else:
                            for k in range(0, size, 8):
                                quanta.append(le_double(b, i + k))
                    elif number == 6:
                        if end > start:
                            problem = "its values come in two pieces"
                        else:
                            start, end = i, i + size
                i += size
            elif wire == 1 or wire == 5:
                i += 8 if wire == 1 else 4
            else:
                raise ValueError(f"unexpected wire type {wire}")
        if problem is not None:
            raise ValueError(problem)
    except ValueError as exc:
        raise ValueError(f"legfarm.PackedTrajectory: {exc}") from None
    k = start
    while k < end:  # varint_count, over the values in place: eight one-byte varints at a time
        if run == 0 and k + 8 <= end:
            memcpy(&word, &b[k], 8)
            if not word & 0x8080808080808080ULL:
                count += 8
                k += 8
                continue
        run += 1
        if b[k] < 0x80:
            count += 1
            run = 0
        elif run >= 10:
            run = -1
            break
        k += 1
    if run:
        raise ValueError("legfarm.PackedTrajectory: a value is cut off or longer than 10 bytes")
    if count != len(names) * samples:
        raise ValueError(
            f"legfarm.PackedTrajectory: {count} values for {len(names)} columns of {samples} samples"
        )
    return eval_id, tuple(names), samples, order, tuple(quanta), view[start:end]
