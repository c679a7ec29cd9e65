"""/evaluation and /tournament made from compact items (record/messages.py): the file a recorder
writes from the feed holds the same bytes as the file the coordinator writes itself, and an item
that does not make its message costs only itself."""

import itertools
import json

import jsonschema
import msgpack
import numpy as np
import pytest
import zenoh
from farmkit import farm_run_heard_by, small_config

from coordinator.listener import RecordListener
from farm.bus import Keys, session_config
from farm.codec import genome_from_json, genome_to_json
from farm.genome import Genome, GenomeKind
from record.feed import JSON_TOPICS, FeedOut
from record.messages import EVALUATION_FIELDS, ItemError, evaluation_message, tournament_message
from record.reader import iter_messages
from record.recorder import Recorder
from record.schemas import JSON_SCHEMAS
from record.writer import McapOut

TOPICS = ("/evaluation", "/tournament")


def _counting_clock():
    """A clock both listeners read alike: the n-th call gives n, whichever listener makes it."""
    ticks = itertools.count(1_700_000_000)
    return lambda: float(next(ticks))


def _apply_feed(feed: FeedOut, path, cfg) -> Recorder:
    """What `farm recorder` does with the feed's batches, without the bus: each one applied in turn."""
    session = zenoh.open(session_config("peer", listen=["tcp/127.0.0.1:0"]))
    try:
        rec = Recorder(session, Keys())
        rec.out = McapOut(path, cfg, {"run": {}, "config": {}})
        for seq, packed, _, _ in list(feed._batches):
            rec._apply_batch(seq, packed)
        rec.out.close(None)
    finally:
        session.close()
    return rec


def test_the_feed_and_the_coordinator_write_the_same_messages_of_a_real_run(tmp_path):
    """A real run (coordinator, two worker processes, Zenoh, PyBullet) with two listeners on the same
    events: one writes the file, one feeds a recorder. /evaluation and /tournament come out as the
    same bytes at the same times; every kind of evaluation is among them."""
    cfg = small_config(60)
    inline_path, fed_path = tmp_path / "inline.mcap", tmp_path / "fed.mcap"
    feeds: list[FeedOut] = []

    def listeners(run) -> list[RecordListener]:
        run_id = run.coordinator.run_id
        inline = RecordListener(inline_path, cfg, run_id, clock=_counting_clock())
        feeds.append(FeedOut(run_id, inline.metadata, "fed.mcap", "zstd", 10**9))
        return [inline, RecordListener(None, cfg, run_id, clock=_counting_clock(), out=feeds[0])]

    summary = farm_run_heard_by(cfg, listeners, tmp_path / "run")
    feed = feeds[0]
    rec = _apply_feed(feed, fed_path, cfg)
    assert rec.bad_items == 0 and rec.evaluations == summary.engine.stats.results > 0
    for topic in TOPICS:
        ours = [(t, data) for _, t, data in iter_messages(inline_path, [topic])]
        theirs = [(t, data) for _, t, data in iter_messages(fed_path, [topic])]
        assert ours == theirs and ours, topic
    evaluations = [json.loads(d) for _, _, d in iter_messages(fed_path, ["/evaluation"])]
    validator = jsonschema.Draft202012Validator(JSON_SCHEMAS["legfarm.Evaluation"])
    for e in evaluations:
        validator.validate(e)
    kinds = {(e["cached"], e["terminated"], "checked" in e, "bound" in e) for e in evaluations}
    assert {c for c, *_ in kinds} == {True, False}, "cached and simulated evaluations both"
    assert {t for _, t, *_ in kinds} == {True, False}, "cut and complete runs both"
    assert any(checked for *_, checked, _ in kinds), "a verified result"
    assert all("platform" in e for e in evaluations if not e["cached"])


def _item(**changes) -> list:
    genome = Genome.from_arrays(GenomeKind.INSTRUCTIONS, [0, 2], [[0.1, 0.2, -3.5], [1 / 3, 0.5, 7.25]])
    base = {
        "eval_id": 7, "individual": 3, "attempt": 1, "worker": "w-1", "fitness": 0.25, "error": 0.25,
        "full_run": False, "cut": "channel", "steps": 120, "channel_width": 0.05, "wall_time": 0.01,
        "dispatched_at": 10.0, "received_at": 10.5, "cached_from": None, "genome_kind": "instructions",
        "genome_joints": genome.joints.astype("<i8").tobytes(), "genome_columns": 3,
        "genome_values": genome.values.astype("<f8").tobytes(), "bound": None, "terminated_at": 0.12,
        "records_k": (4, 9), "records_d2": (0.001, 0.004), "records_e": (0.01, 0.2), "platform": "",
        "checked": None, "verified_by": "",
    }  # fmt: skip
    base.update(changes)
    return [base[name] for name in EVALUATION_FIELDS]


def test_an_evaluation_message_keeps_its_genome_bit_for_bit_and_its_optional_fields_apply():
    message = evaluation_message(_item())
    genome = genome_from_json(message["genome"])
    assert genome.values.tobytes() == np.array([[0.1, 0.2, -3.5], [1 / 3, 0.5, 7.25]]).tobytes()
    assert message["genome"] == genome_to_json(genome) and message["genes"] == 2
    assert message["terminated"] and message["log10_fitness"] == pytest.approx(np.log10(0.25))
    assert not {"bound", "cached_from", "platform", "checked", "verified_by"} & set(message)
    full = evaluation_message(
        _item(cut="complete", terminated_at=None, bound=2.5, fitness=0.0, checked="best", platform="x86")
    )
    assert not full["terminated"] and "terminated_at" not in full and "log10_fitness" not in full
    assert full["bound"] == 2.5 and full["checked"] == "best" and full["verified_by"] == ""
    cached = evaluation_message(_item(cached_from=5, worker="cache"))
    assert cached["cached"] and list(cached)[-1] == "cached_from"  # where the record always had it
    validator = jsonschema.Draft202012Validator(JSON_SCHEMAS["legfarm.Evaluation"])
    for m in (message, full, cached):
        validator.validate(m)


