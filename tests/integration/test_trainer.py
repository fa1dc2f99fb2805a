"""RL stage training on the real tiny benchmark: PPO invariants, reference KL, resume, torchrun."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from recoverfly.config import load_config
from recoverfly.errors import UserError
from recoverfly.rl import log_keys as K
from recoverfly.rl.ppo import update_passes
from recoverfly.rl.trainer import train_stage

TIMING_KEYS = set(K.TIMING)


def log_lines(stage_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (stage_dir / "log.jsonl").read_text().splitlines()]


def strip_timing(lines: list[dict]) -> list[dict]:
    """Log records without their wall times: the only fields that differ between equal runs."""
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in lines]


def cfg_with(tiny_run, *extra):
    overrides, _ = tiny_run
    return load_config("tiny", [*overrides, *extra])


def test_lr_zero_keeps_ratio_one_and_kl_zero_every_epoch(tiny_run, tmp_path):
    cfg = cfg_with(tiny_run, "ppo.policy_lr=0", "ppo.value_lr=0", "ppo.global_batch=5", "ppo.micro_batch=2",
                   "ppo.lr_schedule_unit=optimizer_step")
    out = train_stage(cfg, 1, out=tmp_path / "s1", progress=False)
    lines = log_lines(out)
    assert len(lines) == cfg.ppo.rollout_epochs
    for rec in lines:
        assert abs(rec[K.RATIO_MIN] - 1) < 1e-5 and abs(rec[K.RATIO_MAX] - 1) < 1e-5
        assert rec[K.CLIP_FRAC] == 0.0
        assert abs(rec[K.APPROX_KL]) < 1e-7
        assert abs(rec[K.KL_REF]) < 1e-7  # zero-init LoRA: adapter-disabled == initial policy
        assert rec[K.ENV_STEPS] >= cfg.ppo.rollout_batch
        assert rec[K.PASSES] == cfg.ppo.update_epochs  # full epochs: no budget cap in this run
        # one optimizer step per global batch (the last one short), per pass
        assert rec[K.OPTIMIZER_STEPS] == math.ceil(rec[K.TRANSITIONS] / 5) * rec[K.PASSES]
    assert (out / "policy").is_dir() and (out / "replay_pool.json").is_file()


def test_stage2_reference_is_the_final_stage1_policy(tiny_run, tmp_path):
    cfg = cfg_with(tiny_run, "ppo.policy_lr=0.05", "ppo.warmup_steps=0")
    s1 = train_stage(cfg, 1, out=tmp_path / "s1", progress=False)
    assert max(r[K.KL_REF] for r in log_lines(s1)) > 1e-6  # stage 1 moved away from the init
    cfg0 = cfg_with(tiny_run, "ppo.policy_lr=0", "ppo.value_lr=0", "ppo.rollout_epochs=1")
    s2 = train_stage(cfg0, 2, init=s1, out=tmp_path / "s2", progress=False)
    (rec,) = log_lines(s2)
    assert abs(rec[K.KL_REF]) < 1e-7  # the stage-2 reference is the merged stage-1 policy
    pool = json.loads((s2 / "replay_pool.json").read_text())
    carried = json.loads((s1 / "replay_pool.json").read_text())
    assert {e["task_id"] for e in carried["entries"]} <= {e["task_id"] for e in pool["entries"]}


def _weights(stage_dir: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    out = {}
    for f in sorted((stage_dir / "policy").glob("*.safetensors")):
        out.update({f"{f.name}:{k}": v for k, v in load_file(f).items()})
    return out


def test_resume_equals_uninterrupted_run(tiny_run, tmp_path):
    cfg = cfg_with(tiny_run, "ppo.policy_lr=0.01")
    full = train_stage(cfg, 1, out=tmp_path / "full", progress=False)
    cut = train_stage(cfg, 1, out=tmp_path / "cut", progress=False, stop_after=1)
    assert not (cut / "policy").exists() and len(log_lines(cut)) == 1
    with pytest.raises(UserError, match="--resume"):
        train_stage(cfg, 1, out=cut, progress=False)
    train_stage(cfg, 1, out=cut, progress=False, resume=True)
    assert strip_timing(log_lines(full)) == strip_timing(log_lines(cut))
    a, b = _weights(full), _weights(cut)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert json.loads((full / "replay_pool.json").read_text()) == json.loads((cut / "replay_pool.json").read_text())


def test_single_stage_config_refuses_stage2(tiny_run, tmp_path):
    cfg = cfg_with(tiny_run, "curriculum.stage2=null")
    with pytest.raises(UserError, match="single stage"):
        train_stage(cfg, 2, init=tmp_path, out=tmp_path / "s2", progress=False)


def test_missing_init_names_the_command(tiny_run, tmp_path):
    cfg = cfg_with(tiny_run)
    with pytest.raises(UserError, match="recoverfly pretrain"):
        train_stage(cfg, 1, init=tmp_path / "nothing", out=tmp_path / "s1", progress=False)


@pytest.mark.slow
@pytest.mark.parametrize("unit", ["episodes", "steps"])
def test_torchrun_two_processes(tiny_run, tmp_path, unit):
    """2 ranks: both ranks' episodes are gathered; the trainer itself checks at the end that the
    ranks hold the same weights and failure pool (it fails the run otherwise). `--standalone`:
    a free rendezvous port, so that two suites can run at once."""
    overrides, _ = tiny_run
    extra = ["ppo.rollout_epochs=1", "run.threads=1"]
    if unit == "steps":  # 2 env slots per rank, 2 steps each
        extra += ["ppo.rollout=steps", "ppo.rollout_batch=8", "ppo.global_batch=4", "ppo.micro_batch=2", "ppo.rollout_epochs=2"]
    sets = [a for o in [*overrides, *extra] for a in ("--set", o)]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "recoverfly.cli", "train", "--stage", "1", "-c", "tiny", *sets, "--out", str(tmp_path / "ddp")]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = log_lines(tmp_path / "ddp")
    if unit == "steps":
        assert [r[K.ENV_STEPS] for r in lines] == [8, 8]  # rollout_batch over both ranks
    else:
        (rec,) = lines
        assert rec[K.EPISODES] >= 2 * 2  # both ranks' episodes were gathered
    assert (tmp_path / "ddp" / "policy").is_dir()


def test_fresh_task_budget_ends_the_stage_early(tiny_run, tmp_path):
    cfg = cfg_with(tiny_run, "ppo.fresh_fraction=0.05", "ppo.rollout_epochs=5", "replay.enabled=false", "ppo.update_epochs=4")
    out = train_stage(cfg, 1, out=tmp_path / "s1", progress=False)
    lines = log_lines(out)
    n_train = sum(1 for _ in (cfg.data_dir / "train.jsonl").open())
    cap = max(1, round(n_train * 0.05) // 2)
    assert lines[-1][K.FRESH_TASKS] == cap and len(lines) < 5
    assert lines[-1][K.TRANSITIONS] < cfg.ppo.rollout_batch  # the cap cut the last epoch short
    for rec in lines:  # ... and that epoch takes proportionally fewer passes
        assert rec[K.PASSES] == update_passes(cfg.ppo.update_epochs, rec[K.TRANSITIONS], cfg.ppo.rollout_batch)
        assert rec[K.OPTIMIZER_STEPS] == math.ceil(rec[K.TRANSITIONS] / cfg.ppo.global_batch) * rec[K.PASSES]
    assert (out / "policy").is_dir()


def test_critic_warmup_epochs_leave_the_policy_at_its_start(tiny_run, tmp_path):
    """ppo.critic_warmup_epochs=1: the first epoch trains the value head only, so the LoRA
    adapter is still zero (the policy is its reference); the next epoch updates the policy."""
    cfg = cfg_with(tiny_run, "ppo.critic_warmup_epochs=1", "ppo.policy_lr=0.05", "ppo.warmup_steps=0")
    out = train_stage(cfg, 1, out=tmp_path / "s1", progress=False, stop_after=1)
    weights = torch.load(out / "train_state.pt", weights_only=False)["weights"]
    lora_b = [w for n, w in weights.items() if "lora_B" in n]
    assert lora_b and all(not w.any() for w in lora_b)
    train_stage(cfg, 1, out=out, progress=False, resume=True)
    first, second = log_lines(out)
    assert first[K.VALUE_ONLY] is True and first[K.KL_REF] == 0.0 and first[K.VALUE_LOSS] > 0
    assert second[K.VALUE_ONLY] is False and second[K.KL_REF] > 0


def test_fingerprint_chains_upstream_changes(tmp_path):
    from recoverfly.rl.trainer import finish_meta, fingerprint

    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    finish_meta(a, {"stage": 2, "config": "same", "init_config": "stage1-v1"})
    finish_meta(b, {"stage": 2, "config": "same", "init_config": "stage1-v2"})
    assert fingerprint(a) != fingerprint(b)  # a retrained stage 1 makes stage 2's outputs stale
