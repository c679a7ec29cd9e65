"""farm sweep: plans from the command line and from experiment files, runs through the real runners,
picked up where they stopped, and compared from their MCAP records."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from app.cli import app
from app.sweep import SweepError, finished, grid, load_sweep, parse_value, run_sweep

ROOT = Path(__file__).parent.parent
SMOKE = ROOT / "configs" / "smoke.toml"


def test_set_values_are_read_as_toml_and_make_a_grid():
    assert [parse_value(v) for v in ("0.4", "true", "spline", '"x,y"', "[1, 2]")] == [
        0.4,
        True,
        "spline",
        "x,y",
        [1, 2],
    ]
    settings = grid(["engine.queue_fraction=0.2,0.8", "run.genome=instructions,spline"])
    assert [s.name for s in settings] == [
        "queue_fraction=0.2,genome=instructions",
        "queue_fraction=0.2,genome=spline",
        "queue_fraction=0.8,genome=instructions",
        "queue_fraction=0.8,genome=spline",
    ]
    assert settings[1].overrides == {"engine.queue_fraction": 0.2, "run.genome": "spline"}


@pytest.mark.parametrize(
    ("sets", "message"),
    [
        (["queue_fraction=0.2"], "must be section.key"),
        (["engine.queue_fraction"], "expected section.key=value"),
        (["engine.queue_fraction=0.2,,0.4"], "an empty value"),
        (["engine.queue_fractio=0.2"], r"\[engine\] queue_fractio: unknown key"),
        (["engine.queue_fraction=1.5"], r"queue_fraction: 1.5 is outside the allowed range"),
        (["run.genome=trees"], r"\[run\] genome: 'trees' is not one of"),
        (["nosuch.key=1"], r"\[nosuch\]: unknown section"),
        (["run.seed=7,8"], "run.seed is the sweep's to set"),
        (["engine.max_evaluations=5"], "set by the sweep's budget"),
    ],
)
def test_bad_settings_are_refused_before_anything_runs(sets, message, tmp_path):
    with pytest.raises(SweepError, match=message):
        load_sweep(SMOKE, sets, budget_evaluations=100)
    out = tmp_path / "never"
    args = ["sweep", str(SMOKE), *(f"--set={s}" for s in sets), "--budget-evaluations", "100", "-o", str(out)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2 and "error:" in result.output and "Traceback" not in result.output
    assert not out.exists()


def test_experiment_files_are_checked(tmp_path):
    exp = tmp_path / "exp.toml"
    exp.write_text('[sweep]\nbase = "nowhere.toml"\n[[sweep.settings]]\nname = "a"\n')
    with pytest.raises(SweepError, match="base must name a run configuration"):
        load_sweep(exp)
    exp.write_text(f'[sweep]\nbase = "{SMOKE}"\nseeds = 0\n[[sweep.settings]]\nname = "a"\n')
    with pytest.raises(SweepError, match="seeds = 0 must be an integer of at least 1"):
        load_sweep(exp)
    exp.write_text(f'[sweep]\nbase = "{SMOKE}"\nbudget = 5\n')
    with pytest.raises(SweepError, match=r"\[sweep\] budget: unknown key"):
        load_sweep(exp)
    exp.write_text(f'[sweep]\nbase = "{SMOKE}"\n[[sweep.settings]]\nname = "a"\n"engine.population" = 2\n')
    with pytest.raises(SweepError, match=r"setting 'a': \[engine\] population: 2 is outside"):
        load_sweep(exp)
    for path in sorted((ROOT / "configs" / "experiments").glob("*.toml")):
        sweep = load_sweep(path)  # every shipped experiment builds, in full and in its quick form
        assert len(sweep.settings) >= 2 and len(sweep.seeds) >= 5, path
        quick = load_sweep(path, quick=True)
        assert len(quick.settings) == len(quick.seeds) == 2 and quick.budget_evaluations == 400
    exp.write_text(f'[sweep]\nbase = "{SMOKE}"\nbudget_evaluations = 900\n[[sweep.settings]]\nname = "a"\n')
    replaced = load_sweep(exp, budget_seconds=5.0)  # the command line's budget replaces the file's
    assert (replaced.budget_seconds, replaced.budget_evaluations) == (5.0, 0)
    exp.write_text(f'[sweep]\nbase = "{SMOKE}"\n[[sweep.settings]]\nname = ".."\n')
    with pytest.raises(SweepError, match="cannot be a folder of its own"):
        load_sweep(exp)


def test_a_sweep_runs_records_compares_and_picks_up_where_it_stopped(tmp_path):
    out = tmp_path / "sweep"
    args = [
        "sweep", str(SMOKE), "--seeds", "2", "--set", "engine.queue_fraction=0.5,1.0",
        "--budget-evaluations", "120", "--inprocess", "-o", str(out),
    ]  # fmt: skip
    first = CliRunner().invoke(app, args)
    assert first.exit_code == 0, first.output
    files = sorted(out.glob("*/*.mcap"))
    assert [f.relative_to(out).as_posix() for f in files] == [
        f"queue_fraction={q}/{seed}.mcap" for q in ("0.5", "1.0") for seed in (1, 2)
    ]
    assert all(finished(f) for f in files)
    summary = (out / "summary.md").read_text()
    assert "| queue_fraction=0.5 | 2 |" in summary and "evaluations to 0.1" in summary
    for png in ("best_vs_evaluations.png", "best_vs_seconds.png", "steps_per_evaluation.png"):
        assert (out / png).stat().st_size > 10_000
    # run again: nothing left to do
    again = CliRunner().invoke(app, args)
    assert "4 runs, 4 already finished" in again.output and "[" not in again.output.split("\n")[1]
    # a run an interruption left half written is run again, the others are kept
    victim = out / "queue_fraction=1.0" / "2.mcap"
    victim.write_bytes(victim.read_bytes()[:5000])
    kept = (out / "queue_fraction=0.5" / "1.mcap").stat().st_mtime_ns
    third = CliRunner().invoke(app, args)
    assert "3 already finished" in third.output and "left unfinished: running it again" in third.output
    assert finished(victim) and (out / "queue_fraction=0.5" / "1.mcap").stat().st_mtime_ns == kept
    # more seeds of the same sweep go on from there; another plan in the same folder is refused
    more = CliRunner().invoke(app, [*args[:3], "3", *args[4:]])
    assert more.exit_code == 0 and "6 runs, 4 already finished" in more.output
    other = CliRunner().invoke(app, [*args[:-3], "--budget-evaluations", "90", "--inprocess", "-o", str(out)])
    assert other.exit_code == 2 and "holds a sweep with another plan" in other.output
    # a run file from another configuration is never counted as this sweep's
    plan = json.loads((out / "sweep.json").read_text())
    (out / "sweep.json").unlink()
    CliRunner().invoke(app, ["sweep", str(SMOKE), "--seeds", "1", "--budget-evaluations", "60", "--inprocess",
                             "-o", str(tmp_path / "elsewhere")])  # fmt: skip
    (out / "queue_fraction=0.5" / "1.mcap").write_bytes(
        (tmp_path / "elsewhere" / "base" / "1.mcap").read_bytes()
    )
    (out / "sweep.json").write_text(json.dumps({"plan": plan["plan"]}))
    mixed = CliRunner().invoke(app, args)
    assert mixed.exit_code == 2 and "was made with another configuration (its engine differs" in mixed.output
    (out / "sweep.json").write_text("{not json")
    broken = CliRunner().invoke(app, args)
    assert broken.exit_code == 2 and "sweep.json cannot be read" in broken.output


def test_a_sweep_runs_through_the_real_farm(tmp_path):
    out = tmp_path / "farm"
    sweep = load_sweep(
        SMOKE, ["engine.bound=false,true"], seeds=1, budget_evaluations=150, runner="farm", workers=1
    )
    lines = []
    paths = run_sweep(sweep, out, echo=lines.append)
    assert [p.relative_to(out).as_posix() for p in paths] == ["bound=false/1.mcap", "bound=true/1.mcap"]
    assert all(finished(p) for p in paths) and "[2/2]" in lines[-1]
    from record.reader import load_run

    run = load_run(paths[1])
    assert set(run.workers) - {"cache"} and "inprocess" not in run.workers  # a real worker evaluated them
    assert json.loads(run.metadata["config"]["engine"])["bound"] is True


def test_farm_sweep_is_a_command(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "app", "sweep", str(SMOKE), "--seeds", "1", "--budget-evaluations", "60",
         "--inprocess", "-o", str(tmp_path / "s")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "| base | 1 |" in out.stdout and (tmp_path / "s" / "base" / "1.mcap").exists()
