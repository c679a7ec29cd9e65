"""The farm's messages: roundtrips and clear refusals (pure logic; the bus tests are in test_farm)."""

import re

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from strategies import BOUNDS, genomes

from farm.termination import Cut, ErrorProfile, complete_profile, profile_of
from farm.wire import (
    MAX_REQUEST_BYTES,
    MAX_REQUEST_RESULTS,
    PROTOCOL_VERSION,
    TOKEN_BYTES,
    WireError,
    WireResult,
    WireTask,
    WireTrajectory,
    WorkReply,
    WorkRequest,
    decode_work_reply,
    decode_work_request,
    encode_work_reply,
    encode_work_request,
    profile_to_dict,
)

TOKEN = b"t" * TOKEN_BYTES
KEY = b"k" * TOKEN_BYTES
CUT = profile_of(np.array([0.1, 0.3, 0.2, 0.5, 0.9]), 10, Cut.CHANNEL, 0.8, 7.5, 1)


def same_profile(a: ErrorProfile, b: ErrorProfile) -> bool:
    return (a.n_steps, a.steps, a.error, a.cut, a.width, a.bound) == (
        b.n_steps,
        b.steps,
        b.error,
        b.cut,
        b.width,
        b.bound,
    ) and all(
        np.array_equal(getattr(a, k), getattr(b, k)) for k in ("record_steps", "record_d2", "record_error")
    )


def trajectory(n, j=3):
    rng = np.random.default_rng(n)
    f4 = np.float32
    return WireTrajectory(
        rng.random(n).astype(f4),
        rng.random((n, 3)).astype(f4),
        rng.random((n, j)).astype(f4),
        rng.random((n, j)).astype(f4),
    )


@given(
    st.lists(genomes(), max_size=5),
    st.booleans(),
    st.booleans(),
    st.booleans(),
    st.integers(1, 64),
    st.booleans(),
)
def test_work_reply_roundtrip(gs, done, trajectories, publish, batch, gather):
    bounds = [np.inf, 0.0, 3.25]
    tasks = tuple(
        WireTask(i, i % 3, 0.05 + i, bool(i % 2), 2**62 + i, g, bounds[i % 3], bytes([i]) * TOKEN_BYTES)
        for i, g in enumerate(gs)
    )
    reply = WorkReply("run-1", "abc", tasks, done, trajectories, publish=publish, batch=batch, gather=gather)
    back, refused = decode_work_reply(encode_work_reply(reply), BOUNDS)
    assert refused == [] and back.run == "run-1" and back.done is done and back.trajectories is trajectories
    assert back.publish is publish and back.batch == batch and back.gather is gather
    fields = [(t.eval_id, t.attempt, t.channel_width, t.complete, t.seed, t.bound, t.token) for t in tasks]
    assert [
        (t.eval_id, t.attempt, t.channel_width, t.complete, t.seed, t.bound, t.token) for t in back.tasks
    ] == fields
    assert all(a.genome == b.genome for a, b in zip(back.tasks, tasks, strict=True))


def test_work_request_roundtrip_with_trajectories():
    results = (
        WireResult(1, 0, CUT, 0.001, token=TOKEN),
        WireResult(2, 1, complete_profile(1.5, 720), 0.004, None, trajectory(720), TOKEN),
        WireResult(3, 0, None, 0.0, "genome: joint 7", token=TOKEN),
    )
    back, dropped = decode_work_request(encode_work_request(WorkRequest("r", "w", 3, 1, results)))
    assert dropped == [] and back.results[0].token == TOKEN
    assert same_profile(back.results[0].profile, CUT) and back.results[2] == results[2]
    assert back.results[0].profile.steps == 5
    tr = back.results[1].trajectory
    assert tr is not None and len(tr) == 720
    assert np.array_equal(tr.tcp, results[1].trajectory.tcp) and tr.torques.shape == (720, 3)


def test_a_work_requests_platform_is_stamped_on_each_of_its_results_and_kept_short():
    results = (WireResult(1, 0, CUT, 0.001, token=TOKEN), WireResult(2, 0, None, 0.0, "x", token=TOKEN))
    req = WorkRequest("r", "w", 3, 1, results, "Linux-x86_64 python 3.11")
    back, _ = decode_work_request(encode_work_request(req))
    assert back.platform == "Linux-x86_64 python 3.11"
    assert [r.platform for r in back.results] == ["Linux-x86_64 python 3.11"] * 2
    long, _ = decode_work_request(encode_work_request(WorkRequest("r", "w", 1, 0, results, "x" * 10_000)))
    assert long.platform == "x" * 200 and long.results[0].platform == long.platform


