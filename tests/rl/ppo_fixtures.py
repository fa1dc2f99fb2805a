"""Helpers of the PPO update tests: a tiny LoRA policy and a buffer of steps it sampled."""

from __future__ import annotations

import numpy as np
import torch

from recoverfly.config import load_config
from recoverfly.policy.decode import act
from recoverfly.policy.inputs import build_inputs
from recoverfly.policy.model import build_policy, enable_lora
from recoverfly.rl.buffer import RolloutBuffer
from recoverfly.rl.loop import TrainLoop
from recoverfly.rl.optim import split_params

TINY = {
    "policy.backbone.hidden_size": 32, "policy.backbone.num_layers": 1, "policy.backbone.num_heads": 2,
    "policy.backbone.intermediate_size": 64, "policy.vision.channels": 8, "policy.vision.tokens_per_view": 2,
    "policy.value_hidden": 16, "policy.lora.r": 4, "policy.lora.alpha": 8, "sim.image_size": 32,
    "ppo.rollout": "episodes",  # buffers of any size (the update does not depend on the rollout unit)
}
PROMPTS = ["Fly forward-right and find the target. The target is a large red bus.",
           "Fly to your left rear and find the target.",
           "Fly straight ahead and find the target. The target is a tall green tree."]


def tiny_cfg(**ppo):
    """The default preset on the tiny policy, with `ppo.*` overrides."""
    return load_config("default", {**TINY, **{f"ppo.{k}": v for k, v in ppo.items()}})


def lora_policy(cfg):
    """A seeded policy with a non-zero adapter, so that it differs from its reference."""
    torch.manual_seed(0)
    policy = build_policy(cfg, PROMPTS, seed=0)
    enable_lora(policy, cfg.policy.lora)
    with torch.no_grad():
        for name, p in policy.named_parameters():
            if "lora_B" in name:
                p.normal_(0, 0.05)
    return policy


def sampled_buffer(policy, n: int, seed: int = 0, chunk: int = 40, visual: bool = False) -> RolloutBuffer:
    """n steps the policy sampled on random images, acted in chunks of `chunk` (not the update's
    batches), in episodes of 20 steps (the last one terminal); `visual`: with their visual tokens."""
    rng = np.random.default_rng(seed)
    obs = [{"front_rgb": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
            "down_rgb": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8), "prompt": PROMPTS[i % 3]} for i in range(n)]
    buf = RolloutBuffer(8)
    gen = torch.Generator().manual_seed(seed)
    for start in range(0, n, chunk):
        part = obs[start:start + chunk]
        out = act(policy, build_inputs(policy, part), greedy=False, temperature=0.6, generator=gen)
        if visual:
            assert out.visual is not None  # LoRA: the vision encoder is frozen
        for j, o in enumerate(part):
            buf.add(o, out.tokens[j], out.mask[j], out.logprobs[j], float(out.values[j]), f"t{start + j}", False,
                    visual=out.visual[j] if visual else None)
    buf.rewards[:n] = torch.from_numpy(rng.normal(0, 1, n))
    segments = [list(range(s, min(s + 20, n))) for s in range(0, n, 20)]
    for seg in segments:
        buf.terminated[seg[-1]] = True
        buf.next_values[seg[:-1]] = buf.values[seg[1:]]
    buf.finish(segments, 0.995, 0.97)
    return buf


def train_loop(policy, cfg, out_dir, total_steps: int = 100) -> TrainLoop:
    return TrainLoop(policy, out_dir, split_params(policy), {"policy": cfg.ppo.policy_lr, "value": cfg.ppo.value_lr},
                     cfg.ppo.weight_decay, cfg.ppo.grad_clip, cfg.ppo.warmup_steps, total_steps, cfg.ppo.schedule_decay)


def one_update(cfg, tmp_path, reference_wrapper=lambda ref: ref):
    """One PPO update of `lora_policy(cfg)` over 48 steps it sampled: its metrics and weights."""
    from recoverfly.rl.ppo import ppo_update
    from recoverfly.rl.reference import Reference

    policy = lora_policy(cfg)
    buf = sampled_buffer(policy, 48, chunk=24, visual=True)
    metrics = ppo_update(policy, buf, cfg, train_loop(policy, cfg, tmp_path), torch.Generator().manual_seed(3),
                         reference_wrapper(Reference(policy, cfg)))
    return metrics, {k: v.detach().clone() for k, v in policy.state_dict().items()}


def adapted_layer_indices(module) -> set[str]:
    """The decoder layer indices (as named) that hold LoRA weights."""
    return {n.split("layers.")[1].split(".")[0] for n, _ in module.named_parameters() if "lora_" in n}
