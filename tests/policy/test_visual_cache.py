"""Work the rollout and the update can skip: visual tokens computed once while the vision encoder
is frozen, and the value alone from a prefill. Both are bit-identical to the full computation."""

from __future__ import annotations

import pytest
import torch

from recoverfly.policy.decode import act, evaluate_actions, state_values
from recoverfly.policy.inputs import PolicyInputs, build_inputs
from recoverfly.policy.model import enable_lora


def test_the_value_of_a_prefill_is_acts_value(policy, obs):
    inputs = build_inputs(policy, obs)
    out = act(policy, inputs, greedy=True)
    assert torch.equal(state_values(policy, inputs), out.values)


def test_visual_tokens_are_kept_only_while_the_vision_encoder_is_frozen(cfg, policy, obs):
    inputs = build_inputs(policy, obs)
    assert not policy.vision_frozen and act(policy, inputs, greedy=True).visual is None
    enable_lora(policy, cfg.policy.lora)
    assert policy.vision_frozen
    out = act(policy, inputs, generator=torch.Generator().manual_seed(0))
    assert out.visual.shape == (len(obs), policy.num_visual_tokens, policy.backbone.config.hidden_size)
    # the cached tokens of a batch, re-batched in another order and size, give the same update inputs
    order = torch.tensor([2, 0, 3])
    sub = inputs.select(order)
    fresh = evaluate_actions(policy, sub, out.tokens[order], out.mask[order])
    cached = evaluate_actions(policy, sub, out.tokens[order], out.mask[order], visual=out.visual[order])
    for a, b in zip((fresh.logprobs, fresh.values, fresh.log_dists), (cached.logprobs, cached.values, cached.log_dists)):
        assert torch.equal(a, b)


def test_inputs_without_pixels_need_their_visual_tokens(cfg, policy, obs):
    enable_lora(policy, cfg.policy.lora)
    inputs = build_inputs(policy, obs)
    out = act(policy, inputs, generator=torch.Generator().manual_seed(0))
    bare = PolicyInputs(None, inputs.input_ids, inputs.attention_mask, inputs.pad_id)
    assert bare.to("cpu").pixels is None and bare.select([1, 0]).pixels is None
    with_pixels = evaluate_actions(policy, inputs, out.tokens, out.mask, visual=out.visual)
    without = evaluate_actions(policy, bare, out.tokens, out.mask, visual=out.visual)
    assert torch.equal(with_pixels.log_dists, without.log_dists) and torch.equal(with_pixels.values, without.values)
    with pytest.raises(ValueError, match="without pixels need their visual tokens"):
        evaluate_actions(policy, bare, out.tokens, out.mask)
    with pytest.raises(ValueError, match="with pixels and batches without"):
        PolicyInputs.cat([inputs, bare])
    assert PolicyInputs.cat([bare, bare]).pixels is None
