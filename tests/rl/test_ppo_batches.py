"""RLinf batch semantics of the PPO update: global batch = one optimizer step, micro-batches
only split the memory, the LR schedule steps per optimizer step; and the critic warm-up."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from ppo_fixtures import lora_policy, sampled_buffer, tiny_cfg, train_loop

from recoverfly.rl import log_keys as K
from recoverfly.rl.buffer import RolloutBuffer
from recoverfly.rl.ppo import ppo_update
from recoverfly.rl.reference import Reference


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _trainable(policy) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in policy.named_parameters() if p.requires_grad}


def _one_step(base, buf, micro: int, tmp_path):
    cfg = tiny_cfg(rollout_batch=320, global_batch=320, micro_batch=micro, update_epochs=1, policy_lr=1e-3, value_lr=1e-3)
    policy = copy.deepcopy(base)
    loop = train_loop(policy, cfg, tmp_path / f"m{micro}")
    metrics = ppo_update(policy, buf, cfg, loop, torch.Generator().manual_seed(1), Reference(policy, cfg))
    return _trainable(policy), metrics


def test_one_step_accumulated_from_micro_batches_equals_the_whole_batch(tmp_path):
    """320 transitions = one optimizer step, whether as 1 x 320, 40 x 8 or 6 x 48 + 32."""
    cfg = tiny_cfg(rollout_batch=320, global_batch=320, micro_batch=8)
    base = lora_policy(cfg)
    buf = sampled_buffer(base, 320)
    start = _trainable(base)
    whole, m_whole = _one_step(base, buf, 320, tmp_path)
    assert m_whole[K.OPTIMIZER_STEPS] == 1 and m_whole[K.MICRO_BATCHES] == 1
    for micro, count in ((8, 40), (48, 7)):
        acc, m_acc = _one_step(base, buf, micro, tmp_path)
        assert m_acc[K.OPTIMIZER_STEPS] == 1 and m_acc[K.MICRO_BATCHES] == count
        assert m_acc[K.GRAD_NORM] == pytest.approx(m_whole[K.GRAD_NORM], rel=1e-5)
        moved = 0.0
        for name, w in whole.items():
            scale = float(w.abs().max())
            assert float((acc[name] - w).abs().max()) <= 1e-6 * scale, name  # weights within 1e-6 relative
            moved = max(moved, float((w - start[name]).abs().max()))
        assert moved > 1e-4  # the step did move the weights


def test_optimizer_steps_are_global_batches_times_passes_and_the_schedule_follows(tmp_path):
    base_cfg = tiny_cfg(rollout_batch=20, global_batch=6, micro_batch=4, update_epochs=2)
    base = lora_policy(base_cfg)
    buf = sampled_buffer(base, 20)
    for unit, expected_schedule in (("optimizer_step", 8), ("epoch", 1)):
        cfg = tiny_cfg(rollout_batch=20, global_batch=6, micro_batch=4, update_epochs=2, lr_schedule_unit=unit)
        policy = copy.deepcopy(base)
        loop = train_loop(policy, cfg, tmp_path / unit)
        metrics = ppo_update(policy, buf, cfg, loop, torch.Generator().manual_seed(1))
        assert metrics[K.OPTIMIZER_STEPS] == math.ceil(20 / 6) * 2 == 8
        assert metrics[K.MICRO_BATCHES] == (2 + 2 + 2 + 1) * 2  # 6, 6, 6, 2 -> micro-batches of <= 4
        assert loop.scheduler.last_epoch == expected_schedule


def test_each_pass_reads_every_transition_once_in_global_then_micro_batches():
    buf = RolloutBuffer(4)
    for i in range(11):
        buf.add({"front_rgb": np.zeros((2, 2, 3), np.uint8), "down_rgb": np.zeros((2, 2, 3), np.uint8), "prompt": "p"},
                torch.zeros(5, dtype=torch.long), torch.ones(5, dtype=torch.bool), torch.zeros(5), 0.0, str(i), False)
    steps = list(buf.batches(2, 4, 3, torch.Generator().manual_seed(0)))
    assert [[len(m) for m in step] for step in steps] == [[3, 1], [3, 1], [3]] * 2
    for p in range(2):
        rows = torch.cat([m for step in steps[3 * p:3 * p + 3] for m in step])
        assert sorted(rows.tolist()) == list(range(11))
    assert buf.optimizer_steps(2, 4) == 6


def test_critic_warmup_trains_the_value_head_only(tmp_path):
    cfg = tiny_cfg(rollout_batch=40, global_batch=20, micro_batch=10, update_epochs=1, value_lr=1e-2)
    policy = lora_policy(cfg)
    buf = sampled_buffer(policy, 40)
    value_names = {n for n, _ in policy.named_parameters() if n.startswith("value_head.")}
    before = _trainable(policy)
    metrics = ppo_update(policy, buf, cfg, train_loop(policy, cfg, tmp_path), torch.Generator().manual_seed(1),
                         Reference(policy, cfg), value_only=True)
    after = _trainable(policy)
    assert metrics[K.VALUE_ONLY] is True and metrics[K.OPTIMIZER_STEPS] == 2
    assert all(torch.equal(before[n], after[n]) for n in after if n not in value_names)  # LoRA untouched
    assert any(not torch.equal(before[n], after[n]) for n in value_names)
