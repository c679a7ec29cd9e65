"""The secure deployment (app/secure.py) over loopback: real Zenoh with mutual TLS and the ACL that
`farm secure init` writes, a real coordinator and worker processes, each worker with its own bundle."""

import json
import time

import pytest
import zenoh
from farmkit import RunningCoordinator, WorkerProcess, small_config

from app.secure import SecureError, config_file, init, worker_bundles, worker_identity
from farm.bus import Keys, session_config


@pytest.fixture(scope="module")
def secure_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("secure")
    init(d, ["127.0.0.1"], workers=3)
    return d


@pytest.fixture
def secured(secure_dir):
    run = RunningCoordinator(
        small_config(120), listen="tls/127.0.0.1:0", zenoh_config=config_file(secure_dir, "coordinator")
    )
    yield run
    run.close()


def client(bundle, endpoint):
    return zenoh.open(session_config("client", [], [endpoint], config_file(bundle, "worker")))


def test_a_secured_run_completes_with_each_worker_on_its_own_certificate(secured, secure_dir, tmp_path):
    assert secured.endpoint.startswith("tls/localhost:")
    bundles = worker_bundles(secure_dir)[:2]
    secured.start()
    workers = [
        WorkerProcess(secured.endpoint, tmp_path / f"w{i}.log", "--secure", str(b))
        for i, b in enumerate(bundles)
    ]
    try:
        summary = secured.finish(timeout=180)
    finally:
        logs = [w.stop() for w in workers]
    assert summary.tournaments == 120, logs
    # each worker worked under the id its bundle names (the one the ACL binds its certificate to)
    assert sorted(summary.stats.per_worker) == sorted(worker_identity(b).id for b in bundles), logs
    assert all(n > 0 for n in summary.stats.per_worker.values())


def test_a_peer_without_a_certificate_cannot_connect(secured, secure_dir):
    port = secured.endpoint.rsplit(":", 1)[1]
    no_cert = zenoh.Config()
    no_cert.insert_json5("mode", '"client"')
    no_cert.insert_json5("connect/endpoints", json.dumps([f"tls/localhost:{port}"]))
    no_cert.insert_json5("scouting/multicast/enabled", "false")
    no_cert.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(secure_dir / "ca.pem")))
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(no_cert)
    plain = zenoh.Config()
    plain.insert_json5("mode", '"client"')
    plain.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    plain.insert_json5("scouting/multicast/enabled", "false")
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(plain)


def test_a_worker_certificate_cannot_pose_as_a_coordinator_or_answer_work_queries(secured, secure_dir):
    keys, run = Keys(), secured.coordinator.run_id
    liar_bundle, honest_bundle = worker_bundles(secure_dir)[:2]
    honest_id = worker_identity(honest_bundle).id
    secured.coordinator.open()  # its queryables and token, without running the loop
    liar = client(liar_bundle, secured.endpoint)
    honest = client(honest_bundle, secured.endpoint)
    try:
        lie = lambda q: q.reply(q.key_expr, b"from the liar")  # noqa: E731
        fake_work = liar.declare_queryable(keys.works(run), lie)
        fake_hello = liar.declare_queryable(keys.hellos(run), lie)
        fake_run = liar.declare_queryable(keys.works("fake"), lie)
        fake_token = liar.liveliness().declare_token(keys.coordinator("fake"))
        own_token = liar.liveliness().declare_token(keys.worker(worker_identity(liar_bundle).id))
        time.sleep(0.5)
        seen = [str(r.ok.key_expr) for r in honest.liveliness().get(keys.coordinators, timeout=2) if r.ok]
        assert seen == [keys.coordinator(run)]  # the liar's coordinator token never reached anyone
        router = secured.session
        assert [str(r.ok.key_expr) for r in router.liveliness().get(keys.workers, timeout=2) if r.ok] == [
            keys.worker(worker_identity(liar_bundle).id)
        ]
        for key in (keys.work(run, honest_id), keys.hello(run, honest_id)):
            # the coordinator holds these queries (its loop is not running), so what comes back is
            # Zenoh's timeout, never the liar's reply. Under load a query once came back with nothing
            # at all (CI): asked again, up to three times, until something answers
            answers: list[bytes] = []
            for _ in range(3):
                answers = [
                    r.ok.payload.to_bytes() if r.ok else r.err.payload.to_bytes()
                    for r in honest.get(key, timeout=3)
                ]
                assert b"from the liar" not in answers, key
                if answers:
                    break
            assert answers, key  # the query reached the coordinator
        assert list(honest.get(keys.work("fake", honest_id), timeout=2)) == []
        for d in (fake_work, fake_hello, fake_run, fake_token, own_token):
            d.undeclare()
    finally:
        liar.close()
        honest.close()
        secured.coordinator.close()


