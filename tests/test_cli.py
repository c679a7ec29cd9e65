import re
import subprocess
import sys
from pathlib import Path

from typer.testing import CliRunner

from farm.cli import app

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
        [sys.executable, "-m", "farm", "evaluate", "-n", "2", "--length", "5"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert "best fitness" in out.stdout


def test_coordinator_with_local_workers_runs_a_whole_evolution(tmp_path):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(
        (ROOT / "configs/smoke.toml").read_text().replace("max_tournaments = 1000", "max_tournaments = 200")
    )
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "farm",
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


def test_worker_refuses_slots_without_fake_evaluation():
    result = CliRunner().invoke(app, ["worker", "--slots", "4"])
    assert result.exit_code == 2 and "--slots needs --fake-eval-time" in result.output
