"""The compiled twins (farm/compiled.py) against their pure-Python originals: the same results to the
bit, and the same errors, on the inputs a run gives them and on the edges it rarely does."""

import copy
import dataclasses
import json
import math
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest

from farm import forces, genome, termination, wire
from farm.compiled import PURE_ENV, twins
from farm.config import FarmConfig
from farm.genome import COLUMNS, GeneBounds, GenomeKind, random_genome, spline_genome
from record import trajectory

ROOT = Path(__file__).resolve().parent.parent
CFG = FarmConfig()
BOUNDS, SIM = CFG.task.bounds, CFG.task.sim
TIMES = forces.step_times(SIM.dt, SIM.n_steps)

try:
    from farm import _forces, _genes, _wire
    from record import _packing
except ImportError:  # pragma: no cover - the build compiles them (setup.py); see the first test
    _forces = _genes = _packing = _wire = None  # type: ignore[assignment]

needs_build = pytest.mark.skipif(_forces is None, reason="the twins were not built")


def test_the_package_build_compiled_every_twin_and_it_runs():
    # where a C compiler is there, a twin left pure is a broken build (setup.py's extensions are
    # optional only so that a machine without one still installs)
    if os.environ.get(PURE_ENV):
        pytest.skip(f"{PURE_ENV} is set")
    if shutil.which((os.environ.get("CC") or "cc").split()[0]) is None:
        pytest.skip("no C compiler on this machine: the pure originals run")
    assert twins() == {
        "farm.forces.solve_time": "compiled",
        "farm.forces.spline_coefficients": "compiled",
        "farm.forces.spline_values": "compiled",
        "farm.genome.first_bad_gene": "compiled",
        "farm.wire.decoded_result": "compiled",
        "record.trajectory.layout_fields": "compiled",
        "record.trajectory.packed_values": "compiled",
        "record.trajectory.protobuf_fields": "compiled",
        "record.trajectory.varint_count": "compiled",
    }


def _edge_genomes() -> list:
    """Points where the originals do something: coincident times (spread apart), points on the fixed
    zeros' times, one point (a quadratic), none (a line), many, equal points, ties broken by value."""
    t_end = SIM.t_end
    cases = [
        [],
        [(0, 1.0, 2.0)],
        [(1, 0.0, 3.0), (1, t_end, -3.0)],
        [(2, 1.5, 1.0), (2, 1.5, -1.0), (2, 1.5, 0.5), (2, 1.5, 1.0)],
        [(0, 0.2, 1.0), (0, 0.2 + 1e-9, -1.0), (1, 2.0, 0.0), (2, t_end - 1e-6, 4.0)],
        [(j % 3, 0.001 * k, (-1.0) ** k * k) for j in range(3) for k in range(40)],
        [(0, 1.0, 1.0), (0, 1.0, 1.0), (0, 1.0, 1.0), (0, 1.0, 1.0), (0, 1.0, 1.0)],
    ]
    return [spline_genome(c) for c in cases]


def _random_genomes(n: int, seed: int) -> list:
    rng = np.random.default_rng(seed)
    return [random_genome(GenomeKind.SPLINE, BOUNDS, int(rng.integers(0, 25)), rng) for _ in range(n)]


@needs_build
@pytest.mark.parametrize("genome", _edge_genomes() + _random_genomes(400, 1))
def test_the_spline_force_table_is_the_originals_to_the_bit(genome):
    values = np.ascontiguousarray(genome.values)
    args = (genome.joints, values, BOUNDS.n_joints, SIM.t_end, SIM.dt)
    pure_t, pure_v = forces.spline_coefficients_numpy(*args)
    fast_t, fast_v = _forces.spline_coefficients(*args)
    assert fast_t.shape == pure_t.shape
    assert np.array_equal(fast_t, pure_t) and np.array_equal(fast_v, pure_v)
    queries = (TIMES[None, :] + (SIM.t_end + 1.0) * np.arange(BOUNDS.n_joints)[:, None]).ravel()
    seg, u = forces._solve_time(pure_t, queries)
    fast_seg, fast_u = _forces.solve_time(pure_t, queries, forces._LOOKUP_U)
    assert np.array_equal(fast_seg, seg) and np.array_equal(fast_u, u)
    pure = forces.spline_values_numpy(pure_v, seg, u, TIMES, SIM.t_end, BOUNDS.n_joints)
    fast = _forces.spline_values(pure_v, seg, u, TIMES, SIM.t_end, BOUNDS.n_joints)
    assert np.array_equal(fast, pure)
    assert np.array_equal(np.signbit(fast), np.signbit(pure))  # the zeros' signs too


