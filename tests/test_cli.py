import re
import subprocess
import sys
import time
from pathlib import Path

from typer.testing import CliRunner

from app.cli import app

ROOT = Path(__file__).parent.parent


def test_evaluate_prints_fitness_of_random_genomes():
    result = CliRunner().invoke(
        app, ["evaluate", "--config", str(ROOT / "configs/leg.toml"), "-n", "3", "--seed", "4"]
    )
    assert result.exit_code == 0, result.output
    rows = [line for line in result.output.splitlines() if re.match(r"^\s+\d+\s+\d+\.\d+", line)]
    assert len(rows) == 3
    assert "best fitness" in result.output


def test_bad_config_is_a_clear_error_not_a_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim]\ndt = -1\n")
    result = CliRunner().invoke(app, ["evaluate", "--config", str(bad)])
    assert result.exit_code == 2
    assert "[sim] dt: -1.0 is outside the allowed range" in result.output
    assert "Traceback" not in result.output


def test_farm_command_runs_as_a_subprocess():
    out = subprocess.run(
        [sys.executable, "-m", "app", "evaluate", "-n", "2", "--length", "5"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert "best fitness" in out.stdout


def test_coordinator_with_local_workers_runs_a_whole_evolution(tmp_path):
    """... and, asked to (``verify_local_workers``), checks its own workers' results as a stranger's:
    the same build on one host agrees with itself (tests/test_verify.py has the default, unchecked)."""
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(
        (ROOT / "configs/smoke.toml").read_text().replace("max_tournaments = 1000", "max_tournaments = 200")
        + "\n[farm]\nverify_local_workers = true\n"
    )
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "app",
            "coordinator",
            "--config",
            str(cfg),
            "--local-workers",
            "2",
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert out.returncode == 0, out.stderr
    assert re.search(r"done: \d+ evaluations, 200 tournaments .* by 2 workers", out.stdout), out.stdout
    assert re.search(r"best fitness \d+\.\d+ \(complete evaluation; [\d.]+ mm RMS\)", out.stdout)
    assert "Traceback" not in out.stderr
    checks = re.search(r"verified (\d+) of (\d+) checked results, convicted 0", out.stdout)
    assert checks and int(checks[1]) > 0, out.stdout  # held, checked by the other, agreed


def test_worker_refuses_slots_without_fake_evaluation():
    result = CliRunner().invoke(app, ["worker", "--slots", "4"])
    assert result.exit_code == 2 and "--slots needs --fake-eval-time" in result.output


def test_only_an_unsecured_runs_local_workers_get_identities_of_the_coordinators_making(monkeypatch):
    """Unsecured, each local worker gets an identity made here, in its environment, and its id is the
    one the coordinator trusts; a secured one keeps its bundle's, which may be on other hosts too:
    no id to trust, nothing in its environment."""
    from pathlib import Path

    import app.local_processes as local
    import app.secure
    from farm.auth import parse_identity
    from farm.config import load_config

    started = []

    def start(cmd, name, stdout=None, nice=0, env=None):
        started.append((cmd, env))
        return local.LocalProcess(None, None)  # type: ignore[arg-type]  # nothing runs

    monkeypatch.setattr(local, "start_local_process", start)
    monkeypatch.setattr(app.secure, "worker_bundles", lambda d: [Path("w0"), Path("w1")])
    cfg = load_config(ROOT / "configs/smoke.toml")
    plain = local.start_local_workers(cfg, 2, "tcp/127.0.0.1:1", "run")
    ids = [parse_identity(env["LEGFARM_WORKER_IDENTITY"], "env").id for _, env in started]
    assert [p.worker_id for p in plain] == ids and len(set(ids)) == 2
    started.clear()
    secured = local.start_local_workers(cfg, 2, "tls/localhost:1", "run", secure=Path("s"))
    assert [p.worker_id for p in secured] == [None, None] and [env for _, env in started] == [None, None]
    assert all("--secure" in cmd for cmd, _ in started)


def test_a_worker_given_a_bad_identity_in_its_environment_says_so_and_exits_2():
    """LEGFARM_WORKER_IDENTITY (a coordinator's local worker): garbage, or another's id, is refused by
    name before the worker joins anything; one identity is one process."""
    from farm.auth import identity_text, new_identity

    other = new_identity("w")
    stolen = f"{new_identity('w').id} {identity_text(other).split()[1]}"
    for value, said in (("not an identity", "expected an id and 64 hex digits"), (stolen, "is not the id")):
        result = CliRunner().invoke(app, ["worker"], env={"LEGFARM_WORKER_IDENTITY": value})
        assert result.exit_code == 2 and "error: LEGFARM_WORKER_IDENTITY: " in result.output, result.output
        assert said in result.output and "Traceback" not in result.output
    result = CliRunner().invoke(
        app, ["worker", "--procs", "2"], env={"LEGFARM_WORKER_IDENTITY": identity_text(other)}
    )
    assert result.exit_code == 2 and "run it with --procs 1" in result.output


def test_a_farm_run_whose_tasks_are_all_refused_ends_with_a_clear_error(tmp_path):
    from farmkit import ScriptedWorker, free_port

    cfg = tmp_path / "stall.toml"
    cfg.write_text((ROOT / "configs/smoke.toml").read_text() + "\n[farm]\nmax_attempts = 1\n")
    port = free_port()
    coordinator = subprocess.Popen(
        [sys.executable, "-m", "app", "coordinator", "--config", str(cfg),
         "--listen", f"tcp/127.0.0.1:{port}", "-o", str(tmp_path / "stall.mcap"), "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    liar = None
    try:
        deadline = time.monotonic() + 30
        while liar is None and time.monotonic() < deadline:
            try:
                liar = ScriptedWorker(f"tcp/127.0.0.1:{port}", None, lambda task: "no").start()
            except Exception:  # the coordinator is not listening yet
                time.sleep(0.2)
        _, err = coordinator.communicate(timeout=120)
    finally:
        if coordinator.poll() is None:
            coordinator.kill()
        if liar is not None:
            liar.close()
    assert coordinator.returncode == 1, err
    assert "error: the run stalled and was stopped: the last 60 evaluations were all lost" in err
    assert "Traceback" not in err
    from record.reader import load_run, summary

    info = summary(load_run(tmp_path / "stall.mcap"))  # the record is complete, and says why
    assert info["complete_file"] and "all lost or refused" in info["stalled"]


def test_an_inprocess_run_of_diverging_simulations_ends_with_a_clear_error(tmp_path, monkeypatch):
    import importlib

    import numpy as np

    sim_evaluate = importlib.import_module("sim.evaluate")  # the module: sim.evaluate is also the function
    real = sim_evaluate.force_table
    # PyBullet fed NaN torques diverges for real; evaluate must refuse the result, never tell a NaN
    monkeypatch.setattr(sim_evaluate, "force_table", lambda *a: real(*a) * np.nan)
    path = tmp_path / "nan.mcap"
    result = CliRunner().invoke(
        app, ["coordinator", "-c", str(ROOT / "configs/smoke.toml"), "--inprocess", "-o", str(path), "-q"]
    )
    assert result.exit_code == 1
    assert "the run stalled and was stopped: the last 60 evaluations were all lost" in result.output
    from record.reader import load_run

    run = load_run(path)
    assert len(run) == 0 and run.events["refused"] == 60 and run.events["lost"] == 60


def test_a_bad_locator_is_named_for_every_role_not_a_traceback():
    """--connect, --listen and --recorder-connect take Zenoh locators: a bad one is a usage error
    naming the option and the value, before anything opens (Zenoh's own error came as a traceback
    from deep inside the worker, recorder and router)."""
    cases = [
        ["worker", "--connect", "nonsense"],
        ["worker", "--connect", "tcp/127.0.0.1:1", "--recorder-connect", "tcp127.0.0.1"],
        ["recorder", "--connect", "tcp/127.0.0.1:1", "--listen", "nonsense"],
        ["router", "--listen", "::7447"],
        ["coordinator", "--config", str(ROOT / "configs/smoke.toml"), "--connect", ""],
    ]
    for args in cases:
        result = CliRunner().invoke(app, args)
        bad_option = args[-2]
        assert result.exit_code == 2, (args, result.output)
        assert f"Invalid value for '{bad_option}'" in result.output, result.output
        text = " ".join(result.output.replace("│", " ").split())  # rich's box, unwrapped
        assert f"{args[-1]!r} is not a Zenoh locator" in text, result.output
        assert "Traceback" not in result.output


def test_a_good_locator_passes_the_check():
    from farm.bus import locator_problem

    for good in ("tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tls/localhost:7447", "udp/10.0.0.5:7447"):
        assert locator_problem(good) is None
    assert "must be of the form" in (locator_problem("10.0.0.5:7447") or "")
