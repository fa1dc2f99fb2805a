"""`run_study`: a study's shared `set` reaches every variant (a variant's own keys win) and its
`kind` picks the report layout; the variants run without training anything here."""

import json
from pathlib import Path

import pytest

from recoverfly import pipeline
from recoverfly.config import load_config



def fake_studies(tmp_path, monkeypatch, **specs: str) -> Path:
    """Study files `name: yaml` in a directory of their own; the dataset and the initial
    policy taken as made."""
    studies = tmp_path / "studies"
    studies.mkdir()
    for name, text in specs.items():
        (studies / f"{name}.yaml").write_text(text)
    monkeypatch.setattr(pipeline, "STUDIES_DIR", studies)
    monkeypatch.setattr("recoverfly.data.prepare.prepare_data", lambda cfg: None)
    monkeypatch.setattr("recoverfly.rl.bc.pretrain", lambda cfg, **k: tmp_path / "init")
    return studies


@pytest.fixture
def calls(tmp_path, monkeypatch):
    fake_studies(tmp_path, monkeypatch, mine=(
        "study: mine\nkind: sweep\nset: {ppo.policy_lr: 1.0e-3, ppo.global_batch: 16}\nvariants:\n"
        "  - {name: a, set: {}}\n  - {name: b, label: B, set: {ppo.policy_lr: 2.0e-3}}\n"))
    seen = {"variants": [], "report": []}
    monkeypatch.setattr(pipeline, "train_and_evaluate",
                        lambda variants, init, root, jobs: seen["variants"].extend((d.name, c) for c, d in variants))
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


def test_an_experiment_another_study_holds_is_shared_not_retrained(tmp_path, monkeypatch):
    """The ablations' ID 1 is the ppo study's token-level PPO: the second study trains nothing
    and lists the first one's seed directories; the pipeline shares a study's RecoverFly."""
    studies = fake_studies(
        tmp_path, monkeypatch, first="study: first\nvariants:\n  - {name: a, set: {ppo.policy_lr: 2.0e-3}}\n",
        second=("study: second\nvariants:\n  - {name: same, set: {ppo.policy_lr: 2.0e-3}}\n"
                "  - {name: new, set: {ppo.policy_lr: 3.0e-3}}\n"))
    trained = []

    def train_stages(cfg, sdir, init, progress=True):
        trained.append(Path(sdir).relative_to(cfg.run_dir.parent.parent.parent if "studies" in str(sdir) else cfg.run_dir))
        (Path(sdir) / "stage1").mkdir(parents=True, exist_ok=True)
        return Path(sdir) / "stage1"

    found = {}  # evaluation directory -> whether it held an evaluation before `evaluate` ran

    def evaluate_fresh(cfg, policy, out, progress=True):
        found[Path(out).relative_to(tmp_path).as_posix()] = (Path(out) / "eval_meta.json").is_file()
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "eval_meta.json").write_text("{}")
        return {}

    monkeypatch.setattr(pipeline, "train_stages", train_stages)
    monkeypatch.setattr(pipeline, "evaluate_fresh", evaluate_fresh)
    monkeypatch.setattr(pipeline, "add_to_card", lambda stage, metrics: None)
    monkeypatch.setattr(pipeline, "build_report", lambda cfg, kind, dirs, out: None)
    cfg = load_config("tiny", [f"run.dir={tmp_path / 'run'}", "run.train_seeds=[0,1]", "ppo.policy_lr=2.0e-3"])
    first = pipeline.run_study(cfg, "first")
    assert sorted(map(str, trained)) == ["studies/first/a", "studies/first/a/seed1"]
    second = pipeline.run_study(cfg, "second")
    assert sorted(map(str, trained))[2:] == ["studies/second/new", "studies/second/new/seed1"]  # not `same`
    listing = json.loads((second / "same" / "train_seeds.json").read_text())["seeds"]
    assert listing == {"0": "../../first/a", "1": "../../first/a/seed1"}
    from recoverfly.report.runs import seed_runs
    assert {s: d.resolve() for s, d in seed_runs(second / "same").items()} == \
        {"0": (first / "a").resolve(), "1": (first / "a" / "seed1").resolve()}
    assert json.loads((second / "same" / "variant.json").read_text())["same_as"] == "../../first/a"
    assert not found["run/studies/first/init/eval/init"]
    assert found["run/studies/second/init/eval/init"]  # the init evaluation started from first's

    # the pipeline's RecoverFly run is the same experiment as first/a: shared too
    monkeypatch.setattr("recoverfly.rl.bc.pretrain", lambda cfg, **k: tmp_path / "init")
    n = len(trained)
    pipeline.run_pipeline(cfg)
    assert len(trained) == n and found["run/eval/init"]
    assert json.loads((tmp_path / "run" / "train_seeds.json").read_text())["seeds"] == \
        {"0": "studies/first/a", "1": "studies/first/a/seed1"}

    # the experiment changes: `same` trains its own, first/a stays as it was
    before = (first / "a" / "variant.json").read_text()
    (studies / "second.yaml").write_text("study: second\nvariants:\n  - {name: same, set: {ppo.policy_lr: 4.0e-3}}\n")
    pipeline.run_study(cfg, "second")
    assert sorted(map(str, trained))[-2:] == ["studies/second/same", "studies/second/same/seed1"]
    assert json.loads((second / "same" / "train_seeds.json").read_text())["seeds"] == {"0": ".", "1": "seed1"}
    assert json.loads((second / "same" / "variant.json").read_text())["same_as"] is None
    assert (first / "a" / "variant.json").read_text() == before


