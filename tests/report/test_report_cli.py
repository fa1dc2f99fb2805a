"""`recoverfly report KIND` with no directories reads the preset's default locations."""

from typer.testing import CliRunner

from recoverfly.cli import app
from report_runs import make_ablation_study

runner = CliRunner()


def test_report_ablations_without_dirs_reads_run_dir_studies(tmp_path):
    run = tmp_path / "run"
    study = make_ablation_study(run / "studies")
    study.rename(run / "studies" / "ablations")
    out = tmp_path / "out"
    res = runner.invoke(app, ["report", "ablations", "-c", "tiny", "--set", f"run.dir={run}", "--out", str(out)])
    assert res.exit_code == 0, res.output
    md = (out / "ablations.md").read_text()
    assert "| ID 1 |" in md and "| ID 2 |" in md
    assert f"ID 3 — missing: {run / 'studies' / 'ablations' / 'id3' / 'eval' / 'final' / 'metrics.json'}" in md
    res = runner.invoke(app, ["report", "replay", "-c", "tiny", "--set", f"run.dir={run}", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "ID 1 → ID 2" in (out / "ablations_replay.md").read_text()


def test_report_without_study_names_the_missing_directory(tmp_path):
    res = runner.invoke(app, ["report", "ablations", "-c", "tiny", "--set", f"run.dir={tmp_path}"])
    assert res.exit_code == 2
    assert str(tmp_path / "studies" / "ablations") in res.stderr and "recoverfly study --study ablations" in res.stderr
    res = runner.invoke(app, ["report", "replay", "-c", "tiny", "--set", f"run.dir={tmp_path}"])
    assert res.exit_code == 2 and "recoverfly study --study ablations" in res.stderr  # replay reads ID 1 -> 2
