"""farm/auth.py, pure: the handshake, sealed messages and the coordinator's sessions, against the
ways a stranger, a sniffer or a relay would try them (docs/protocol.md, "Authentication")."""

import msgpack
import pytest
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey

from farm.auth import (
    OPEN_KEY,
    AuthError,
    Session,
    Sessions,
    answer_hello,
    fingerprint,
    hello,
    identity_text,
    island_key,
    new_identity,
    owns,
    parse_identity,
    read_identity,
    read_run_key,
    run_key_from_environment,
    sealed_by,
    write_identity,
    write_run_key,
)

RUN_KEY = bytes(range(32))
RUN = "20261222T000000-abcdef"


def _pair(role: str = "worker", run_key: bytes = RUN_KEY) -> tuple[Session, Session]:
    """(the member's session, the coordinator's) from one real handshake."""
    me = new_identity("w")
    h = hello(RUN, role, me)
    theirs, answer = answer_hello(RUN, h.payload(), X25519PrivateKey.generate(), run_key)
    return h.finish(answer, RUN_KEY), theirs


def test_a_handshake_gives_both_sides_one_key_and_a_sealed_message_opens_once():
    mine, theirs = _pair()
    assert mine.key == theirs.key and mine.member == theirs.member
    request = mine.seal("work", b"body")
    assert theirs.open("work", request) == (1, b"body")
    with pytest.raises(AuthError, match="used before"):
        theirs.open("work", request)  # a sniffed request, replayed
    reply = theirs.seal("work-reply", b"tasks", seq=1)
    assert mine.open("work-reply", reply, reply_to=1) == (1, b"tasks")
    with pytest.raises(AuthError, match="answers request 1, not 2"):
        mine.open("work-reply", reply, reply_to=2)  # an old reply to a new request


def test_a_coordinator_without_the_run_key_proves_nothing_and_is_not_followed():
    me = new_identity("w")
    h = hello(RUN, "worker", me)
    _, answer = answer_hello(RUN, h.payload(), X25519PrivateKey.generate(), OPEN_KEY)
    with pytest.raises(AuthError, match="proof does not verify"):
        h.finish(answer, RUN_KEY)
    for junk in (
        b"",
        b"\x93\x01\x02\x03",
        msgpack.packb({"run": RUN, "pub": bytes(32), "nonce": b"n", "proof": b"p"}),
    ):
        with pytest.raises(AuthError):  # a low-order public key (all zeros) among them
            h.finish(junk, RUN_KEY)


def test_a_message_changed_on_the_way_or_sealed_as_another_kind_or_member_does_not_open():
    mine, theirs = _pair()
    sealed = mine.seal("work", b"fitness 5.0")
    relayed = sealed.replace(b"fitness 5.0", b"fitness 0.5")
    with pytest.raises(AuthError, match="MAC"):
        theirs.open("work", relayed)
    with pytest.raises(AuthError, match="MAC"):
        theirs.open("record", mine.seal("work", b"x"))  # a request taken for a reply of another kind
    other, _ = _pair()
    with pytest.raises(AuthError, match="sealed for"):
        theirs.open("work", other.seal("work", b"x"))
    assert sealed_by(mine.seal("work", b"x")) == mine.member
    for junk in (
        b"",
        b"\xc1",
        b"S6",
        b"S6\xff" + bytes(8),
        sealed[:20],
        b"S6\x01" + bytes(8) + b"w" + bytes(16),
    ):
        assert sealed_by(junk) is None, junk  # short, cut off, or numbered 0
    with pytest.raises(AuthError, match="more than a message"):
        theirs.open("work", mine.seal("work", bytes(2000)), max_body=1000)


def test_a_hello_under_an_id_that_is_not_its_keys_or_for_another_run_is_refused():
    me, thief = new_identity("w"), new_identity("w")
    forged = msgpack.unpackb(hello(RUN, "worker", thief).payload())
    forged["id"] = me.id  # someone else's id with the thief's key
    with pytest.raises(AuthError, match="is not the id of its public key"):
        answer_hello(RUN, msgpack.packb(forged), X25519PrivateKey.generate(), RUN_KEY)
    with pytest.raises(AuthError, match="for run"):
        answer_hello("other", hello(RUN, "worker", me).payload(), X25519PrivateKey.generate(), RUN_KEY)
    with pytest.raises(AuthError, match="role"):
        answer_hello(RUN, hello(RUN, "coordinator", me).payload(), X25519PrivateKey.generate(), RUN_KEY)
    with pytest.raises(AuthError, match="bytes, more than"):
        answer_hello(RUN, bytes(5000), X25519PrivateKey.generate(), RUN_KEY)
    assert owns(me.id, me.public) and not owns(me.id, thief.public)