@needs_build
@pytest.mark.parametrize("seed", range(30))
def test_the_time_solve_is_the_originals_on_any_table_numpy_might_search(seed):
    """Cubic segments that are not quite monotone (rounding, or a stranger's numbers), keys in any
    order, some on the table's knots: NumPy's binary search carries its bounds from key to key, and
    the twin must find the same index where the table is out of order."""
    rng = np.random.default_rng(seed)
    segments = int(rng.integers(1, 30))
    coef = rng.normal(0.0, 1.0, (segments, 4)) * [1.0, 1.0, 0.3, 0.1]
    coef[:, 0] = np.sort(rng.uniform(0, segments, segments)) if seed % 2 else np.arange(segments)
    keys = rng.uniform(-1.0, segments + 1.0, int(rng.integers(1, 3000)))
    if seed % 3 == 0:
        keys = np.sort(keys)
    keys[: len(keys) // 10] = coef[rng.integers(0, segments, len(keys) // 10), 0]
    seg, u = forces._solve_time(coef, keys)
    fast_seg, fast_u = _forces.solve_time(np.ascontiguousarray(coef), keys, forces._LOOKUP_U)
    assert np.array_equal(fast_seg, seg)
    assert np.array_equal(fast_u, u, equal_nan=True)


def _columns(rng: np.random.Generator, n: int, ncols: int) -> np.ndarray:
    # smooth signals (small third differences, one-byte varints) with jumps (long ones) and ties
    walk = np.cumsum(np.cumsum(rng.normal(0, 1e-5, (ncols, n)), axis=1), axis=1)
    walk[:, n // 3 :] += rng.choice([0.0, 0.5, -2.0, 1e3], size=(ncols, 1))
    return walk


@needs_build
@pytest.mark.parametrize("seed", range(40))
def test_packed_trajectories_are_the_originals_bytes(seed):
    rng = np.random.default_rng(seed)
    n, ncols = int(rng.integers(1, 2000)), int(rng.integers(1, 12))
    rows = _columns(rng, n, ncols)
    quanta = rng.choice([1e-6, 1e-4, 1.0], size=ncols)
    for order in (0, 1, 3, 5):
        assert _packing.packed_values(rows, quanta, order) == trajectory.packed_values_numpy(
            rows, quanta, order
        )


@needs_build
def test_ties_round_to_even_and_the_edges_of_a_column_as_the_original():
    q = np.array([1.0, 1e-6])
    ties = np.array(
        [[0.5, 1.5, 2.5, -0.5, -1.5, -2.5, -0.0, 0.0, 2.0**52 - 0.5, -(2.0**52) + 0.5, 2.0**53 - 1]] * 2
    )
    ties[1] *= 1e-6
    for order in (0, 3):
        assert _packing.packed_values(ties, q, order) == trajectory.packed_values_numpy(ties, q, order)
    assert _packing.packed_values(np.zeros((0, 0)), np.zeros(0), 3) == trajectory.packed_values_numpy(
        np.zeros((0, 0)), np.zeros(0), 3
    )
    assert _packing.packed_values(np.zeros((2, 0)), q, 3) == b""


@needs_build
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 2.0**53, -(2.0**60)])
def test_a_value_the_original_refuses_is_refused_with_its_words(bad):
    rows = np.zeros((3, 50))
    rows[1, 17] = bad
    q = np.ones(3)
    with pytest.raises(ValueError) as pure:
        trajectory.packed_values_numpy(rows, q, 3)
    with pytest.raises(ValueError) as fast:
        _packing.packed_values(rows, q, 3)
    assert str(fast.value) == str(pure.value)


def _outcome(f, data):
    """What ``f`` gives for ``data``: its fields (a field's bytes as bytes) or its error's words."""
    try:
        got = f(data)
    except ValueError as exc:
        return ("ValueError", str(exc))
    if isinstance(got, int):
        return got
    return [(n, v if isinstance(v, int) else bytes(v)) for n, v in got]


