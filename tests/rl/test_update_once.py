"""Work the PPO update does once per rollout instead of once per micro-batch: the reference's
distributions (`ppo.reference_pass`) and the visual tokens (`ppo.visual_cache`)."""

from __future__ import annotations

import pytest
import torch
from ppo_fixtures import lora_policy, one_update, sampled_buffer, tiny_cfg

from recoverfly.rl import log_keys as K
from recoverfly.rl.reference import Reference


_update = one_update


def test_the_visual_cache_is_bit_identical(tmp_path):
    kw = dict(update_epochs=2, rollout_batch=48, global_batch=16, micro_batch=8, reference_pass="micro_batch")
    with_cache, w1 = _update(tiny_cfg(visual_cache=True, **kw), tmp_path)
    without, w2 = _update(tiny_cfg(visual_cache=False, **kw), tmp_path)
    assert with_cache == without
    assert w1.keys() == w2.keys() and all(torch.equal(w1[k], w2[k]) for k in w1)


def test_the_update_builds_no_pixels_while_the_visual_tokens_are_kept(tmp_path, monkeypatch):
    from recoverfly.rl.buffer import RolloutBuffer

    built = []
    inputs_of = RolloutBuffer.policy_inputs

    def spy(self, policy, index, pixels=True):
        built.append(pixels)
        return inputs_of(self, policy, index, pixels)

    monkeypatch.setattr(RolloutBuffer, "policy_inputs", spy)
    kw = dict(update_epochs=2, rollout_batch=48, global_batch=16, micro_batch=8)
    _update(tiny_cfg(visual_cache=True, **kw), tmp_path)
    assert built and not any(built)
    built.clear()
    _update(tiny_cfg(visual_cache=False, **kw), tmp_path)
    assert built and all(built)


@pytest.mark.parametrize("mode, passes", [("rollout", 3), ("micro_batch", 3)])
def test_the_reference_runs_once_per_rollout(tmp_path, mode, passes):
    rows = []

    class Counting:  # counts the rows the reference is run on, one batch at a time or many
        def __init__(self, ref):
            self.ref = ref

        def __call__(self, inputs, tokens, mask, visual=None, prefix=None):
            rows.append(len(inputs))
            return self.ref(inputs, tokens, mask, visual=visual, prefix=prefix)

        def many(self, batches):
            batches = list(batches)
            rows.extend(len(batch[0]) for batch in batches)
            return self.ref.many(batches)

    cfg = tiny_cfg(update_epochs=passes, rollout_batch=48, global_batch=16, micro_batch=8, reference_pass=mode)
    metrics, _ = _update(cfg, tmp_path, Counting)
    assert sum(rows) == 48 * (1 if mode == "rollout" else passes)
    other = tiny_cfg(update_epochs=passes, rollout_batch=48, global_batch=16, micro_batch=8,
                 reference_pass="micro_batch" if mode == "rollout" else "rollout")
    again, _ = _update(other, tmp_path)
    # the same reference, rounded in other batches: the KL agrees to fp32 rounding
    assert metrics[K.KL_REF] == pytest.approx(again[K.KL_REF], rel=1e-4, abs=1e-9)
    assert metrics[K.KL_REF] > 0


def test_many_batches_in_one_switch_give_each_batch_its_own_result():
    cfg = tiny_cfg(update_epochs=1, rollout_batch=48, global_batch=16, micro_batch=8)
    policy = lora_policy(cfg)
    with torch.no_grad():  # an adapter that moves the policy: the reference must switch it off
        for name, p in policy.named_parameters():
            if "lora_B" in name:
                p.normal_(0, 0.05)
    buf = sampled_buffer(policy, 24, chunk=24, visual=True)
    ref = Reference(policy, cfg)
    batches = [(buf.policy_inputs(policy, rows), buf.tokens[rows], buf.mask[rows], buf.visual[rows])
               for rows in torch.arange(24).split(8)]
    together = ref.many(batches)
    assert all(torch.equal(a, ref(*batch)) for a, batch in zip(together, batches, strict=True))
    assert policy.peft_model.active_adapters == ["default"]  # the adapter is back on
    from recoverfly.policy.decode import evaluate_actions
    live = evaluate_actions(policy, *batches[0][:3], temperature=cfg.ppo.temperature, visual=batches[0][3]).log_dists
    assert not torch.equal(live, together[0])