def _request(**changes):
    d = {
        "v": PROTOCOL_VERSION,
        "run": "r",
        "worker": "w",
        "want": 1,
        "buffered": 0,
        "results": [],
        "key": KEY,
        "platform": "Linux-x86_64",
    }
    d.update(changes)
    # results written below without their last fields (token, trajectory digest) get valid ones
    if isinstance(d["results"], list):
        d["results"] = [
            [*r, TOKEN, b""]
            if isinstance(r, list) and len(r) == 6
            else [*r, b""]
            if isinstance(r, list) and len(r) == 7
            else r
            for r in d["results"]
        ]
    return msgpack.packb(d)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"\x93\x01", "not valid msgpack"),
        (msgpack.packb("hello"), "expected a map, got str"),
        (_request(v=1), f"protocol version 1, this build speaks {PROTOCOL_VERSION}"),
        (_request(platform=None), "'platform' has type NoneType"),
        (_request(want=-1), r"want = -1 is not an integer in \[0, 1024\]"),
        (_request(want=True), "want = True is not an integer"),
        (_request(results=[[1, 0, None, 0.1, "x", None]] * (MAX_REQUEST_RESULTS + 1)), "more than 64"),
        (_request(results=[[[]] * 1000] * 64), "more than 65,536 arrays"),  # the array-of-arrays bomb
        (b"\x91" * (MAX_REQUEST_BYTES + 1), "more than the 4,194,304"),
        (_request(worker=5), "'worker' has type int"),
        (_request(results="all of them"), "'results' has type str"),
    ],
)
def test_bad_work_requests_are_refused_with_the_reason(data, message):
    with pytest.raises(WireError, match=message):
        decode_work_request(data)


P = profile_to_dict(CUT)
GOOD = [7, 0, P, 0.1, None, None]


def _with(**changes):
    return {**P, **changes}


@pytest.mark.parametrize(
    ("result", "message"),
    [
        ([1, 2], "result 0: expected a list of 8 fields"),
        ([1, 0, P, 0.1, None, None, b"forged"], "token must be 16 bytes"),
        ([1, 0, P, 0.1, None, None, None], "token must be 16 bytes"),
        ([1, 0, None, 0.1, None, None], "either a profile or an error"),
        ([1, 0, P, 0.1, "refused", None], "either a profile or an error"),
        ([1, 0, None, 0.1, "", None], "error = '' is not a non-empty string"),
        ([1, 0, "x", 0.1, None, None], "profile must be a map"),
        ([1, 0, _with(error=float("nan")), 0.1, None, None], "profile error = nan is not a number"),
        ([1, 0, _with(error=-0.5), 0.1, None, None], "profile error = -0.5 is outside"),
        ([1, 0, _with(cut="maybe"), 0.1, None, None], "profile cut = 'maybe' is not one of"),
        ([1, 0, _with(steps=11), 0.1, None, None], r"profile steps = 11 is not an integer in \[0, 10\]"),
        ([1, 0, _with(k=b"\0" * 3), 0.1, None, None], "profile 'k' must be"),
        ([1, 0, _with(d2=P["d2"][::-1]), 0.1, None, None], "the record columns|increase strictly"),
        ([1, 0, _with(cut="complete"), 0.1, None, None], "a complete run simulates all 10 steps"),
        ([1, 0, _with(cut="bound", width=5.0), 0.1, None, None], "a run cut by the bound must end above it"),
        ([1, 0, _with(cut="bound"), 0.1, None, None], "not cut by its channel has a record outside it"),
        ([1, 0, _with(error=P["error"] + 1), 0.1, None, None], "their error sums agree"),
        ([1, 0, _with(width=5.0), 0.1, None, None], "ends on a record outside its channel"),
        ([-5, 0, P, 0.1, None, None], "eval id = -5 is not an integer"),
        ([1, 0, P, float("inf"), None, None], "wall time = inf is outside"),
        ([1, 0, P, 0.1, None, {"n_joints": 3, "t": b"\0" * 4}], "'tcp' must be"),
        ([1, 0, P, 0.1, None, None, TOKEN, b"short"], "trajectory digest must be empty or 32 bytes"),
        ([1, 0, P, 0.1, None, {"n_joints": 3}, TOKEN, b"d" * 32], "its trajectory or its digest, not both"),
    ],
)
def test_a_bad_result_is_dropped_alone_with_the_reason(result, message):
    req, dropped = decode_work_request(_request(results=[result, GOOD]))
    assert [r.eval_id for r in req.results] == [7]  # the good one survives
    assert len(dropped) == 1 and re.search(message, dropped[0])