def _messages(seed: int) -> list[bytes]:
    """Trajectories as workers pack them, each cut at random points and with random bytes changed,
    and random bytes: every way a message can be broken that the recorder may be sent."""
    rng = np.random.default_rng(seed)
    names = list(trajectory.TRAJECTORY_FIELDS)[: int(rng.integers(1, 11))]
    n = int(rng.integers(1, 300))
    whole = trajectory.pack(int(rng.integers(0, 2**40)), {c: _columns(rng, n, 1)[0] for c in names})
    out = [whole, b"", bytes(rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8))]
    for _ in range(20):
        out.append(whole[: int(rng.integers(0, len(whole)))])
        flipped = bytearray(whole)
        for i in rng.integers(0, len(whole), int(rng.integers(1, 4))):
            flipped[i] = int(rng.integers(0, 256))
        out.append(bytes(flipped))
    return out


# varints at the edges: 10 bytes (the most), 11, past 64 bits in the tenth byte, each wire type, a
# length past the end, a fixed field cut off at the end, a key alone
_EDGE_MESSAGES = [
    b"\x08" + b"\xff" * 9 + b"\x01",
    b"\x08" + b"\xff" * 9 + b"\x7f",
    b"\x08" + b"\xff" * 9 + b"\x02",
    b"\x08" + b"\xff" * 9 + b"\x81\x01",
    b"\x08" + b"\xff" * 10 + b"\x01",
    b"\xff" * 9 + b"\x7f\x00",
    b"\x32" + b"\xff" * 9 + b"\x01" + b"abc",
    b"\x32\x03ab",
    b"\x32\x00\x32\x02ab",
    b"\x09" + b"\x00" * 8 + b"\x10\x05",
    b"\x09\x00\x00",
    b"\x0d\x00\x00\x00\x00\x18\x02",
    b"\x0d\x00",
    b"\x0b\x00",
    b"\x0c",
    b"\x0e",
    b"\x0f",
    b"\x08",
    b"\x80",
]


@needs_build
@pytest.mark.parametrize("seed", range(30))
def test_a_trajectorys_fields_are_the_originals_broken_or_whole(seed):
    for data in _messages(seed):
        assert _outcome(_packing.protobuf_fields, data) == _outcome(trajectory.protobuf_fields_python, data)


@needs_build
@pytest.mark.parametrize("data", _EDGE_MESSAGES)
def test_the_fields_of_a_message_at_a_varints_edges_are_the_originals(data):
    assert _outcome(_packing.protobuf_fields, data) == _outcome(trajectory.protobuf_fields_python, data)
    assert _outcome(_packing.protobuf_fields, memoryview(data)) == _outcome(
        trajectory.protobuf_fields_python, data
    )


def _layout_outcome(f, data):
    """What ``f`` makes of a trajectory message: its fields (quanta as their bits, NaN too) or its
    error's words."""
    try:
        eval_id, names, samples, order, quanta, values = f(data)
    except ValueError as exc:
        return ("ValueError", str(exc))
    return eval_id, names, samples, order, [struct.pack("<d", q) for q in quanta], bytes(values)


def _field(number: int, payload: bytes) -> bytes:
    return trajectory._uvarint(number << 3 | 2) + trajectory._uvarint(len(payload)) + payload


