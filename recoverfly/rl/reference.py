"""The frozen reference policy of the KL term (eq. 7's L_KL): the start policy of the stage.

With LoRA the reference is the same model with its adapter disabled (no second copy); with
full fine-tuning it is a frozen deep copy taken before the first update.
"""

from __future__ import annotations

import copy

from recoverfly.config import RecoverflyConfig
from recoverfly.policy.decode import evaluate_actions


def reference_fn(policy, cfg: RecoverflyConfig):
    """The frozen reference's log-distributions over the valid action tokens: `ref(inputs,
    tokens, mask, visual=None)`, `visual` the policy's visual tokens of the inputs when its
    vision encoder is frozen (the adapter-disabled reference shares it; a full fine-tune's
    frozen copy encodes the images itself)."""
    if cfg.ppo.finetune == "lora":
        def ref(inputs, tokens, mask, visual=None):
            with policy.reference_mode():
                return evaluate_actions(policy, inputs, tokens, mask, temperature=cfg.ppo.temperature,
                                        visual=visual).log_dists
        return ref
    frozen = copy.deepcopy(policy).eval()
    for p in frozen.parameters():
        p.requires_grad_(False)
    return lambda inputs, tokens, mask, visual=None: evaluate_actions(frozen, inputs, tokens, mask,
                                                                      temperature=cfg.ppo.temperature).log_dists
