"""`run_study`: a study's shared `set` reaches every variant (a variant's own keys win) and its
`kind` picks the report layout; the variants run without training anything here."""

import json

import pytest

from recoverfly import pipeline
from recoverfly.config import load_config


@pytest.fixture
def calls(tmp_path, monkeypatch):
    studies = tmp_path / "studies"
    studies.mkdir()
    (studies / "mine.yaml").write_text(
        "study: mine\nkind: sweep\nset: {ppo.policy_lr: 1.0e-3, ppo.global_batch: 16}\nvariants:\n"
        "  - {name: a, set: {}}\n  - {name: b, label: B, set: {ppo.policy_lr: 2.0e-3}}\n")
    monkeypatch.setattr(pipeline, "STUDIES_DIR", studies)
    seen = {"variants": [], "report": []}
    monkeypatch.setattr("recoverfly.data.prepare.prepare_data", lambda cfg: None)
    monkeypatch.setattr("recoverfly.rl.bc.pretrain", lambda cfg, **k: tmp_path / "init")
    monkeypatch.setattr(pipeline, "train_and_evaluate", lambda cfg, d, init: seen["variants"].append((d.name, cfg)))
    monkeypatch.setattr(pipeline, "evaluate_fresh", lambda cfg, policy, out: {})
    monkeypatch.setattr(pipeline, "build_report", lambda cfg, kind, dirs, out: seen["report"].append(kind))
    return seen


def test_study_set_reaches_every_variant_and_kind_picks_the_report(calls, tmp_path):
    cfg = load_config("tiny", [f"run.dir={tmp_path / 'run'}"])
    study_dir = pipeline.run_study(cfg, "mine")
    (a, cfg_a), (b, cfg_b) = calls["variants"]
    assert (a, cfg_a.ppo.policy_lr, cfg_a.ppo.global_batch) == ("a", 1e-3, 16)
    assert (b, cfg_b.ppo.policy_lr, cfg_b.ppo.global_batch) == ("b", 2e-3, 16)
    assert cfg_b.data_dir == cfg.data_dir and cfg_b.run_dir == study_dir / "b"
    assert calls["report"] == ["sweep"]
    written = json.loads((study_dir / "study.json").read_text())
    assert written["kind"] == "sweep"
    assert [v["label"] for v in written["variants"]] == ["a", "B"]


def test_the_val_sweep_study_is_valid_for_default():
    spec = pipeline.load_study("val_sweep")
    cfg = load_config("default")
    for v in spec["variants"]:  # every setting validates (global batch <= rollout size, ...)
        cfg.with_overrides({**spec["set"], **v["set"]})
    assert spec["kind"] == "sweep"


def test_a_variant_another_study_holds_is_linked_not_retrained(calls, tmp_path):
    studies = pipeline.STUDIES_DIR
    (studies / "other.yaml").write_text(
        "study: other\nset: {ppo.policy_lr: 1.0e-3, ppo.global_batch: 16}\nvariants:\n"
        "  - {name: same, set: {ppo.policy_lr: 2.0e-3}}\n  - {name: new, set: {ppo.policy_lr: 3.0e-3}}\n")
    cfg = load_config("tiny", [f"run.dir={tmp_path / 'run'}"])
    mine = pipeline.run_study(cfg, "mine")
    (mine / "init/eval/init").mkdir(parents=True)
    (mine / "init/eval/init/eval_meta.json").write_text("{}")  # the first study's evaluation of the init
    other = pipeline.run_study(cfg, "other")
    assert (other / "same").is_symlink() and (other / "same").resolve() == (mine / "b").resolve()
    assert not (other / "new").is_symlink() and (other / "new" / pipeline.VARIANT_FILE).is_file()
    assert (other / "init/eval/init/eval_meta.json").is_file()  # started from the first study's
    # the linked variant is trained through the link, with its own config
    linked = [(d, c) for d, c in calls["variants"] if d == "same"]
    assert linked[0][1].run_dir == other / "same" and linked[0][1].ppo.policy_lr == 2e-3

    # the experiment changes: the link goes, the first study's variant is untouched
    key_b = (mine / "b" / pipeline.VARIANT_FILE).read_text()
    (studies / "other.yaml").write_text(
        "study: other\nvariants:\n  - {name: same, set: {ppo.policy_lr: 4.0e-3}}\n")
    pipeline.run_study(cfg, "other")
    assert not (other / "same").is_symlink() and (other / "same").is_dir()
    assert (mine / "b" / pipeline.VARIANT_FILE).read_text() == key_b


def test_variant_key_covers_settings_and_training_seeds_not_where_it_runs(tmp_path):
    cfg = load_config("tiny")
    key = pipeline.variant_key(cfg)
    assert pipeline.variant_key(cfg.with_overrides({"run.dir": str(tmp_path), "run.threads": 1})) == key
    assert pipeline.variant_key(cfg.with_overrides({"ppo.policy_lr": 5e-3})) != key
    assert pipeline.variant_key(cfg.with_overrides({"eval.seeds": [7]})) != key
    assert pipeline.variant_key(cfg.with_overrides({"run.train_seeds": [0, 5]})) != key