# messages that read but are no trajectory, or read wrongly: two pieces of values (the first empty:
# allowed), quanta that are no doubles (and NaN ones), names not UTF-8, values of 10 and 11 bytes,
# an eval id and a key past 2^63, a field read wrongly before one that cannot be read at all
_LAYOUT_MESSAGES = [
    b"\x08\x07\x10\x02" + _field(4, b"t") + _field(6, b"") + _field(6, b"\x01\x02"),
    b"\x10\x01" + _field(4, b"t") + _field(6, b"\x01") + _field(6, b"\x02"),
    b"\x10\x01" + _field(4, b"t") + _field(5, b"\x00" * 7) + _field(6, b"\x01"),
    b"\x10\x01"
    + _field(4, b"t")
    + _field(5, struct.pack("<d", float("nan")) + b"\xff" * 8)
    + _field(6, b"\x01"),
    b"\x10\x01" + _field(4, b"\xff\xfeq") + _field(6, b"\x01"),
    b"\x10\x01" + _field(4, b"t") + _field(6, b"\xff" * 9 + b"\x01"),
    b"\x10\x01" + _field(4, b"t") + _field(6, b"\xff" * 10 + b"\x01"),
    b"\x10\x01" + _field(4, b"t") + _field(6, b"\x81" * 8 + b"\x01" + b"\x00" * 7),
    b"\x08" + b"\xff" * 9 + b"\x01" + b"\x10\x00",
    b"\xf8" + b"\xff" * 8 + b"\x01" + b"\x05\x10\x00",
    b"\x10\x01" + _field(5, b"\x00" * 7) + b"\x32\x09",
    b"\x10\x02" + _field(4, b"t") + _field(6, b"\x01" * 15 + b"\x80"),
    b"\x12\x01a\x10\x01\x18\x03" + _field(4, b"t") + _field(6, b"\x05"),
    # keys and values padded out to ten bytes (protobuf allows it): field 2, field 3's order 60
    b"\x90" + b"\x80" * 8 + b"\x00\x01" + _field(4, b"t") + _field(6, b"\x05"),
    b"\x10\x01" + _field(4, b"t") + _field(6, b"\x05") + b"\x98" + b"\x80" * 8 + b"\x00\x3c",
    b"\x10\x01" + _field(4, b"t") + b"\xb2" + b"\x80" * 8 + b"\x00" + b"\x81" + b"\x80" * 8 + b"\x00\x05",
]


@needs_build
@pytest.mark.parametrize("seed", range(30))
def test_a_trajectorys_layout_is_the_originals_broken_or_whole(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 800))
    smooth = trajectory.pack(seed + 1, {c: _columns(rng, n, 1)[0] for c in trajectory.TRAJECTORY_FIELDS})
    for data in [smooth, smooth[:-1], smooth + b"\x00", *_messages(seed)]:
        assert _layout_outcome(_packing.layout_fields, data) == _layout_outcome(
            trajectory.layout_fields_python, data
        )


@needs_build
@pytest.mark.parametrize("data", _EDGE_MESSAGES + _LAYOUT_MESSAGES)
def test_a_layout_at_the_edges_of_a_message_is_the_originals(data):
    want = _layout_outcome(trajectory.layout_fields_python, data)
    assert _layout_outcome(_packing.layout_fields, data) == want
    assert _layout_outcome(_packing.layout_fields, memoryview(data)) == want


@needs_build
@pytest.mark.parametrize("seed", range(20))
def test_the_varints_counted_are_the_originals(seed):
    rng = np.random.default_rng(seed)
    cases = [b"", b"\x00", b"\x80", b"\xff" * 9 + b"\x01", b"\xff" * 10 + b"\x01", b"\xff" * 9]
    for _ in range(200):  # bytes whose high bit is set more or less often: runs of every length
        p = rng.choice([0.1, 0.5, 0.8, 0.9, 0.97])
        n = int(rng.integers(0, 80))
        high = rng.random(n) < p
        cases.append(bytes((rng.integers(0, 128, n) | (high * 0x80)).astype(np.uint8)))
    for data in cases:
        assert _packing.varint_count(data) == trajectory.varint_count_numpy(data)
        assert _packing.varint_count(memoryview(data)) == trajectory.varint_count_numpy(memoryview(data))