def test_a_strangers_hello_in_a_members_name_cannot_unseat_the_member():
    """A hello's id and public key are public: a stranger replays one, or makes its own for the
    member's id. Its session stays pending (nobody can open a message with it); the member's own
    session goes on, and a new hello of the member's takes over once its first message opens."""
    sessions = Sessions()
    mine, theirs = _pair()
    sessions.add(theirs)
    assert sessions.get(mine.member) is None  # a hello alone proves nothing
    _, _, _, proved = sessions.open(mine.member, "work", mine.seal("work", b"1"), 1 << 20)
    assert proved and sessions.get(mine.member) is theirs
    for _ in range(10):  # the stranger's replays: sessions keyed with secrets only the member has
        sessions.add(Session(bytes(32), mine.member, "worker"))
    got, _, body, proved = sessions.open(mine.member, "work", mine.seal("work", b"2"), 1 << 20)
    assert got is theirs and body == b"2" and not proved
    with pytest.raises(AuthError):
        sessions.open("nobody", "work", mine.seal("work", b"3"), 1 << 20)


def test_a_flood_of_hellos_pushes_out_only_sessions_nobody_uses():
    sessions = Sessions(limit=10)
    mine, theirs = _pair()
    sessions.add(theirs)
    sessions.open(mine.member, "work", mine.seal("work", b"1"), 1 << 20)
    for k in range(100):
        sessions.add(Session(bytes(32), f"stranger-{k}", "worker"))
        assert sessions.get(mine.member) is theirs  # used between the flood's hellos: kept
    assert len(sessions) == 10


def test_island_keys_differ_by_run_and_run_key():
    assert island_key(RUN_KEY, "a") != island_key(RUN_KEY, "b") != island_key(OPEN_KEY, "b")
    assert island_key(RUN_KEY, "a") == island_key(RUN_KEY, "a")


def test_run_keys_and_identities_in_files_and_the_environment(tmp_path):
    key = write_run_key(tmp_path / "k" / "run.key")
    assert read_run_key(tmp_path / "k" / "run.key") == key
    assert (tmp_path / "k" / "run.key").stat().st_mode & 0o077 == 0  # its owner's alone
    with pytest.raises(FileExistsError):
        write_run_key(tmp_path / "k" / "run.key")
    (tmp_path / "bad.key").write_text("not hex")
    with pytest.raises(AuthError, match=r"bad\.key: expected 64 hex digits"):
        read_run_key(tmp_path / "bad.key")
    assert run_key_from_environment({"LEGFARM_RUN_KEY": key.hex()}) == (key, "LEGFARM_RUN_KEY")
    with pytest.raises(AuthError, match="LEGFARM_RUN_KEY"):
        run_key_from_environment({"LEGFARM_RUN_KEY": "abc"})
    env = {"LEGFARM_RUN_KEY_FILE": str(tmp_path / "k" / "run.key")}
    assert run_key_from_environment(env) == (key, str(tmp_path / "k" / "run.key"))
    assert run_key_from_environment({"XDG_CONFIG_HOME": str(tmp_path / "none")}) is None
    made = write_identity(tmp_path / "identity", "w0")
    assert read_identity(tmp_path / "identity").id == made.id and owns(made.id, made.public)
    text = (tmp_path / "identity").read_text().split()
    (tmp_path / "stolen").write_text(f"{new_identity('w0').id} {text[1]}\n")  # another's id, this key
    with pytest.raises(AuthError, match="is not the id of its key"):
        read_identity(tmp_path / "stolen")
    (tmp_path / "binary").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(AuthError, match="binary: not text"):
        read_identity(tmp_path / "binary")
    # a local worker's identity, as its coordinator hands it over in the environment
    assert parse_identity(identity_text(made), "LEGFARM_WORKER_IDENTITY").id == made.id
    for bad in ("", "only-an-id", f"{made.id} {text[1][:-2]}", f"{new_identity('w0').id} {text[1]}"):
        with pytest.raises(AuthError, match=r"^LEGFARM_WORKER_IDENTITY: "):
            parse_identity(bad, "LEGFARM_WORKER_IDENTITY")
    wild = f"farm/*-{fingerprint(made.public)}"  # its own key's id, but a key expression's wildcards
    with pytest.raises(AuthError, match="holds one of"):
        parse_identity(f"{wild} {text[1]}", "LEGFARM_WORKER_IDENTITY")
    assert not set("/*$?#") & set(new_identity("a/b*c$d?e#f").id)
