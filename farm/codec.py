"""Compact, versioned msgpack encoding of genomes (they travel on the bus).

Layout: a msgpack map ``{"v": 1, "kind": "instructions" | "spline", "joints": <int16 LE bytes>,
"values": <float64 LE bytes, row-major>}``. Raw little-endian arrays keep a gene at 2 + 8k bytes and
make decoding a zero-copy ``frombuffer``; float64 keeps the encoding lossless, so encode-then-decode is
the identity bit for bit.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np
import numpy.typing as npt

from farm.genome import COLUMNS, GeneBounds, Genome, GenomeError, GenomeKind, validate

GENOME_VERSION = 1
_JOINT_DTYPE = np.dtype("<i2")
_VALUE_DTYPE = np.dtype("<f8")


def _joints_fit(joints: npt.NDArray[np.int64]) -> bool:
    """Every joint index fits int16. numpy's min and max cost 1.5 us at any length; Python's, on a
    list, less up to some 50 genes (a dispatch's genome is mostly shorter)."""
    if len(joints) <= 32:
        small = joints.tolist()
        return not small or (min(small) >= -(2**15) and max(small) < 2**15)
    return bool(joints.min() >= -(2**15) and joints.max() < 2**15)


def genome_to_dict(genome: Genome) -> dict[str, Any]:
    if not _joints_fit(genome.joints):
        raise GenomeError("joint index does not fit the wire format's int16")
    return {
        "v": GENOME_VERSION,
        "kind": genome.kind.value,
        "joints": genome.joints.astype(_JOINT_DTYPE).tobytes(),
        "values": np.ascontiguousarray(genome.values, dtype=_VALUE_DTYPE).tobytes(),
    }


def genome_from_dict(obj: object, bounds: GeneBounds | None = None) -> Genome:
    """Decode and, if ``bounds`` is given, validate. Raises :class:`GenomeError` on anything malformed."""
    if not isinstance(obj, dict):
        raise GenomeError(f"genome must be a map, got {type(obj).__name__}")
    version = obj.get("v")
    if version != GENOME_VERSION:
        raise GenomeError(
            f"genome version = {version!r} is not supported; this build reads version {GENOME_VERSION}"
        )
    try:
        kind = GenomeKind(str(obj.get("kind")))
    except ValueError:
        allowed = ", ".join(k.value for k in GenomeKind)
        raise GenomeError(f"genome kind = {obj.get('kind')!r} is unknown; allowed: {allowed}") from None
    joints_raw, values_raw = obj.get("joints"), obj.get("values")
    if not isinstance(joints_raw, bytes) or not isinstance(values_raw, bytes):
        raise GenomeError("genome fields 'joints' and 'values' must be byte strings")
    k = len(COLUMNS[kind])
    if len(joints_raw) % _JOINT_DTYPE.itemsize:
        raise GenomeError(
            f"genome 'joints' has {len(joints_raw)} bytes, not a multiple of {_JOINT_DTYPE.itemsize}"
        )
    n = len(joints_raw) // _JOINT_DTYPE.itemsize
    if bounds is not None and n > bounds.max_genes:
        # Checked before allocating anything for the values: a hostile length costs nothing.
        raise GenomeError(f"genome has {n} genes, more than the allowed maximum of {bounds.max_genes}")
    if len(values_raw) != n * k * _VALUE_DTYPE.itemsize:
        need = n * k * _VALUE_DTYPE.itemsize
        raise GenomeError(f"genome 'values' has {len(values_raw)} bytes; {n} {kind.value} genes need {need}")
    joints = np.frombuffer(joints_raw, dtype=_JOINT_DTYPE).astype(np.int64)
    joints.flags.writeable = False
    # read-only, a view of the message's bytes: no copy (Genome.from_arrays would make one)
    values = np.frombuffer(values_raw, dtype=_VALUE_DTYPE).reshape(n, k)
    if not _VALUE_DTYPE.isnative:  # a big-endian host: native floats, as the rest of the code expects
        values = values.astype(np.float64)
        values.flags.writeable = False
    genome = Genome(kind, joints, values)
    return validate(genome, bounds) if bounds is not None else genome


def genome_to_json(genome: Genome) -> dict[str, Any]:
    """The readable form used in the MCAP log: {kind, joints: [...], columns: k, values: [...]}, the
    gene table flattened row by row (viewers refuse arrays of arrays); lossless, as JSON numbers are
    written with Python's shortest round-trip repr."""
    values = genome.values  # (genes, columns): Genome checks the shape against its kind
    return {
        "kind": genome.kind._value_,  # without the enum's descriptor: once a record message
        "joints": genome.joints.tolist(),
        "columns": values.shape[1],
        "values": values.ravel().tolist(),
    }


def genome_from_json(obj: Any, bounds: GeneBounds | None = None) -> Genome:
    """Both forms: the flat one, and format 1 to 3 files' list of rows."""
    if (
        not isinstance(obj, dict)
        or not isinstance(obj.get("joints"), list)
        or not isinstance(obj.get("values"), list)
    ):
        raise GenomeError("genome must be a map with 'kind', 'joints' and 'values' lists")
    try:
        kind = GenomeKind(str(obj.get("kind")))
        genome = Genome.from_arrays(kind, obj["joints"], obj["values"])
    except (ValueError, TypeError) as exc:
        raise GenomeError(f"genome cannot be read: {exc}") from None
    return validate(genome, bounds) if bounds is not None else genome


def genome_rows(obj: dict[str, Any]) -> list[list[float]]:
    """The gene rows of a recorded genome, either form."""
    values = obj["values"]
    if values and isinstance(values[0], list):
        return [list(map(float, row)) for row in values]
    k = int(obj.get("columns") or len(COLUMNS[GenomeKind(str(obj["kind"]))]))
    return [list(map(float, values[i : i + k])) for i in range(0, len(values), k)]


def encode_genome(genome: Genome) -> bytes:
    return msgpack.packb(genome_to_dict(genome), use_bin_type=True)


def decode_genome(data: bytes, bounds: GeneBounds | None = None) -> Genome:
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as exc:
        raise GenomeError(f"genome is not valid msgpack: {exc}") from None
    return genome_from_dict(obj, bounds)
