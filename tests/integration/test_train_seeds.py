"""`pipeline --train-seeds`: one RL run per training seed from the same init, pooled in the report."""

from __future__ import annotations

import json
import shutil

from typer.testing import CliRunner

from recoverfly.cli import app

runner = CliRunner()


def two_seed_pipeline(tiny_run, run_dir, *extra: str) -> list[str]:
    """`pipeline --train-seeds 0,1` (one stage, one rollout epoch) into `run_dir`, from the tiny
    run's dataset and initial policy; returns its arguments."""
    overrides, cfg = tiny_run
    for part in ("data", "init"):  # the shared dataset and initial policy, already made
        shutil.copytree(cfg.run_dir / part, run_dir / part)
    args = ["pipeline", "-c", "tiny", "--out", str(run_dir), "--seeds", "1", "--train-seeds", "0,1"]
    for o in [*overrides[1:], "ppo.rollout_epochs=1", "curriculum.stage2=null", *extra]:
        args += ["--set", o]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    return args


def test_pipeline_trains_every_seed_from_one_init_and_pools_them(tiny_run, tmp_path):
    run_dir = tmp_path / "run"
    args = two_seed_pipeline(tiny_run, run_dir)
    # seed 0 (= run.seed) keeps the single-seed paths, seed 1 has its own directory
    assert json.loads((run_dir / "train_seeds.json").read_text()) == {"seeds": {"0": ".", "1": "seed1"}}
    for sdir in (run_dir, run_dir / "seed1"):
        assert (sdir / "stage1" / "policy").is_dir() and (sdir / "eval" / "final" / "metrics.json").is_file()
        assert not (sdir / "stage2").exists()
    assert not (run_dir / "seed0").exists() and not (run_dir / "seed1" / "init").exists()
    starts = [json.loads((d / "stage1" / "train_meta.json").read_text()) for d in (run_dir, run_dir / "seed1")]
    assert starts[0] != starts[1]  # another seed, another run
    logs = [(d / "stage1" / "log.jsonl").read_text() for d in (run_dir, run_dir / "seed1")]
    assert logs[0] != logs[1]
    diff = (run_dir / "report" / "main_differences.md").read_text()
    assert "training seeds 0, 1 (RecoverFly)" in diff
    saved = json.loads((run_dir / "report" / "metrics.json").read_text())
    assert set(saved["main_differences"]["final-init/seen/full/SR"]["seed_means"]) == {"0", "1"}

    before = {p: p.stat().st_mtime_ns for p in run_dir.rglob("*") if p.is_file() and "report" not in p.parts}
    res = runner.invoke(app, args)  # everything up to date: skipped
    assert res.exit_code == 0, res.output
    # untouched but for the output locks (`.NAME.lock`, re-taken by every command that checks its outputs)
    assert [p for p, t in before.items() if p.stat().st_mtime_ns != t and not p.name.endswith(".lock")] == []


def test_training_runs_at_once_give_the_same_results_as_one_after_another(tiny_run, tmp_path):
    """`run.jobs=2`: the two training seeds train in processes of their own, side by side; every
    weight, optimizer and RNG state, pool and evaluation is the one of the runs one after another."""
    import torch

    outputs = {}
    for jobs in (1, 2):
        run_dir = tmp_path / f"jobs{jobs}"
        two_seed_pipeline(tiny_run, run_dir, "run.threads=1", f"run.jobs={jobs}")
        out = {}
        for sdir in (run_dir, run_dir / "seed1"):
            stage, final = sdir / "stage1", sdir / "eval" / "final"
            for path in [*stage.rglob("*.safetensors"), stage / "replay_pool.json", final / "metrics.json"]:
                out[path.relative_to(run_dir)] = path.read_bytes()
            state = torch.load(stage / "train_state.pt", weights_only=False)
            state["extra"]["meta"].pop("init")  # where the initial policy lies: the run directory's own copy
            out[stage.relative_to(run_dir) / "train_state"] = state
            out[final.relative_to(run_dir) / "episodes"] = sorted((final / "episodes.jsonl").read_text().splitlines())
        outputs[jobs] = out
    one, two = outputs[1], outputs[2]
    assert len(one) == 16 and one.keys() == two.keys()  # per seed: 4 safetensors, pool, metrics, state, episodes
    for key in one:
        if key.name == "train_state":
            a, b = one[key], two[key]
            assert all(torch.equal(a["weights"][k], b["weights"][k]) for k in a["weights"])
            assert torch.equal(a["torch_rng"], b["torch_rng"]) and a["python_rng"] == b["python_rng"]
            assert str(a["optimizer"]) == str(b["optimizer"]) and str(a["extra"]) == str(b["extra"])
        else:
            assert one[key] == two[key], key
