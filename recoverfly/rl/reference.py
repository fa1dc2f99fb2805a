"""The frozen reference policy of the KL term (eq. 7's L_KL): the start policy of the stage.

With LoRA the reference is the same model with its adapter disabled (no second copy); with
full fine-tuning it is a frozen deep copy taken before the first update.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterable

import torch

from recoverfly.config import RecoverflyConfig
from recoverfly.policy.decode import evaluate_actions


class Reference:
    """The frozen reference's log-distributions over the valid action tokens: `ref(inputs,
    tokens, mask, visual=None)`, `visual` the policy's visual tokens of the inputs when its
    vision encoder is frozen (the adapter-disabled reference shares it; a full fine-tune's
    frozen copy encodes the images itself), `prefix` the shared policy's cached frozen layers
    (`policy/prefix_cache.py`: the reference differs in the adapter only). `many` runs several batches in one switch to the
    reference (disabling a peft adapter walks every module: ~2.4 ms a switch on `default`)."""

    def __init__(self, policy, cfg: RecoverflyConfig) -> None:
        self.temperature = cfg.ppo.temperature
        self.shared = cfg.ppo.finetune == "lora"
        if self.shared:
            self.model = policy
        else:
            self.model = copy.deepcopy(policy).eval()
            for p in self.model.parameters():
                p.requires_grad_(False)

    def _mode(self) -> contextlib.AbstractContextManager:
        return self.model.reference_mode() if self.shared else contextlib.nullcontext()

    def _dists(self, inputs, tokens, mask, visual=None, prefix=None) -> torch.Tensor:
        if prefix is not None and not self.shared:
            raise ValueError("a cached prefix is the shared policy's: a full fine-tune's frozen copy reads the inputs")
        return evaluate_actions(self.model, inputs, tokens, mask, temperature=self.temperature,
                                visual=visual if self.shared else None, prefix=prefix).log_dists

    def __call__(self, inputs, tokens, mask, visual=None, prefix=None) -> torch.Tensor:
        return self.many([(inputs, tokens, mask, visual, prefix)])[0]

    def many(self, batches: Iterable[tuple]) -> list[torch.Tensor]:
        """`[ref(*batch) for batch in batches]`, switched to the reference once."""
        with self._mode():
            return [self._dists(*batch) for batch in batches]