def test_one_certificate_is_one_worker_it_cannot_speak_under_another_id(secured, secure_dir):
    """The ACL binds a certificate to its own worker id: with worker 0's certificate a peer can neither
    say hello, ask for work, put trajectories nor declare a token as worker 1 (two ids need two)."""
    keys, run = Keys(), secured.coordinator.run_id
    own_bundle, other_bundle = worker_bundles(secure_dir)[:2]
    own, other = worker_identity(own_bundle).id, worker_identity(other_bundle).id
    secured.coordinator.open()
    peer = client(own_bundle, secured.endpoint)
    heard: list[str] = []
    listener = secured.session.declare_subscriber(
        keys.trajectories(run), lambda s: heard.append(str(s.key_expr))
    )
    try:
        own_token = peer.liveliness().declare_token(keys.worker(own))
        other_token = peer.liveliness().declare_token(keys.worker(other))
        time.sleep(0.5)
        tokens = [
            str(r.ok.key_expr) for r in secured.session.liveliness().get(keys.workers, timeout=2) if r.ok
        ]
        assert tokens == [keys.worker(own)]
        # under its own id the coordinator answers: asked first (again, up to three times, where a loaded
        # CI run had no route yet), so that the refusals below are the link's and not a missing route
        answered = False
        for _ in range(3):
            answered = bool(list(peer.get(keys.hello(run, own), timeout=2)))
            if answered:
                break
        assert answered
        assert list(peer.get(keys.hello(run, other), timeout=2)) == []  # dropped on the link
        assert list(peer.get(keys.work(run, other), timeout=2)) == []
        peer.put(keys.trajectory(run, other), b"x")
        peer.put(keys.trajectory(run, own), b"x")
        deadline = time.monotonic() + 3
        while not heard and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
        assert heard == [keys.trajectory(run, own)]
        own_token.undeclare()
        other_token.undeclare()
    finally:
        listener.undeclare()
        peer.close()
        secured.coordinator.close()


def test_a_secure_directory_that_is_incomplete_or_not_ours_is_a_clear_error(tmp_path, secure_dir):
    with pytest.raises(SecureError, match="does not exist"):
        config_file(tmp_path, "worker")
    with pytest.raises(SecureError, match="already holds a CA"):
        init(secure_dir, ["127.0.0.1"])
    with pytest.raises(SecureError, match="its own bundle"):
        config_file(secure_dir, "worker")  # the coordinator's directory is no worker's
    part = tmp_path / "part"
    init(part, ["127.0.0.1"], workers=1)
    (part / "workers" / "w0" / "worker.key").unlink()
    with pytest.raises(SecureError, match=r"worker\.key is missing"):
        config_file(part / "workers" / "w0", "worker")
    with pytest.raises(SecureError, match="no worker bundle"):
        worker_identity(part)


def test_the_secure_commands_explain_what_is_wrong(tmp_path):
    from typer.testing import CliRunner

    from app.cli import app

    runner = CliRunner()
    made = runner.invoke(
        app, ["secure", "init", str(tmp_path / "s"), "--host", "coord.lan", "--workers", "3"]
    )
    assert made.exit_code == 0, made.output
    bundles = worker_bundles(tmp_path / "s")
    assert [b.name for b in bundles] == ["w0", "w1", "w2"]
    assert "tls/coord.lan:7447" in (bundles[0] / "worker.json5").read_text()
    assert len({worker_identity(b).id for b in bundles}) == 3
    added = runner.invoke(app, ["secure", "add-worker", str(tmp_path / "s")])
    assert added.exit_code == 0, added.output
    assert [b.name for b in worker_bundles(tmp_path / "s")] == ["w0", "w1", "w2", "w3"]
    acl = (tmp_path / "s" / "router.json5").read_text()
    assert worker_identity(tmp_path / "s" / "workers" / "w3").id in acl  # the ACL admits the new one
    again = runner.invoke(app, ["secure", "init", str(tmp_path / "s")])
    assert again.exit_code == 2 and "already holds a CA" in again.output
    missing = runner.invoke(app, ["worker", "--secure", str(tmp_path / "nowhere")])
    assert missing.exit_code == 2 and "farm secure init" in missing.output
    root = runner.invoke(app, ["worker", "--secure", str(tmp_path / "s")])
    assert root.exit_code == 2 and "its own bundle" in root.output
    both = runner.invoke(
        app,
        ["worker", "--secure", str(bundles[0]), "--zenoh-config", str(bundles[0] / "worker.json5")],
    )
    assert both.exit_code == 2 and "not both" in both.output
    many = runner.invoke(app, ["worker", "--secure", str(bundles[0]), "--procs", "2"])
    assert many.exit_code == 2 and "procs" in many.output
