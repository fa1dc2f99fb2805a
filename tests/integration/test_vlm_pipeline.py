"""The whole pipeline on a VLM backbone (two architectures, tiny random weights saved locally):
pretrain, one RL update of each stage, evaluate, every checkpoint loaded back in between."""

from __future__ import annotations

import json

import pytest

from recoverfly.config import load_config
from recoverfly.eval.evaluate import evaluate
from recoverfly.rl.bc import pretrain
from recoverfly.rl.log_keys import KL_REF, OPTIMIZER_STEPS
from recoverfly.rl.trainer import train_stage


@pytest.mark.parametrize("arch", ["llava", "idefics3"])
def test_pretrain_train_both_stages_and_evaluate_a_vlm(arch, tiny_run, tiny_vlms, tmp_path, capsys):
    overrides, base = tiny_run
    cfg = load_config("tiny", [*overrides, f"run.dir={tmp_path}", f"data.dir={base.data_dir}",
                               f"policy.backbone.path={tiny_vlms[arch]}", "ppo.rollout_epochs=1",
                               "ppo.rollout_batch=4", "ppo.global_batch=4", "ppo.micro_batch=2", "replay.seed_episodes=0", "eval.max_episodes=1"])
    init = pretrain(cfg, progress=False)
    assert "% trainable" in capsys.readouterr().err  # the run's size and trainable share, on stderr
    bc = [json.loads(line) for line in (init / "log.jsonl").read_text().splitlines()]
    assert len(bc) == 1 and bc[0]["loss"] > 0
    s1 = train_stage(cfg, 1, progress=False)
    s2 = train_stage(cfg, 2, progress=False)
    for stage in (s1, s2):
        (rec,) = [json.loads(line) for line in (stage / "log.jsonl").read_text().splitlines()]
        assert rec[OPTIMIZER_STEPS] >= 1 and rec[KL_REF] >= 0
    saved = json.loads((s2 / "policy" / "policy.json").read_text())
    assert saved["policy"]["backbone"]["path"] == str(tiny_vlms[arch]) and (s2 / "policy" / "image_processor").is_dir()
    result = evaluate(cfg, policy=str(s2), progress=False)
    episodes = (result.out_dir / "episodes.jsonl").read_text().splitlines()
    assert episodes and set(result.metrics) >= {"seen", "unseen-map", "unseen-object"}