@pytest.mark.parametrize(
    ("item", "error"),
    [
        (_item()[:-1], "has 26 fields, not 25"),
        (_item(genome_joints=[0, 2]), "genome must be its arrays' bytes"),
        (_item(genome_columns=2), "genome does not fit its kind"),  # 3 rows of 2 for 2 joints
        (_item(genome_kind="tentacles"), "genome does not fit its kind"),
    ],
)
def test_an_evaluation_item_that_does_not_make_its_message_is_named(item, error):
    with pytest.raises(ItemError, match=error):
        evaluation_message(item)


def test_a_tournament_item_makes_its_message_and_a_short_one_is_refused():
    assert tournament_message([4, (1, 2, 3, 5), (1, 2), (3, 5), (8, 9)]) == {
        "number": 4, "participants": [1, 2, 3, 5], "parents": [1, 2], "replaced": [3, 5], "offspring": [8, 9],
    }  # fmt: skip
    with pytest.raises(ItemError, match="5 fields, not 2"):
        tournament_message([4, (1, 2)])


def test_a_bad_item_in_a_batch_costs_only_itself(tmp_path, caplog):
    """Items a recorder cannot make a message of (a short one, a map, a topic made only from JSON
    bytes) are each dropped, counted and named; the good ones around them are written."""
    from farm.config import FarmConfig

    code = {t: i for i, t in enumerate(JSON_TOPICS)}
    good = ["m", code["/evaluation"], _item(), 1.0]
    batch = [
        good,
        ["m", code["/evaluation"], _item()[:3], 2.0],
        ["m", code["/evaluation"], {"eval_id": 1}, 3.0],
        ["m", code["/best"], [1], 4.0],
        ["m", code["/tournament"], [1, [1, 2, 3, 4], [1, 2], [3, 4], [5, 6]], 5.0],
        good,
    ]
    session = zenoh.open(session_config("peer", listen=["tcp/127.0.0.1:0"]))
    try:
        rec = Recorder(session, Keys())
        path = tmp_path / "r.mcap"
        rec.out = McapOut(path, FarmConfig(), {"run": {}, "config": {}})
        with caplog.at_level("WARNING", logger="farm.recorder"):
            rec._apply_batch(0, msgpack.packb(batch, use_bin_type=True))
        rec.out.close(None)
    finally:
        session.close()
    assert rec.bad_items == 3 and rec.evaluations == 2
    assert "has 26 fields, not 3" in caplog.text
    assert [json.loads(d)["eval_id"] for _, _, d in iter_messages(path, ["/evaluation"])] == [7, 7]
    assert [json.loads(d)["number"] for _, _, d in iter_messages(path, ["/tournament"])] == [1]


def test_the_feed_packs_an_engine_s_numpy_integer_as_the_number_it_is():
    feed = FeedOut("run-1", {"run": {}, "config": {}}, "x.mcap", "zstd", 100)
    feed.message("/tournament", [np.int64(3), (np.int64(1), 2, 3, 4), (1, 2), (3, 4), (5, 6)], 1.0)
    feed.flush()
    items = msgpack.unpackb(feed._batches[0][1], raw=False)
    assert items[0][2][:2] == [3, [1, 2, 3, 4]] and type(items[0][2][0]) is int


def test_an_item_the_feed_cannot_pack_is_dropped_alone_and_the_batch_goes_on(caplog):
    """A value msgpack cannot carry (a bug's object, an integer past 64 bits) loses its own item, named
    in the log and counted, not the batch of up to 2,000 items around it, nor the batches after it."""
    feed = FeedOut("run-1", {"run": {}, "config": {}}, "x.mcap", "zstd", 100)
    feed.message("/tournament", [1, (1, 2, 3, 4), (1, 2), (3, 4), (5, 6)], 1.0)
    feed.message("/tournament", [2, (object(), 2, 3, 4), (1, 2), (3, 4), (5, 6)], 2.0)
    feed.message("/tournament", [2**70, (1, 2, 3, 4), (1, 2), (3, 4), (5, 6)], 3.0)
    feed.message("/tournament", [4, (1, 2, 3, 4), (1, 2), (3, 4), (5, 6)], 4.0)
    with caplog.at_level("ERROR", logger="farm.recorder"):
        feed.flush()
    feed.message("/tournament", [5, (1, 2, 3, 4), (1, 2), (3, 4), (5, 6)], 5.0)
    feed.flush()
    bad = _item(individual=object())
    feed.message("/evaluation", bad, 6.0)
    feed.message("/evaluation", _item(), 7.0)
    feed.close({"evaluations": "1"})
    batches = [msgpack.unpackb(b[1], raw=False) for b in feed._batches]
    assert [[i[2][0] for i in b if i[0] == "m"] for b in batches] == [[1, 4], [5], [7], []]
    assert feed.stats.unpackable == 3 and "cannot be sent and is dropped" in caplog.text
    # the batches count what they hold: the evaluations a recorder that never came would miss
    assert [b[3] for b in feed._batches] == [0, 0, 1, 0] and feed.missing_evaluations() == 1
    assert feed.stats.items == sum(len(b) for b in batches)
    assert batches[-1][-1] == ["e", {"evaluations": "1", "record_items_dropped": "3"}]
