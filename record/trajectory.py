"""An evaluation's trajectory as the record keeps it (docs/recording.md, "Trajectories").

``legfarm.PackedTrajectory`` (record format 5 on): every column in fixed point, at the quantum of
:data:`QUANTA` (1 µs, 1 µm, 1 µrad, 0.1 mN m; a contact is 0 or 1), stored as its third differences in
protobuf zigzag varints. The simulation's signals are smooth, so the third differences are small
integers: a complete leg run takes about 3 KB after the record's zstd, against 23 KB as float32.
``legfarm.Trajectory`` (formats 1 to 4: float32 columns) is still read, never written.

The same bytes travel from a worker to the recorder (record/feed.py) and into the file, so the
digest a worker sends with its result is the digest of what the file holds. Encoding and decoding
are NumPy throughout (tens of microseconds a trajectory): no Python per sample.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from google.protobuf import descriptor_pb2

from farm.compiled import twin
from farm.frozen import direct_init

try:
    from record._packing import layout_fields as _compiled_layout_fields
    from record._packing import packed_values as _compiled_packed_values
    from record._packing import protobuf_fields as _compiled_protobuf_fields
    from record._packing import varint_count as _compiled_varint_count
except ImportError:  # not built (no compiler at install): the pure originals run
    _compiled_layout_fields = None  # type: ignore[assignment]
    _compiled_packed_values = None  # type: ignore[assignment]
    _compiled_protobuf_fields = None  # type: ignore[assignment]
    _compiled_varint_count = None  # type: ignore[assignment]

FloatColumns = dict[str, npt.NDArray[np.float32]]

# legfarm.Trajectory's columns, in field order; a walk's add the rest (docs/tasks.md)
TRAJECTORY_FIELDS = ("t", "tcp_x", "tcp_y", "tcp_z", "q0", "q1", "q2", "tau0", "tau1", "tau2")
WALK_FIELDS = (
    *(f"q{j}" for j in range(3, 18)),
    *(f"tau{j}" for j in range(3, 18)),
    "body_qx", "body_qy", "body_qz", "body_qw",
    *(f"contact{leg}" for leg in range(6)),
)  # fmt: skip
ALL_TRAJECTORY_FIELDS = TRAJECTORY_FIELDS + WALK_FIELDS

DELTA_ORDER = 3  # third differences: of the sizes measured (benchmarks/record.py), the smallest


def _quantum(column: str) -> float:
    if column == "t":
        return 1e-6  # s
    if column.startswith("tau"):
        return 1e-4  # N m: 1/30,000 of the leg's largest torque
    if column.startswith("contact"):
        return 1.0  # touches the ground or not
    return 1e-6  # m (tcp_*, the walker's body), rad (q*), and the body's unit quaternion (body_q*)


QUANTA = {name: _quantum(name) for name in ALL_TRAJECTORY_FIELDS}
_LARGEST = 2**53  # integers of a column stay exact in float64 and far from int64's end


# -- varints, vectorized ------------------------------------------------------------------------------
def _varints(values: npt.NDArray[np.int64]) -> bytes:
    """Protobuf zigzag varints of ``values`` (sint64), concatenated. Nearly every third difference of
    a trajectory fits one byte: the whole array is written as if all did, and the few longer ones are
    then spread out byte by byte."""
    zz = ((values << 1) ^ (values >> 63)).astype(np.uint64)
    long = np.flatnonzero(zz >= 0x80)
    if not len(long):
        return zz.astype(np.uint8).tobytes()
    extra = np.zeros(len(long), dtype=np.int64)  # bytes beyond the first, of each long value
    rest = zz[long] >> np.uint64(7)
    while (rest > 0).any():
        extra += rest > 0
        rest >>= np.uint64(7)
    width = np.ones(len(zz), dtype=np.int64)
    width[long] += extra
    starts = np.cumsum(width) - width
    out = np.empty(int(starts[-1] + width[-1]), dtype=np.uint8)
    first = (zz & np.uint64(0x7F)).astype(np.uint8)
    first[long] |= 0x80
    out[starts] = first
    at, level, left = starts[long], zz[long], extra
    while len(at):  # the next byte of each long value; 0x80 on all but its last
        at, level = at + 1, level >> np.uint64(7)
        out[at] = (level & np.uint64(0x7F)).astype(np.uint8) | ((left > 1).astype(np.uint8) << 7)
        keep = left > 1
        at, level, left = at[keep], level[keep], left[keep] - 1
    return out.tobytes()


def _unvarints(data: bytes | memoryview) -> npt.NDArray[np.int64]:
    """Inverse of :func:`_varints`; ValueError for a cut or oversized varint."""
    b = np.frombuffer(data, dtype=np.uint8)
    if not len(b):
        return np.zeros(0, dtype=np.int64)
    if b[-1] & 0x80:
        raise ValueError("a varint is cut off")
    if not (b & 0x80).any():  # every value one byte long: the common case
        zz = b.astype(np.uint64)
    else:
        ends = np.flatnonzero(b < 0x80)
        starts = np.concatenate(([0], ends[:-1] + 1))
        lengths = ends - starts + 1
        if lengths.max() > 10:
            raise ValueError("a varint is longer than 10 bytes")
        position = (np.arange(len(b)) - np.repeat(starts, lengths)).astype(np.uint64)
        zz = np.add.reduceat((b & 0x7F).astype(np.uint64) << (position * np.uint64(7)), starts)
    return ((zz >> np.uint64(1)).astype(np.int64)) ^ -((zz & np.uint64(1)).astype(np.int64))


def _uvarint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte = n & 0x7F
        n >>= 7
        if n:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def leading_eval_id(data: bytes) -> int | None:
    """The eval id of a /trajectory message whose first field is its eval id, as :func:`pack` and
    :func:`pack_floats` write it, read without decoding the rest; None if it does not begin so (an
    eval id 0 is left out, and another writer's fields may come in another order): decode it whole.
    A run's report wants one trajectory of thousands (record/reader.py, load_run)."""
    if not data or data[0] != 0x08:
        return None
    try:
        return _read_uvarint(memoryview(data), 1)[0]
    except ValueError:
        return None


def _read_uvarint(view: memoryview, i: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        if i >= len(view) or shift > 63:
            raise ValueError("a varint is cut off")
        byte = view[i]
        i += 1
        result |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return result, i
        shift += 7


# -- legfarm.PackedTrajectory -------------------------------------------------------------------------
def _length_delimited(number: int, payload: bytes) -> bytes:
    return _uvarint(number << 3 | 2) + _uvarint(len(payload)) + payload


def pack(eval_id: int, columns: dict[str, npt.ArrayLike]) -> bytes:
    """The legfarm.PackedTrajectory of ``columns`` (name -> samples, all of one length), in the order
    given. ValueError for a name without a quantum, columns of different lengths, or a value that is
    not finite or too large for its quantum."""
    names = list(columns)
    unknown = [c for c in names if c not in QUANTA]
    if unknown:
        raise ValueError(f"no quantum for the column(s) {', '.join(unknown)}")
    rows = [np.asarray(columns[c], dtype=np.float64) for c in names]
    n = len(rows[0]) if rows else 0
    if any(r.shape != (n,) for r in rows):
        raise ValueError("the columns are not all of one length")
    quanta, header = _columns_header(tuple(names))
    values = packed_values(np.stack(rows) if rows else np.zeros((0, 0)), quanta, DELTA_ORDER)
    parts = [b"\x08" + _uvarint(eval_id)] if eval_id else []
    if n:
        parts.append(b"\x10" + _uvarint(n))
    parts.append(header)
    if values:  # as protobuf does, an empty packed field is left out
        parts.append(_length_delimited(6, values))
    return b"".join(parts)


@functools.lru_cache(maxsize=16)
def _columns_header(names: tuple[str, ...]) -> tuple[npt.NDArray[np.float64], bytes]:
    """The columns' quanta (read-only), and fields 3 to 5 (the differences' order, the column names,
    their quanta): the same for every trajectory of a task, 27 varints to write."""
    quanta = np.array([QUANTA[c] for c in names], dtype=np.float64)
    quanta.setflags(write=False)
    parts = [b"\x18" + _uvarint(DELTA_ORDER)]
    parts += [_length_delimited(4, c.encode()) for c in names]
    if names:
        parts.append(_length_delimited(5, quanta.astype("<f8").tobytes()))
    return quanta, b"".join(parts)


def packed_values_numpy(rows: npt.NDArray[np.float64], quanta: npt.NDArray[np.float64], order: int) -> bytes:
    """The varints of field 6: each row (a column of the trajectory) in fixed point at its quantum,
    its ``order``-th differences, rows one after another; ValueError for a value that is not finite or
    too large for its quantum. The pure twin of record/_packing.pyx, which workers run when it is
    built (tests/test_compiled.py: the same bytes)."""
    scaled = rows / quanta[:, None]
    if not np.isfinite(scaled).all() or (np.abs(scaled) >= _LARGEST).any():
        raise ValueError("a value is not finite, or too large for its column's quantum")
    ints = np.rint(scaled).astype(np.int64)
    for _ in range(order):
        ints = np.diff(ints, axis=1, prepend=0)
    return _varints(ints.ravel()) if ints.size else b""


packed_values = twin("record.trajectory.packed_values", _compiled_packed_values, packed_values_numpy)


@direct_init
@dataclass(frozen=True)
class Layout:
    """What a legfarm.PackedTrajectory holds, read without decoding its values (:func:`layout`)."""

    eval_id: int
    columns: tuple[str, ...]
    samples: int
    delta_order: int
    quanta: tuple[float, ...]
    values: memoryview  # the packed varints, one after another (count: ``len(columns) * samples``)


def _fields(data: bytes) -> Iterator[tuple[int, int | memoryview]]:
    """(number, value) of each field of a protobuf message, in order: an int for a varint, the bytes
    of a length-delimited field; fixed-width fields are passed over. ValueError for a cut message or
    a wire type protobuf does not have."""
    view = memoryview(data)
    i = 0
    while i < len(view):
        key, i = _read_uvarint(view, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _read_uvarint(view, i)
            yield number, value
        elif wire == 2:
            length, i = _read_uvarint(view, i)
            if i + length > len(view):
                raise ValueError("a field is cut off")
            yield number, view[i : i + length]
            i += length
        elif wire in (1, 5):
            i += 8 if wire == 1 else 4
        else:
            raise ValueError(f"unexpected wire type {wire}")


def protobuf_fields_python(data: bytes) -> list[tuple[int, int | memoryview]]:
    """Every field of :func:`_fields`, in a list. The pure twin of record/_packing.pyx's, which the
    recorder runs when it is built: it reads every trajectory's fields before it writes it, and this
    walk was the largest part of its Python time in a profile (tests/test_compiled.py: the same fields
    and the same errors)."""
    return list(_fields(data))


def varint_count_numpy(values: bytes | memoryview) -> int:
    """How many varints ``values`` holds, one after another (each ends at a byte under 0x80 and has
    at most 10 bytes); -1 when one is cut off at the end or is longer. The pure twin of
    record/_packing.pyx's."""
    # the gaps between ends without np.diff's prepend, which cost the recorder as much again as the
    # rest (50 us of 100 a trajectory)
    ends = (np.frombuffer(values, dtype=np.uint8) < 0x80).nonzero()[0]
    if len(values) and (
        not len(ends)
        or ends[-1] != len(values) - 1
        or ends[0] > 9
        or (len(ends) > 1 and int((ends[1:] - ends[:-1]).max()) > 10)
    ):
        return -1
    return len(ends)


protobuf_fields = twin("record.trajectory.protobuf_fields", _compiled_protobuf_fields, protobuf_fields_python)
varint_count = twin("record.trajectory.varint_count", _compiled_varint_count, varint_count_numpy)


def layout(data: bytes) -> Layout:
    """The fields of a legfarm.PackedTrajectory, its varints counted and not decoded; ValueError for
    bytes that are no such message, or whose values do not fill its columns exactly."""
    return Layout(*layout_fields(data))


def layout_fields_python(data: bytes) -> tuple[int, tuple[str, ...], int, int, tuple[float, ...], memoryview]:
    """:func:`layout`'s fields: (eval id, column names, samples, differences' order, quanta, the
    values' bytes). The pure twin of record/_packing.pyx's, which the recorder runs when it is built:
    it reads every trajectory before it writes it, and this was the largest part of its Python
    (tests/test_compiled.py: the same fields and the same errors)."""
    head = {1: 0, 2: 0, 3: 0}  # eval id, samples, differences' order
    names: list[str] = []
    quanta: list[float] = []
    values = memoryview(b"")
    try:
        for number, field in protobuf_fields(data):
            if isinstance(field, int):
                head[number] = field
            elif number == 4:
                names.append(bytes(field).decode("utf-8", "replace"))
            elif number == 5:
                if len(field) % 8:
                    raise ValueError("quanta are not doubles")
                quanta += np.frombuffer(field, dtype="<f8").tolist()
            elif number == 6:
                if len(values):
                    raise ValueError("its values come in two pieces")
                values = field
    except ValueError as exc:
        raise ValueError(f"legfarm.PackedTrajectory: {exc}") from None
    eval_id, samples, order = head[1], head[2], head[3]
    count = varint_count(values)
    if count < 0:
        raise ValueError("legfarm.PackedTrajectory: a value is cut off or longer than 10 bytes")
    if count != len(names) * samples:
        raise ValueError(
            f"legfarm.PackedTrajectory: {count} values for {len(names)} columns of {samples} samples"
        )
    return eval_id, tuple(names), samples, order, tuple(quanta), values


layout_fields = twin("record.trajectory.layout_fields", _compiled_layout_fields, layout_fields_python)


def unpack(data: bytes) -> tuple[int, FloatColumns]:
    """Inverse of :func:`pack` (to within a quantum), as float32 columns; ValueError naming what is
    wrong for anything else (a stranger's or a broken worker's bytes reach this)."""
    lay = layout(data)
    values = _unvarints(lay.values)
    cols = _columns(
        list(lay.columns), np.array(lay.quanta, dtype=np.float64), values, lay.samples, lay.delta_order
    )
    return lay.eval_id, cols


def _columns(
    names: list[str], quanta: npt.NDArray[np.float64], values: npt.NDArray[np.int64], n: int, order: int
) -> FloatColumns:
    if len(set(names)) != len(names) or any(c not in QUANTA for c in names):
        raise ValueError(f"legfarm.PackedTrajectory: unknown or repeated columns {names}")
    if len(quanta) != len(names) or not (np.isfinite(quanta).all() and (quanta > 0).all()):
        raise ValueError("legfarm.PackedTrajectory: not one positive quantum per column")
    if order > 8:
        raise ValueError(f"legfarm.PackedTrajectory: differences of order {order}")
    if len(values) != len(names) * n:
        raise ValueError(
            f"legfarm.PackedTrajectory: {len(values)} values for {len(names)} columns of {n} samples"
        )
    ints = values.reshape(len(names), n)
    for _ in range(order):
        ints = np.cumsum(ints, axis=1)
    with np.errstate(over="ignore", invalid="ignore"):  # a stranger's huge quantum: not finite, refused
        floats = (ints * quanta[:, None]).astype(np.float32)
    return {c: floats[k] for k, c in enumerate(names)}


def packed_file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    f = descriptor_pb2.FieldDescriptorProto
    fd = descriptor_pb2.FileDescriptorProto(name="legfarm/packed_trajectory.proto", package="legfarm")
    fd.syntax = "proto3"
    msg = fd.message_type.add(name="PackedTrajectory")
    repeated = f.LABEL_REPEATED
    msg.field.add(name="eval_id", number=1, type=f.TYPE_UINT64)
    msg.field.add(name="samples", number=2, type=f.TYPE_UINT32)
    msg.field.add(name="delta_order", number=3, type=f.TYPE_UINT32)
    msg.field.add(name="columns", number=4, type=f.TYPE_STRING, label=repeated)
    msg.field.add(name="quantum", number=5, type=f.TYPE_DOUBLE, label=repeated)
    msg.field.add(name="values", number=6, type=f.TYPE_SINT64, label=repeated)
    return fd


# -- legfarm.Trajectory (float32 columns), formats 1 to 4 --------------------------------------------
def float_file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fd = descriptor_pb2.FileDescriptorProto(
        name="legfarm/trajectory.proto", package="legfarm", syntax="proto3"
    )
    msg = fd.message_type.add(name="Trajectory")
    msg.field.add(name="eval_id", number=1, type=descriptor_pb2.FieldDescriptorProto.TYPE_UINT64)
    for i, name in enumerate(ALL_TRAJECTORY_FIELDS, start=2):
        msg.field.add(
            name=name,
            number=i,
            type=descriptor_pb2.FieldDescriptorProto.TYPE_FLOAT,
            label=descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED,
        )
    return fd


def unpack_floats(data: bytes) -> tuple[int, FloatColumns]:
    """A legfarm.Trajectory of a format 1 to 4 record: its float32 columns (zero-copy)."""
    eval_id = 0
    cols: FloatColumns = {name: np.zeros(0, dtype=np.float32) for name in ALL_TRAJECTORY_FIELDS}
    for number, field in _fields(data):
        if isinstance(field, int):
            eval_id = field if number == 1 else eval_id
        elif 2 <= number < 2 + len(ALL_TRAJECTORY_FIELDS):
            cols[ALL_TRAJECTORY_FIELDS[number - 2]] = np.frombuffer(field, dtype="<f4")
    return eval_id, cols


def pack_floats(eval_id: int, columns: dict[str, npt.ArrayLike]) -> bytes:
    """A legfarm.Trajectory as formats 1 to 4 wrote it (tests of old records, the size benchmark)."""
    parts = [b"\x08" + _uvarint(eval_id)] if eval_id else []
    for number, name in enumerate(ALL_TRAJECTORY_FIELDS, start=2):
        if name in columns:
            col = np.asarray(columns[name], dtype="<f4")
            if len(col):
                parts.append(_length_delimited(number, col.tobytes()))
    return b"".join(parts)