def _gene_tables(seed: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """(joints, values, lo, hi): genomes of every kind within their bounds, and the same broken in
    one to three places (an unknown joint, NaN, infinities, a value just past a bound, -0.0 on a
    bound of 0), on bounds with a joint whose force range is [0, 0] (a gait's parameter)."""
    rng = np.random.default_rng(seed)
    bounds = GeneBounds(n_joints=4, t_end=3.0, max_force=(2.0, 0.0, 5.0, 1.0))
    out = []
    for kind in (GenomeKind.INSTRUCTIONS, GenomeKind.SPLINE, GenomeKind.GAIT):
        lo, hi = bounds.lower_upper(kind)
        for _ in range(20):
            n = int(rng.integers(0, 30))
            joints = rng.integers(0, bounds.n_joints, n).astype(np.int64)
            values = rng.uniform(lo[joints], hi[joints]).reshape(n, len(COLUMNS[kind]))
            out.append((joints.copy(), values.copy(), lo, hi))
            for _ in range(int(rng.integers(1, 4))):
                if not n:
                    break
                i, c = int(rng.integers(0, n)), int(rng.integers(0, values.shape[1]))
                broken = rng.choice(6)
                if broken == 0:
                    joints[i] = rng.choice([-1, bounds.n_joints, 2**40])
                else:
                    values[i, c] = [
                        np.nan,
                        np.inf,
                        -np.inf,
                        np.nextafter(hi[joints[i] % 4, c], np.inf),
                        np.nextafter(lo[joints[i] % 4, c], -np.inf),
                    ][broken - 1]
                out.append((joints.copy(), values.copy(), lo, hi))
    on_edge = np.array([[0.0, -0.0], [3.0, 0.0]])  # joint 1's force range is [0, 0]: -0.0 is in it
    out.append((np.array([1, 1], dtype=np.int64), on_edge, *bounds.lower_upper(GenomeKind.SPLINE)))
    return out


@needs_build
@pytest.mark.parametrize("seed", range(10))
def test_a_genomes_first_bad_gene_is_the_originals(seed):
    for joints, values, lo, hi in _gene_tables(seed):
        assert _genes.first_bad_gene(joints, values, lo, hi) == genome.first_bad_gene_numpy(
            joints, values, lo, hi
        )
        # a view with strides of its own (a column's slice), as an optimiser may hand over
        wide = np.repeat(values, 2, axis=1)[:, ::2]
        assert _genes.first_bad_gene(joints, wide, lo, hi) == genome.first_bad_gene_numpy(
            joints, wide, lo, hi
        )


@pytest.mark.parametrize("pure", [False, True])
def test_a_genome_of_other_dtypes_is_validated_as_one_of_int64_and_float64(pure, monkeypatch):
    """Genome(...) built by hand may hold int32 joints and float32 or big-endian values: validate
    decides on them as on their exact int64 and float64 copies, compiled or not."""
    from farm.genome import Genome, GenomeError, validate

    if pure:
        monkeypatch.setattr(genome, "first_bad_gene", genome.first_bad_gene_numpy)
    ok = np.array([[0.5, 1.0], [1.0, -2.0]])
    bad = np.array([[0.5, 1.0], [1.0, -9.0]])
    for values in (ok, bad):
        for j, v in [
            (np.array([0, 1], dtype=np.int32), values.astype(np.float32)),
            (np.array([0, 1], dtype=np.int64), values.astype(">f8")),
        ]:
            g = Genome(GenomeKind.SPLINE, j, v)
            if values is ok:
                assert validate(g, BOUNDS) is g
            else:
                with pytest.raises(GenomeError, match=r"control point 1: value = -9\.0 is outside"):
                    validate(g, BOUNDS)


@needs_build
def test_a_genome_that_does_not_fit_its_bounds_shape_is_refused_by_both():
    lo, hi = np.zeros((3, 2)), np.ones((3, 2))
    for joints, values in [
        (np.zeros(2, dtype=np.int64), np.zeros((3, 2))),
        (np.zeros(2, dtype=np.int64), np.zeros((2, 3))),
    ]:
        with pytest.raises(ValueError):
            genome.first_bad_gene_numpy(joints, values, lo, hi)
        with pytest.raises(ValueError):
            _genes.first_bad_gene(joints, values, lo, hi)


_ODD_VALUES = [
    True, False, None, 0, 1, -1, 720, 721, 2**31, 2**63, 2**64 - 1, 0.0, -0.0, 1e6, 1.5, -1.5,
    math.nan, math.inf, -math.inf, "complete", "channel", "bound", "x", "", b"", b"\x00" * 4,
    b"\x00" * 7, b"\x00" * 8, b"\x00" * 16, b"\x00" * 32, [], {}, [1.0],
]  # fmt: skip


def _result_items(seed: int) -> list[tuple[list, int | None, int | None, bool]]:
    """(a result's list as it comes off the wire, n_steps, check_every, signed): results of runs a
    worker makes (complete, cut by the channel with its records, cut by the bound, a walk's signed
    score), and the same with one to three fields or profile entries swapped for odd values."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(60):
        n, every = int(rng.choice([720, 30])), int(rng.choice([0, 10]))
        how = rng.choice(["complete", "channel", "bound", "walk"])
        errors = rng.exponential(1e-4, n) * rng.uniform(0.5, 3.0, n).cumprod() ** 0.1
        width, bound, cut, signed = math.inf, math.inf, termination.Cut.COMPLETE, how == "walk"
        if how == "channel" and every:
            width = float(np.sqrt(errors[every - 1 :: every]).max()) * rng.uniform(0.5, 0.99)
            exits = np.flatnonzero(np.sqrt(errors[every - 1 :: every]) > width)
            errors, cut = errors[: (exits[0] + 1) * every], termination.Cut.CHANNEL
        elif how == "bound":
            bound = float(errors.sum()) * rng.uniform(0.3, 0.9)
            over = int(np.searchsorted(errors.cumsum(), bound, "right"))
            errors, cut = errors[: over + 1], termination.Cut.BOUND
        profile = termination.profile_of(errors, n, cut, width, bound, 0 if signed else every)
        if signed:
            profile = dataclasses.replace(profile, error=float(rng.normal()))
        digest = bytes(rng.integers(0, 256, 32, dtype=np.uint8)) if rng.random() < 0.7 else b""
        r = wire.WireResult(int(rng.integers(0, 2**40)), int(rng.integers(0, 4)), profile,
                            float(rng.uniform(0, 2)), None, None, bytes(16), "", digest)  # fmt: skip
        item = msgpack.unpackb(msgpack.packb(wire.result_to_list(r), use_bin_type=True), raw=False)
        check = None if rng.random() < 0.2 else (0 if signed else every)
        out.append((item, None if rng.random() < 0.1 else n, check, signed))
        for _ in range(3):
            broken = copy.deepcopy(item)
            for _ in range(int(rng.integers(1, 4))):
                at = broken[2] if isinstance(broken[2], dict) and rng.random() < 0.6 else broken
                keys = list(at) if isinstance(at, dict) else list(range(len(at)))
                if not keys:
                    break
                key = keys[int(rng.integers(0, len(keys)))]
                odd = _ODD_VALUES[int(rng.integers(0, len(_ODD_VALUES)))]
                if isinstance(at, dict) and rng.random() < 0.15:
                    del at[key]
                else:
                    at[key] = copy.deepcopy(odd)
            out.append((broken, None if rng.random() < 0.1 else n, check, signed))
    return out


@needs_build
@pytest.mark.parametrize("seed", range(12))
def test_a_decoded_result_is_the_originals_or_left_to_it(seed):
    """The twin answers as the original, or answers None and leaves the case to it: it never takes
    what the original refuses, and it takes every result a worker sends as it is (not a stub)."""
    taken = 0
    for item, n_steps, check_every, signed in _result_items(seed):
        want = wire.decoded_result_python(item, n_steps, check_every, "linux", signed)
        got = _wire.decoded_result(item, n_steps, check_every, "linux", signed)
        if want is None:
            assert got is None, item
        elif got is not None:
            assert got == want and repr(got) == repr(want), item  # repr: -0.0 against 0.0 too
            taken += 1
    whole = [x for x in _result_items(seed)[::4]]  # the unbroken ones
    assert all(_wire.decoded_result(i, n, c, "linux", s) is not None for i, n, c, s in whole)
    assert taken >= len(whole)


def _edge_results() -> list[list]:
    """A complete result with one field at the edge of its range, on either side."""
    complete = termination.Cut.COMPLETE
    profile = termination.ErrorProfile(720, 720, 0.25, complete, math.inf, math.inf, (), (), ())
    r = wire.WireResult(7, 0, profile, 0.5, None, None, bytes(16), "", bytes(32))
    base = msgpack.unpackb(msgpack.packb(wire.result_to_list(r), use_bin_type=True), raw=False)
    edges = [(0, 2**63 - 1), (0, 2**63), (0, -1), (1, 1_000_000), (1, 1_000_001), (1, True)]
    edges += [(3, 1e6), (3, math.nextafter(1e6, math.inf)), (3, -0.0), (3, -1e-300), (3, 5)]
    edges += [(6, bytes(15)), (6, bytearray(16)), (7, bytes(31)), (7, bytes(33)), (4, "refused")]
    out = []
    for at, value in edges:
        item = copy.deepcopy(base)
        item[at] = value
        out.append(item)
    profile_edges = [("error", -1e-300), ("error", -0.0), ("width", 0.0), ("bound", -0.0), ("n", 2**31)]
    profile_edges += [("steps", 0), ("cut", "COMPLETE"), ("k", b"\x00" * 4), ("e", b"\x00" * 8 * 721)]
    for key, value in profile_edges:
        item = copy.deepcopy(base)
        item[2][key] = value
        out.append(item)
    return out


@needs_build
@pytest.mark.parametrize("item", _edge_results())
@pytest.mark.parametrize("signed", [False, True])
def test_a_result_at_the_edges_of_its_ranges_is_the_originals_or_left_to_it(item, signed):
    want = wire.decoded_result_python(item, 720, None, "", signed)
    got = _wire.decoded_result(item, 720, None, "", signed)
    assert got is None if want is None else got is None or repr(got) == repr(want)
    whole = item[2]["error"] == 0.25 and item[2]["cut"] == "complete"
    if want is not None and type(item[3]) is float and whole:
        assert got is not None  # a result a worker sends: taken


@needs_build
def test_a_work_request_decodes_to_the_same_results_and_refusals_with_the_twin_or_without(monkeypatch):
    items = _result_items(99)
    request = {"run": "r", "worker": "w", "want": 2, "buffered": 0, "platform": "linux"}
    data = wire.pack_message(request | {"results": [i for i, *_ in items[:64]]})
    with_twin = wire.decode_work_request(data, 720, 10)
    monkeypatch.setattr(wire, "decoded_result", wire.decoded_result_python)
    assert wire.decode_work_request(data, 720, 10) == with_twin
    assert with_twin[0].results and with_twin[1]  # some taken, some refused with the original's words


def test_the_decoding_twin_is_used_whichever_module_is_imported_first():
    """farm.wire imports farm._wire, which reads farm.wire at its first call: imported first, the twin
    must not leave farm.wire with a half-made module taken for one that was not built."""
    if os.environ.get(PURE_ENV) or _wire is None:
        pytest.skip("the twins are not in use here")
    code = (
        "import farm._wire, farm.wire, farm.compiled, msgpack, math\n"
        "from farm.termination import Cut, ErrorProfile\n"
        "p = ErrorProfile(720, 720, 0.25, Cut.COMPLETE, math.inf, math.inf, (), (), ())\n"
        "r = farm.wire.WireResult(7, 0, p, 0.5, None, None, bytes(16), '', b'')\n"
        "item = msgpack.unpackb(msgpack.packb(farm.wire.result_to_list(r)), raw=False)\n"
        "took = farm.wire.decoded_result(item, 720, 0, '', False)\n"
        "print(farm.compiled.twins()['farm.wire.decoded_result'], took == r)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.split() == ["compiled", "True"], out.stderr


EVALUATE = """
import hashlib, json, sys
import numpy as np
from farm.compiled import twins
from farm.config import FarmConfig, load_config
from farm.genome import GenomeKind, random_genome
from farm.task import PhysicsEngine
from farm.wire import WireTrajectory
from record.schemas import encode_wire_trajectory
from sim import evaluate
task = load_config(sys.argv[1]).task
rng = np.random.default_rng(3)
out = {"twins": sorted(set(twins().values()))}
for engine in (PhysicsEngine.PYBULLET, PhysicsEngine.MUJOCO):
    t = task.with_engine(engine)
    for i in range(4):
        g = random_genome(GenomeKind.SPLINE, t.bounds, 8 + 4 * i, rng)
        r = evaluate(t, g, record=True, check=False)
        packed = encode_wire_trajectory(i + 1, WireTrajectory.of(r.trajectory))
        out[f"{engine.value}-{i}"] = [r.fitness.hex(), r.steps, hashlib.sha256(packed).hexdigest()]
print(json.dumps(out))
"""


def test_a_run_with_the_twins_simulates_and_records_what_the_originals_do():
    """Through the real engines: the same genomes evaluated by a process with the twins and by one
    with the originals give the same fitness (to the bit) and the same packed trajectory bytes."""
    config = str(ROOT / "configs" / "demo.toml")

    def run(pure: bool) -> dict:
        env = {k: v for k, v in os.environ.items() if k != PURE_ENV} | ({PURE_ENV: "1"} if pure else {})
        done = subprocess.run(
            [sys.executable, "-c", EVALUATE, config],
            capture_output=True,
            text=True,
            env=env,
            cwd=ROOT,
            check=True,
        )
        return json.loads(done.stdout.strip().splitlines()[-1])

    pure, fast = run(True), run(False)
    assert pure.pop("twins") == ["pure"]
    assert fast.pop("twins") == (["compiled"] if _forces is not None else ["pure (not built)"])
    assert fast == pure
    assert len(pure) == 8
