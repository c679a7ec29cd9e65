"""The secure deployment (app/secure.py) over loopback: real Zenoh with mutual TLS and the ACL that
`farm secure init` writes, a real coordinator and worker processes."""

import json
import time

import pytest
import zenoh
from farmkit import RunningCoordinator, WorkerProcess, small_config

from app.secure import SecureError, config_file, init
from farm.bus import Keys, session_config


@pytest.fixture(scope="module")
def secure_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("secure")
    init(d, ["127.0.0.1"])
    return d


@pytest.fixture
def secured(secure_dir):
    run = RunningCoordinator(
        small_config(120), listen="tls/127.0.0.1:0", zenoh_config=config_file(secure_dir, "coordinator")
    )
    yield run
    run.close()


def client(secure_dir, endpoint, role="worker"):
    return zenoh.open(session_config("client", [], [endpoint], config_file(secure_dir, role)))


def test_a_secured_run_completes_with_workers_on_tls(secured, secure_dir, tmp_path):
    assert secured.endpoint.startswith("tls/localhost:")
    secured.start()
    workers = [
        WorkerProcess(secured.endpoint, tmp_path / f"w{i}.log", "--secure", str(secure_dir)) for i in range(2)
    ]
    try:
        summary = secured.finish(timeout=180)
    finally:
        logs = [w.stop() for w in workers]
    assert summary.tournaments == 120, logs
    assert len(summary.stats.per_worker) == 2 and all(n > 0 for n in summary.stats.per_worker.values())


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
    secured.coordinator.open()  # its queryables and token, without running the loop
    liar = client(secure_dir, secured.endpoint)
    honest = client(secure_dir, secured.endpoint)
    try:
        fake_work = liar.declare_queryable(keys.work(run), lambda q: q.reply(q.key_expr, b"from the liar"))
        fake_run = liar.declare_queryable(keys.work("fake"), lambda q: q.reply(q.key_expr, b"from the liar"))
        fake_token = liar.liveliness().declare_token(keys.coordinator("fake"))
        own_token = liar.liveliness().declare_token(keys.worker("liar"))  # what a worker may declare
        time.sleep(0.5)
        seen = [str(r.ok.key_expr) for r in honest.liveliness().get(keys.coordinators, timeout=2) if r.ok]
        assert seen == [keys.coordinator(run)]  # the liar's coordinator token never reached anyone
        router = secured.session
        assert [str(r.ok.key_expr) for r in router.liveliness().get(keys.workers, timeout=2) if r.ok] == [
            keys.worker("liar")
        ]
        answers = [
            r.ok.payload.to_bytes() if r.ok else r.err.payload.to_bytes()
            for r in honest.get(keys.work(run), timeout=3)
        ]
        assert answers and b"from the liar" not in answers  # only the coordinator answered
        assert list(honest.get(keys.work("fake"), timeout=2)) == []
        for d in (fake_work, fake_run, fake_token, own_token):
            d.undeclare()
    finally:
        liar.close()
        honest.close()
        secured.coordinator.close()


def test_a_secure_directory_that_is_incomplete_or_not_ours_is_a_clear_error(tmp_path, secure_dir):
    with pytest.raises(SecureError, match="does not exist"):
        config_file(tmp_path, "worker")
    with pytest.raises(SecureError, match="already holds a CA"):
        init(secure_dir, ["127.0.0.1"])
    part = tmp_path / "part"
    init(part, ["127.0.0.1"])
    (part / "worker.key").unlink()
    with pytest.raises(SecureError, match=r"worker\.key is missing"):
        config_file(part, "worker")


def test_the_secure_commands_explain_what_is_wrong(tmp_path):
    from typer.testing import CliRunner

    from app.cli import app

    runner = CliRunner()
    made = runner.invoke(app, ["secure", "init", str(tmp_path / "s"), "--host", "coord.lan"])
    assert made.exit_code == 0 and "worker.json5" in made.output
    assert "tls/coord.lan:7447" in (tmp_path / "s" / "worker.json5").read_text()
    again = runner.invoke(app, ["secure", "init", str(tmp_path / "s")])
    assert again.exit_code == 2 and "already holds a CA" in again.output
    missing = runner.invoke(app, ["worker", "--secure", str(tmp_path / "nowhere")])
    assert missing.exit_code == 2 and "farm secure init" in missing.output
    both = runner.invoke(
        app,
        ["worker", "--secure", str(tmp_path / "s"), "--zenoh-config", str(tmp_path / "s" / "worker.json5")],
    )
    assert both.exit_code == 2 and "not both" in both.output
