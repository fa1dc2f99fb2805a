"""End-to-end report building over fixture run and study directories."""

import json
import re

import pytest
from rich.console import Console

from recoverfly.errors import DataError, MissingPrerequisite, UserError
from recoverfly.report.build import report
from report_runs import episodes, make_ablation_study, write_eval, write_stage


@pytest.fixture
def run_dir(tmp_path):
    run = tmp_path / "runs" / "tiny"
    write_eval(run, "expert", episodes(lambda s, i, seed: True))
    write_eval(run, "random", episodes(lambda s, i, seed: False))
    write_eval(run, "init", episodes(lambda s, i, seed: i == 0))
    write_eval(run, "final", episodes(lambda s, i, seed: i < 2 or (i == 2 and seed == 42)))
    write_stage(run, "stage1", [0.1, 0.2], {"collision": 2, "success": 1})
    write_stage(run, "stage2", [0.3], {"stuck": 1}, pool=[
        {"task_id": "t", "scene": "s0", "failure": "stuck", "state": "solved", "attempts": 1}])
    (run / "data").mkdir()
    (run / "data" / "manifest.json").write_text(json.dumps(
        {"splits": {"train": {"per_scene": {"s0": 30, "s1": 3}}}, "scenes": []}))
    return run


def test_main_report_numbers_and_missing_policy_named(run_dir, tmp_path):
    out = tmp_path / "out"
    paths = report("main", [run_dir], out, console=Console(record=True, width=300))
    names = sorted(p.name for p in paths)
    assert names == sorted([f"main_{s}.{f}" for s in ("seen", "unseen-map", "unseen-object", "differences")
                            for f in ("md", "tex", "csv")] + ["main_differences_forest.png", "split_sr.png",
                                                              "metrics.json"])
    md = (out / "main_seen.md").read_text()
    # final: SR per seed 50, 75, 50 -> mean 58.33 (per task 100, 100, 33.3, 0); init 25 on every seed
    final = next(l for l in md.splitlines() if l.startswith("| RecoverFly |")).split(" | ")
    low, high = map(float, re.fullmatch(r"\*\*58\.33\*\* \[(\S+), (\S+)\]", final[2]).groups())
    assert low < 58.33 < high and high <= 100.0
    saved = json.loads((out / "metrics.json").read_text())["main_seen"]["final/seen/full/SR"]
    assert (round(saved["low"], 2), round(saved["high"], 2)) == (low, high) and saved["n_tasks"] == 4
    init = next(l for l in md.splitlines() if l.startswith("| BC init (AerialVLA analogue) |")).split(" | ")
    assert init[2].startswith("<u>25.00</u> [0.00, ")
    expert = next(l for l in md.splitlines() if l.startswith("| Expert (privileged) |"))
    assert "100.00 [100.00, 100.00]" in expert and "**" not in expert
    assert f"Fixed Action — missing: {run_dir / 'eval' / 'fixed' / 'metrics.json'}" in md
    assert "test tasks resampled with replacement" in md
    diff = (out / "main_differences.md").read_text()
    row = next(l for l in diff.splitlines() if l.startswith("| RecoverFly − BC init: SR |")).split(" | ")
    assert re.fullmatch(r"\+33\.33 \[\S+, \S+\] p \d\.\d{3}", row[1])  # 58.33 - 25.00 on the same tasks


