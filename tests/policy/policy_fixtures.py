"""Helpers of the policy tests: a tiny config (hidden 32, 1 layer, 32 px images) and fake observations."""

from __future__ import annotations

import numpy as np
import torch

from recoverfly.sim.prompt import DIRECTION_PHRASES

DESCRIPTIONS = ["The target is a large red bus.", "The target is a small blue bench.", "The target is a tall green tree."]
TEXTS = [f"Fly {d} and find the target. {x}" for d in DIRECTION_PHRASES for x in DESCRIPTIONS] + list(DIRECTION_PHRASES)

TINY = {
    "policy.backbone.hidden_size": 32, "policy.backbone.num_layers": 1, "policy.backbone.num_heads": 2,
    "policy.backbone.intermediate_size": 64, "policy.vision.channels": 8, "policy.vision.tokens_per_view": 2,
    "policy.value_hidden": 16, "policy.lora.r": 4, "policy.lora.alpha": 8, "sim.image_size": 32,
}


def spread_init(policy, seed: int = 0, std: float = 0.5):
    """Larger random weights, so that different inputs give different greedy actions."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in policy.named_parameters():
            if p.dim() >= 2 and "lora_" not in name:
                p.copy_(torch.randn(p.shape, generator=g) * std / p.shape[-1] ** 0.5 * 4)
    return policy


def make_obs(n: int, seed: int = 0, size: int = 32):
    rng = np.random.default_rng(seed)
    prompts = [
        "Fly forward-right and find the target. The target is a large red bus.",
        "Fly to your left rear and find the target.",
        "Fly straight ahead and find the target. The target is a tall green tree.",
        "Fly and find the target. The target is a small blue bench.",
    ]
    return [
        {
            "front_rgb": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "down_rgb": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "front_depth": rng.random((size, size), dtype=np.float32),
            "prompt": prompts[i % len(prompts)],
            "pose": np.zeros(4, np.float32),
        }
        for i in range(n)
    ]
