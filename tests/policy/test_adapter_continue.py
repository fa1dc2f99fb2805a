"""`ppo.adapter`: RL continues the start checkpoint's own unmerged adapter, against a frozen copy."""

from __future__ import annotations

import torch

from recoverfly.policy.checkpoint import load_policy, save_policy
from recoverfly.policy.decode import act, evaluate_actions
from recoverfly.policy.model import enable_lora
from recoverfly.rl.losses import exact_kl
from recoverfly.rl.reference import Reference
from recoverfly.rl.trainer import prepare_finetune


def _adapted_checkpoint(policy, cfg, path):
    """A start checkpoint carrying a trained (non-zero) unmerged adapter, like AerialVLA's."""
    enable_lora(policy, cfg.policy.lora)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in policy.adapter_parameters():
            p.add_(0.5 * torch.randn(p.shape, generator=g))
    return save_policy(policy, path)


def _kl(policy, ref, inputs, out, cfg):
    ev = evaluate_actions(policy, inputs, out.tokens, out.mask, temperature=cfg.ppo.temperature)
    with torch.no_grad():
        return ev, exact_kl(ev.log_dists, ref(inputs, out.tokens, out.mask), out.mask)


def test_continue_trains_the_start_adapter_and_the_kl_starts_at_exactly_zero(policy, cfg, inputs, tmp_path):
    start = _adapted_checkpoint(policy, cfg, tmp_path / "init")
    saved = {n: p.detach().clone() for n, p in policy.backbone.named_parameters() if "lora_" in n}
    cfg = cfg.with_overrides({"ppo.adapter": "continue"})
    learner = load_policy(start, cfg)
    prepare_finetune(learner, cfg)
    ref = Reference(learner, cfg)
    # the start adapter itself goes on training (not a fresh zero one)
    live = {n: p for n, p in learner.backbone.named_parameters() if ".default." in n}
    assert live and all(torch.equal(live[n], saved[n]) and live[n].requires_grad for n in saved)
    trainable = [n for n, p in learner.named_parameters() if p.requires_grad]
    assert all((".default." in n and "lora_" in n) or n.startswith("value_head.") for n in trainable)
    out = act(learner, inputs, temperature=cfg.ppo.temperature, generator=torch.Generator().manual_seed(0))
    ev, kl = _kl(learner, ref, inputs, out, cfg)
    assert kl.item() == 0.0
    with learner.peft_model.disable_adapter():  # the reference is the adapted start policy, not the base
        base = evaluate_actions(learner, inputs, out.tokens, out.mask, temperature=cfg.ppo.temperature)
    assert (base.logprobs - ev.logprobs).abs().max() > 1e-3
    # one step moves the policy, never the reference
    ref_before = ref(inputs, out.tokens, out.mask)
    opt = torch.optim.SGD([p for p in learner.parameters() if p.requires_grad], lr=0.05)
    (-ev.logprobs.sum()).backward()
    opt.step()
    assert torch.equal(ref(inputs, out.tokens, out.mask), ref_before)
    assert _kl(learner, ref, inputs, out, cfg)[1].item() > 0
    assert [n for n, p in learner.named_parameters() if p.requires_grad] == trainable  # reference_mode restored it
    # the stage's mid-run checkpoint holds the live adapter only and loads back
    back = load_policy(save_policy(learner, tmp_path / "mid"), cfg)
    assert torch.equal(act(back, inputs, greedy=True).tokens, act(learner, inputs, greedy=True).tokens)


def test_fresh_merges_the_start_adapter_and_adds_a_zero_one(policy, cfg, inputs, tmp_path):
    start = _adapted_checkpoint(policy, cfg, tmp_path / "init")
    out = act(policy, inputs, greedy=True)
    cfg = cfg.with_overrides({"ppo.adapter": "fresh"})
    learner = load_policy(start, cfg)
    prepare_finetune(learner, cfg)
    assert learner.reference_adapter is None
    assert all(not p.any() for n, p in learner.backbone.named_parameters() if "lora_B" in n)
    ref = Reference(learner, cfg)
    assert _kl(learner, ref, inputs, act(learner, inputs, greedy=True), cfg)[1].item() == 0.0
    assert torch.equal(act(learner, inputs, greedy=True).tokens, out.tokens)  # merged = the adapted start policy