def test_variant_key_covers_settings_and_training_seeds_not_where_it_runs(tmp_path):
    from recoverfly.experiments import variant_key

    cfg = load_config("tiny")
    key = variant_key(cfg)
    assert variant_key(cfg.with_overrides({"run.dir": str(tmp_path), "run.threads": 1})) == key
    assert variant_key(cfg.with_overrides({"eval.pipeline_stages": 3})) == key  # results do not depend on it
    assert variant_key(cfg.with_overrides({"eval.num_envs": 7})) == key  # nor on the evaluation's slots
    assert variant_key(cfg.with_overrides({"eval.pipeline_workers": "own", "eval.threads": 2})) == key  # nor workers
    assert variant_key(cfg.with_overrides({"ppo.pipeline_stages": 3})) != key  # the rollout's order: they do
    assert variant_key(cfg.with_overrides({"ppo.num_envs": 8})) != key
    assert variant_key(cfg.with_overrides({"ppo.policy_lr": 5e-3})) != key
    assert variant_key(cfg.with_overrides({"eval.seeds": [7]})) != key
    assert variant_key(cfg.with_overrides({"run.train_seeds": [0, 5]})) != key


def test_two_variants_of_one_study_that_are_the_same_experiment_train_once(tmp_path, monkeypatch):
    fake_studies(tmp_path, monkeypatch, twice=(
        "study: twice\nvariants:\n  - {name: x, set: {ppo.policy_lr: 2.0e-3}}\n  - {name: y, set: {ppo.policy_lr: 2.0e-3}}\n"))
    trained = []

    def train_stages(cfg, sdir, init, progress=True):
        trained.append(Path(sdir).name)
        (Path(sdir) / "stage1").mkdir(parents=True, exist_ok=True)
        return Path(sdir) / "stage1"

    monkeypatch.setattr(pipeline, "train_stages", train_stages)
    monkeypatch.setattr(pipeline, "evaluate_fresh", lambda cfg, policy, out, progress=True: {})
    monkeypatch.setattr(pipeline, "add_to_card", lambda stage, metrics: None)
    monkeypatch.setattr(pipeline, "build_report", lambda cfg, kind, dirs, out: None)
    cfg = load_config("tiny", [f"run.dir={tmp_path / 'run'}", "run.train_seeds=[0,1]"])
    study = pipeline.run_study(cfg, "twice")
    assert trained == ["x", "seed1"]
    assert json.loads((study / "y" / "train_seeds.json").read_text())["seeds"] == {"0": "../x", "1": "../x/seed1"}
    assert json.loads((study / "y" / "variant.json").read_text())["same_as"] == "../x"


def test_runs_at_once_under_torchrun_are_refused(tmp_path, monkeypatch):
    from recoverfly.errors import ConfigError

    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(ConfigError, match="run.jobs > 1 under torchrun"):
        pipeline.train_and_evaluate([], tmp_path / "init", tmp_path, jobs=2)