def test_main_report_without_any_eval_raises(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(MissingPrerequisite, match="no evaluation results"):
        report("main", [tmp_path / "empty"], tmp_path / "out")


def test_ablation_report_names_missing_variant(tmp_path):
    study = make_ablation_study(tmp_path)
    report("ablations", [study], tmp_path / "out", formats=["md"])
    md = (tmp_path / "out" / "ablations.md").read_text()
    assert f"ID 3 — missing: {study / 'id3' / 'eval' / 'final' / 'metrics.json'}" in md
    row = next(l for l in md.splitlines() if l.startswith("| ID 1 |")).split(" | ")
    assert row[1:3] == ["×", "×"] and row[3] == "**50.00** [0.00, 100.00] (+25.00 ↑)"   # mean [CI] (change)
    assert re.fullmatch(r"\*\*50\.00\*\* \[\S+, \S+\] \(\+25\.00 ↑\) \|", row[6])  # Avg.: splits stratified
    assert "- Full-split SR in %: mean over evaluation seeds 1, 42, 12345" in md
    diffs = (tmp_path / "out" / "ablations_differences.md").read_text()
    assert "| ID 2 − ID 1 | +0.00 [" in diffs      # 0 and 2 solved instead of 0 and 1
    assert "ID 3 − ID 2 | – | – |" in diffs        # ID 3 has episodes but no metrics: not compared
    assert (tmp_path / "out" / "figures" / "ablations_differences_forest.png").is_file()
    row3 = next(l for l in md.splitlines() if l.startswith("| ID 3 |"))
    assert row3.count("–") == 4
    assert not (tmp_path / "out" / "ablations.tex").exists()


def test_replay_report_from_study(tmp_path):
    study = make_ablation_study(tmp_path)
    report("replay", [study], tmp_path / "out", formats=["md", "csv"])
    md = (tmp_path / "out" / "ablations_replay.md").read_text()
    assert "ID 1 → ID 2" in md
    assert "| Seen | 3 | 3 | 3 | 3 | +0 | 50.00 | 50.00 | +0.00 |" in md
    assert "| All Splits | 9 | 9 | 9 | 9 | +0 | 50.00 | 50.00 | +0.00 |" in md
    # Figures 6 and 7 of the replay-enabled variant's training
    assert (tmp_path / "out" / "figures" / "failure_events.png").stat().st_size > 0
    assert (tmp_path / "out" / "figures" / "replay_pool.png").stat().st_size > 0


def test_replay_report_missing_episodes_named(tmp_path, run_dir):
    other = tmp_path / "other"
    other.mkdir()
    report("replay", [run_dir, other], tmp_path / "out", formats=["md"])
    md = (tmp_path / "out" / "replay.md").read_text()
    assert f"missing: {other / 'eval' / 'final' / 'episodes.jsonl'}" in md
    assert "| Seen | – | – |" in md


def test_sampling_report_names_fewer_seeds(tmp_path):
    study = tmp_path / "samp"
    study.mkdir()
    (study / "study.json").write_text(json.dumps({"study": "sampling", "variants": [
        {"name": "uniform", "label": "Uniform Sampling"}, {"name": "two", "label": "Two-Stage Curriculum"}]}))
    write_eval(study / "uniform", "final", episodes(lambda s, i, seed: i == 0, seeds=(1, 42)))
    write_eval(study / "two", "final", episodes(lambda s, i, seed: i < 3))
    report("sampling", [study], tmp_path / "out", formats=["md"])
    md = (tmp_path / "out" / "sampling.md").read_text()
    assert "Uniform Sampling — 2 of 3 seeds (missing seed 12345)" in md
    assert "| Two-Stage Curriculum | **75.00** [25.00, 100.00] | **75.00** [25.00, 100.00] | **75.00** [25.00, 100.00] |" in md


def test_all_report_embeds_tables_and_figures(tmp_path, run_dir):
    make_ablation_study(run_dir / "studies")
    ppo = run_dir / "studies" / "ppo"
    ppo.mkdir()
    (ppo / "study.json").write_text(json.dumps({"study": "ppo", "variants": [
        {"name": "seq", "label": "Sequence-Level PPO"}, {"name": "tok", "label": "Token-Level PPO"}]}))
    for name, pat in (("seq", lambda s, i, seed: i == 0), ("tok", lambda s, i, seed: i < 2)):
        write_eval(ppo / name, "final", episodes(pat))
        write_stage(ppo / name, "stage1", [0.0, 0.5], {})
    out = tmp_path / "report"
    paths = report("all", [run_dir], out)
    text = (out / "report.md").read_text()
    for fig in ("figures/failure_events.png", "figures/replay_pool.png", "figures/scene_distribution.png",
                "figures/ppo/ppo_returns.png"):
        assert f"]({fig})" in text
        assert (out / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "**Comparison on the Test Seen set**" in text and "**Incremental ablation" in text
    assert "| Seen | 25.00 [0.00, 75.00] | **50.00** [0.00, 100.00] |" in text
    for fig in ("figures/learning_curves.png", "figures/split_sr.png", "figures/main_differences_forest.png"):
        assert f"]({fig})" in text and (out / fig).stat().st_size > 0
    assert "**The paper's claims at this benchmark's power**" in text
    claims = (out / "claims.md").read_text()
    assert "| Token-level PPO beats sequence-level PPO |" in claims
    assert "no trajectory figure: the episodes hold no `trajectory` field" in text
    assert "ID 3 — missing:" in text
    for name in ("main_seen", "ablations", "ablations_replay", "ppo"):
        assert (out / f"{name}.tex").is_file() and (out / f"{name}.csv").is_file()
    assert out / "report.md" in paths


def test_bad_inputs(tmp_path, run_dir):
    with pytest.raises(UserError, match="unknown report"):
        report("nope", [run_dir], tmp_path)
    with pytest.raises(UserError, match="format"):
        report("main", [run_dir], tmp_path, formats=["pdf"])
    with pytest.raises(MissingPrerequisite, match="study.json"):
        report("ablations", [run_dir], tmp_path)
    with pytest.raises(MissingPrerequisite, match="not found"):
        report("main", [tmp_path / "absent"], tmp_path)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "study.json").write_text(json.dumps({"study": "weird", "variants": []}))
    with pytest.raises(DataError, match="study kind"):
        report("all", [bad], tmp_path / "o")
    (run_dir / "eval" / "init" / "metrics.json").write_text("{broken")
    with pytest.raises(DataError, match="not valid JSON"):
        report("main", [run_dir], tmp_path / "o2")


def test_configured_seeds_flag_a_run_with_fewer(tmp_path):
    run = tmp_path / "run"
    write_eval(run, "final", episodes(lambda s, i, seed: i == 0, seeds=(1,)))
    report("main", [run], tmp_path / "a", formats=["md"])
    assert "seeds (missing" not in (tmp_path / "a" / "main_seen.md").read_text()   # nothing to compare
    report("main", [run], tmp_path / "b", formats=["md"], seeds=[1, 42, 12345])
    md = (tmp_path / "b" / "main_seen.md").read_text()
    assert "RecoverFly — 1 of 3 seeds (missing seed 42, 12345)" in md
    assert "| RecoverFly | **62.75** [" in md      # one evaluation seed: an interval over tasks, no ±


def test_seed_on_part_of_the_split_is_named_not_averaged(tmp_path):
    run = tmp_path / "run"
    write_eval(run, "init", episodes(lambda s, i, seed: i == 0))
    # final: seed 42 was interrupted after 1 of the 4 episodes of each split (a success)
    partial = [r for r in episodes(lambda s, i, seed: i < 2)
               if r["seed"] != 42 or r["episode_id"].endswith("-0")]
    write_eval(run, "final", partial)
    report("main", [run], tmp_path / "out", formats=["md"], seeds=[1, 42, 12345])
    md = (tmp_path / "out" / "main_seen.md").read_text()
    assert "RecoverFly — incomplete seed 42 (1 of 4 episodes) left out of the mean" in md
    final = next(l for l in md.splitlines() if l.startswith("| RecoverFly |")).split(" | ")
    assert final[2].startswith("**50.00** [")  # seeds 1 and 12345; with seed 42's 100% it would be 66.67


def test_scene_distribution_follows_the_runs_data_dir(tmp_path, run_dir):
    """A run made with `data.dir` elsewhere: the report reads the dataset that the run's saved
    config.yaml names (the pipeline and every command save it), not RUN/data."""
    import yaml

    elsewhere = tmp_path / "shared-data"
    (run_dir / "data").rename(elsewhere)
    (run_dir / "init").mkdir()
    (run_dir / "init" / "config.yaml").write_text(yaml.safe_dump({"data": {"dir": str(elsewhere)}}))
    out = tmp_path / "report"
    report("all", [run_dir], out)
    text = (out / "report.md").read_text()
    assert "](figures/scene_distribution.png)" in text and "missing:" not in text.split("Training")[-1]
    (run_dir / "init" / "config.yaml").write_text(yaml.safe_dump({"data": {"dir": str(tmp_path / "nowhere")}}))
    report("all", [run_dir], tmp_path / "report2")
    assert f"missing: {tmp_path / 'nowhere' / 'manifest.json'}" in (tmp_path / "report2" / "report.md").read_text()


def test_sweep_report_compares_every_setting_with_init(tmp_path):
    study = tmp_path / "sweep"
    study.mkdir()
    (study / "study.json").write_text(json.dumps({"study": "val_sweep", "kind": "sweep", "variants": [
        {"name": "a", "label": "lr 1e-3"}, {"name": "b", "label": "lr 2e-3"}]}))
    write_eval(study / "init", "init", episodes(lambda s, i, seed: i == 0))
    write_eval(study / "a", "final", episodes(lambda s, i, seed: i < 2))
    write_eval(study / "b", "final", episodes(lambda s, i, seed: False))
    (study / "a" / "stage1").mkdir()
    (study / "a" / "stage1" / "log.jsonl").write_text(
        "".join(json.dumps({"train/explained_variance": v}) + "\n" for v in (0.125, -0.5)))
    report("sweep", [study], tmp_path / "out", formats=["md"])
    md = (tmp_path / "out" / "val_sweep_sweep.md").read_text()
    assert "| BC init (AerialVLA analogue) | 25.00 [" in md
    assert re.search(r"\| lr 1e-3 \| \*\*50\.00\*\* \[\S+, \S+\] \(\+25\.00 ↑\)", md)
    assert re.search(r"\| lr 2e-3 \| <u>0\.00</u> \[0\.00, 0\.00\] \(-25\.00 ↓\)", md)
    diffs = (tmp_path / "out" / "val_sweep_differences.md").read_text()
    assert "| lr 1e-3 − BC init (AerialVLA analogue) | +25.00 [" in diffs
    assert "| lr 2e-3 − BC init (AerialVLA analogue) | -25.00 [" in diffs
    assert "- lr 1e-3: critic explained variance per update 0.12, -0.50 (training rollouts" in md
    assert "lr 2e-3: critic" not in md  # no log, no line


def test_report_says_the_runs_scale(tmp_path, run_dir):
    """report.md names the run's preset and episode counts next to the paper's, so a small run
    reads as one; a run that saved no config.yaml gets no such line."""
    import yaml

    report("all", [run_dir], tmp_path / "bare")
    assert "small-scale" not in (tmp_path / "bare" / "report.md").read_text()
    (run_dir / "config.yaml").write_text(yaml.safe_dump({"preset": "quickstart", "eval": {"seeds": [1]}}))
    counts = {"train": 791, "test-seen": 60, "test-unseen-map": 20, "test-unseen-object": 20, "val": 40}
    manifest = json.loads((run_dir / "data" / "manifest.json").read_text())
    for split, n in counts.items():
        manifest["splits"].setdefault(split, {})["count"] = n
    (run_dir / "data" / "manifest.json").write_text(json.dumps(manifest))
    report("all", [run_dir], tmp_path / "report")
    text = (tmp_path / "report" / "report.md").read_text()
    line = ("A small-scale run: preset `quickstart`, 791 training episodes (10% of the paper's 7922), test episodes "
            "per evaluation seed 60 / 20 / 20 (seen / unseen map / unseen object; the paper's 1418 / 958 / 629), "
            "1 evaluation seed.")
    assert f"## Main results ({run_dir})\n\n{line}\n" in text
    del manifest["splits"]["train"]["count"]
    (run_dir / "data" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match="no per-split episode counts"):
        report("all", [run_dir], tmp_path / "report3")


def test_a_sweep_on_val_compares_on_val(tmp_path):
    def val_only(pattern):
        return [dict(r, split="val", episode_id=r["episode_id"].replace("test-seen", "val"))
                for r in episodes(pattern) if r["split"] == "test-seen"]

    study = tmp_path / "sweep"
    study.mkdir()
    (study / "study.json").write_text(json.dumps({"study": "val_sweep", "kind": "sweep", "variants": [
        {"name": "a", "label": "lr 1e-3"}]}))
    write_eval(study / "init", "init", val_only(lambda s, i, seed: i == 0))
    write_eval(study / "a", "final", val_only(lambda s, i, seed: i < 3))
    report("sweep", [study], tmp_path / "out", formats=["md"])
    diffs = (tmp_path / "out" / "val_sweep_differences.md").read_text()
    header = next(l for l in diffs.splitlines() if l.startswith("| Comparison"))
    assert header == "| Comparison | Val |"
    assert re.search(r"\| lr 1e-3 − BC init \(AerialVLA analogue\) \| \+50\.00 \[\S+, \S+\] p \d\.\d{3} \|", diffs)
    table = (tmp_path / "out" / "val_sweep_sweep.md").read_text()
    header = next(l for l in table.splitlines() if l.startswith("| Setting"))
    assert header == "| Setting | Val |"  # no empty test-split columns for a val-only sweep
    assert "no results" not in table