def test_a_profile_for_another_task_length_or_check_schedule_is_dropped():
    req, dropped = decode_work_request(_request(results=[GOOD]), n_steps=720)
    assert req.results == () and "profile is for 10 steps, the task has 720" in dropped[0]
    req, dropped = decode_work_request(_request(results=[GOOD]), n_steps=10, check_every=2)
    assert req.results == () and "records lie off the task's checked steps (every 2)" in dropped[0]
    req, _ = decode_work_request(_request(results=[GOOD]), n_steps=10, check_every=1)
    assert len(req.results) == 1


def test_a_profile_must_answer_the_request_it_claims_to():
    from farm.termination import ProfileError, check_answers

    assert check_answers(CUT, 0.8, 7.5, False, True) is CUT
    for width, bound, complete in ((0.5, 7.5, False), (0.8, np.inf, False), (0.8, 7.5, True)):
        with pytest.raises(ProfileError):
            check_answers(CUT, width, bound, complete, True)
    with pytest.raises(ProfileError, match="the request had inf"):
        check_answers(CUT, 0.8, 7.5, False, False)  # the task has no channel: a channel cut is a lie


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d.update(t=b""), "0 samples"),
        (
            lambda d: d.update(tcp=np.full(30, np.nan, np.float32).tobytes()),
            "'tcp' holds a value that is not finite",
        ),
        (lambda d: d.update(t=np.full(10, -1.0, np.float32).tobytes()), r"times must lie in \[0, 1e6\]"),
    ],
)
def test_bad_trajectory_values_are_refused(change, message):
    tr = trajectory(10)
    d = {"n_joints": 3, "t": tr.t.tobytes(), "tcp": tr.tcp.tobytes(), "q": tr.joint_angles.tobytes()}
    d["tau"] = tr.torques.tobytes()
    change(d)
    _, dropped = decode_work_request(_request(results=[[1, 0, P, 0.1, None, d]]))
    assert re.search(message, dropped[0])


def test_bad_trajectory_shapes_are_refused():
    tr = trajectory(10)
    d = {
        "n_joints": 3,
        "t": tr.t.tobytes(),
        "tcp": tr.tcp.tobytes(),
        "q": tr.joint_angles.tobytes(),
        "tau": b"\0" * 8,
    }
    _, dropped = decode_work_request(_request(results=[[1, 0, P, 0.1, None, d]]))
    assert re.search(r"'tau' has 2 values, expected 10 x 3", dropped[0])


def test_a_bad_genome_refuses_only_its_task():
    from farm.genome import instruction_genome

    good = instruction_genome([(0, 0.0, 1.0, 1.0)])
    bad = instruction_genome([(9, 0.0, 1.0, 1.0)])
    data = encode_work_reply(
        WorkReply(
            "r",
            "h",
            (WireTask(1, 0, 0.1, False, 0, bad, token=TOKEN), WireTask(2, 0, 0.1, False, 0, good, token=KEY)),
            False,
        )
    )
    reply, refused = decode_work_reply(data, BOUNDS)
    assert [t.eval_id for t in reply.tasks] == [2] and reply.tasks[0].token == KEY
    assert refused[0][:2] == (1, 0) and "joint = 9 is unknown" in refused[0][2]
    assert refused[0][3] == TOKEN  # the refusal answers the task it refuses


def test_a_reply_of_a_build_before_gather_means_ask_as_ever():
    obj = msgpack.unpackb(encode_work_reply(WorkReply("r", "h", (), False, gather=True)))
    assert obj["gather"] is True
    del obj["gather"]
    assert decode_work_reply(msgpack.packb(obj))[0].gather is False


@pytest.mark.parametrize(("field", "value", "message"), [
    ("batch", 0, r"batch = 0 is not an integer in \[1, 64\]"),
    ("batch", 10**6, "batch = 1000000 is not an integer"),
    ("publish", "yes", "'publish' has type str"),
    ("gather", 1, "'gather' has type int"),
])  # fmt: skip
def test_a_work_reply_asking_for_too_much_is_refused(field, value, message):
    obj = msgpack.unpackb(encode_work_reply(WorkReply("r", "h", (), False)))
    obj[field] = value
    with pytest.raises(WireError, match=message):
        decode_work_reply(msgpack.packb(obj))
