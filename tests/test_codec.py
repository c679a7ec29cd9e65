import msgpack
import pytest
from hypothesis import given
from strategies import BOUNDS, genomes

from farm.codec import decode_genome, encode_genome, genome_to_dict
from farm.genome import GeneBounds, GenomeError, instruction_genome


@given(genomes())
def test_encode_then_decode_is_identity(genome):
    data = encode_genome(genome)
    back = decode_genome(data, BOUNDS)
    assert back == genome
    assert back.values.tobytes() == genome.values.tobytes()


def test_encoding_is_compact():
    g = instruction_genome([(1, 0.5, 1.0, -2.0)] * 100)
    assert len(encode_genome(g)) <= 100 * 26 + 48  # 2 B joint + 3 x 8 B values a gene, small header


def _packed(**changes):
    d = genome_to_dict(instruction_genome([(0, 0.5, 1.0, 1.0)]))
    d.update(changes)
    return msgpack.packb(d)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"\xc1garbage", "not valid msgpack"),
        (msgpack.packb([1, 2]), "genome must be a map, got list"),
        (_packed(v=2), "genome version = 2 is not supported; this build reads version 1"),
        (_packed(kind="tree"), "genome kind = 'tree' is unknown; allowed: instructions, spline"),
        (_packed(values=b"\x00" * 7), "genome 'values' has 7 bytes; 1 instructions genes need 24"),
        (_packed(joints=b"\x00"), "not a multiple of 2"),
        (_packed(joints="zero"), "must be byte strings"),
        (_packed(joints=b"\x05\x00"), "joint = 5 is unknown"),
    ],
)
def test_malformed_genomes_are_rejected_with_a_reason(data, message):
    with pytest.raises(GenomeError, match=message.replace("(", r"\(")):
        decode_genome(data, BOUNDS)


def test_oversized_genome_rejected_before_values_are_read():
    small = GeneBounds(3, 3.0, (3.0, 3.0, 3.0), max_genes=10)
    data = msgpack.packb({"v": 1, "kind": "spline", "joints": b"\x00\x00" * 11, "values": b""})
    with pytest.raises(GenomeError, match="genome has 11 genes, more than the allowed maximum of 10"):
        decode_genome(data, small)


@pytest.mark.parametrize("length", [1, 5, 32, 33, 120])  # both of the range check's paths
@pytest.mark.parametrize(
    ("joint", "fits"),
    [(2**15 - 1, True), (-(2**15), True), (2**15, False), (-(2**15) - 1, False), (2**40, False)],
)
def test_a_joint_index_the_wire_format_cannot_hold_is_refused(length, joint, fits):
    """The wire's joints are int16: one index past it, anywhere in the genome, is an error, not a
    wrapped-round joint; one at its edge travels intact."""
    genes = [(0, 0.5, 1.0, 1.0)] * length
    genes[length // 2] = (joint, 0.5, 1.0, 1.0)
    g = instruction_genome(genes)
    if fits:
        back = decode_genome(encode_genome(g))
        assert back.joints.tolist() == g.joints.tolist()
    else:
        with pytest.raises(GenomeError, match="int16"):
            genome_to_dict(g)
