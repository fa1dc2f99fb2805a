import pytest
import torch

from recoverfly.policy.decode import act, evaluate_actions, position_ids_from_mask, prefix_embeddings
from recoverfly.policy.model import enable_lora, merge_lora


def _logits(policy, inputs):
    embeds, mask = prefix_embeddings(policy, inputs)
    with torch.no_grad():
        return policy.backbone(inputs_embeds=embeds, attention_mask=mask, position_ids=position_ids_from_mask(mask)).logits


def test_zero_init_adapter_equals_reference_exactly(policy, inputs, cfg):
    trainable = _logits(policy, inputs)
    out0 = act(policy, inputs, greedy=False, temperature=0.6, generator=torch.Generator().manual_seed(0))
    # torch's CPU conv picks its kernel by requires_grad, so compare with the same weights frozen
    for p in policy.parameters():
        p.requires_grad_(False)
    before = _logits(policy, inputs)
    assert (before - trainable).abs().max() < 1e-4
    enable_lora(policy, cfg.policy.lora)
    assert policy.has_adapter
    with_adapter = _logits(policy, inputs)
    with policy.reference_mode():
        ref = _logits(policy, inputs)
    assert torch.equal(with_adapter, before) and torch.equal(ref, before)
    ev = evaluate_actions(policy, inputs, out0.tokens, out0.mask, temperature=0.6)
    with policy.reference_mode():
        ev_ref = evaluate_actions(policy, inputs, out0.tokens, out0.mask, temperature=0.6)
    assert (ev.logprobs - out0.logprobs).abs().max() < 1e-5
    assert torch.equal(ev_ref.logprobs, ev.logprobs.detach())


def test_only_adapter_and_value_head_train(policy, inputs, cfg):
    enable_lora(policy, cfg.policy.lora)
    trainable = {n for n, p in policy.named_parameters() if p.requires_grad}
    assert trainable and all("lora_" in n or n.startswith("value_head.") for n in trainable)
    assert not any("modules_to_save" in n for n, _ in policy.named_parameters())
    base = {n: p.detach().clone() for n, p in policy.named_parameters() if not p.requires_grad}
    adapter = {n: p.detach().clone() for n, p in policy.named_parameters() if "lora_" in n}
    out = act(policy, inputs, temperature=1.0, generator=torch.Generator().manual_seed(0))
    opt = torch.optim.SGD([p for p in policy.parameters() if p.requires_grad], lr=0.01)
    for _ in range(2):  # B moves at step 1, then A too
        ev = evaluate_actions(policy, inputs, out.tokens, out.mask)
        (-(ev.logprobs.sum()) + ev.values.pow(2).sum()).backward()
        opt.step()
        opt.zero_grad()
    params = dict(policy.named_parameters())
    assert all(torch.equal(params[n], v) for n, v in base.items())
    assert any(not torch.equal(params[n], v) for n, v in adapter.items())
    # the adapter now changes the policy, the reference does not
    ev = evaluate_actions(policy, inputs, out.tokens, out.mask)
    with policy.reference_mode():
        ev_ref = evaluate_actions(policy, inputs, out.tokens, out.mask)
    assert (ev.logprobs - ev_ref.logprobs).abs().max() > 1e-4
    assert (ev.logprobs - out.logprobs).sum() > 0  # the step raised the taken actions' log-probs


def test_merge_folds_adapter_and_fresh_adapter_restarts_at_zero(policy, inputs, cfg):
    enable_lora(policy, cfg.policy.lora)
    with pytest.raises(ValueError):
        enable_lora(policy, cfg.policy.lora)
    with torch.no_grad():
        for n, p in policy.named_parameters():
            if "lora_B" in n:
                p.normal_(0, 0.2)
    adapted = _logits(policy, inputs)
    merge_lora(policy)
    assert not policy.has_adapter and not any("lora_" in n for n, _ in policy.named_parameters())
    merged = _logits(policy, inputs)
    assert (merged - adapted).abs().max() < 1e-4
    enable_lora(policy, cfg.policy.lora)  # stage 2: the merged stage-1 policy is the new reference
    with policy.reference_mode():
        ref = _logits(policy, inputs)
    assert torch.equal(ref, merged) and torch.equal(_logits(policy, inputs), merged)
