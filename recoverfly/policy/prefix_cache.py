"""The frozen decoder layers below RL's adapter, computed once per rollout (`ppo.prefix_cache`).

With `policy.lora.layers: N` the adapter sits on the last N decoder layers only, and the vision
path, the input embeddings and the layers below do not train. The hidden states entering the
first adapted layer are then a fixed function of a transition's observation and action tokens:
a PPO update computes them once per rollout epoch, and each micro-batch of each pass (the
policy and the reference alike: the reference differs in the adapter only) runs from there. On
`default` with `lora.layers: 1` a teacher-forced forward + backward of 32 transitions runs the
last layer alone: ~10 against ~31 ms (issue 12).

The same mathematics in other rounding: the cached rows were computed in chunks of the buffer's
order, padded to their chunk's longest prompt, where the uncached forward batches the rows of
a shuffled micro-batch (`ppo.prefix_cache` is in no hash). Needs the row-reading decoder path
(`policy.last_layer_rows` read, or auto on a Llama decoder), which runs the layers one by one.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import torch

from recoverfly.policy.decode import eval_mode, position_ids_from_mask, teacher_forced_sequence
from recoverfly.policy.read_rows import layers_forward


@dataclass
class Prefix:
    """Hidden states entering decoder layer `first`, [B, L, hidden], and their attention mask [B, L]."""

    hidden: torch.Tensor
    mask: torch.Tensor
    first: int


def first_trained_layer(policy) -> int | None:
    """The first decoder layer with a trainable parameter, when it is not the first one and
    nothing the decoder reads before it trains (vision path, input embeddings, the layers
    below); None when there is nothing frozen to compute once."""
    if not policy.reads_rows or any(p.requires_grad for p in policy.vision_parameters()):
        return None
    if policy.backbone.get_input_embeddings().weight.requires_grad:
        return None
    for index, layer in enumerate(policy.decoder().layers):
        if any(p.requires_grad for p in layer.parameters()):
            return index or None
    return None


class PrefixCache:
    """The prefixes of a buffer's rows, kept in one tensor: `rows(index)` gives a micro-batch's,
    with the prompt padding every one of its rows has dropped (as `PolicyInputs.trimmed`)."""

    def __init__(self, policy, first: int, chunks: Iterable[tuple], visual_tokens: int) -> None:
        """`chunks`: (inputs, tokens, visual) of consecutive rows, `visual` their visual tokens or None."""
        self.first, self.visual = first, visual_tokens
        parts = []
        with torch.no_grad(), eval_mode(policy), policy.precision():
            for inputs, tokens, visual in chunks:
                seq, mask = teacher_forced_sequence(policy, inputs, tokens, visual)
                parts.append((layers_forward(policy.decoder(), seq, mask, position_ids_from_mask(mask), first), mask))
        length = max(mask.shape[1] for _, mask in parts)
        self.hidden = torch.cat([self._padded(h, length) for h, _ in parts])
        self.mask = torch.cat([self._padded(m, length) for _, m in parts])

    def _padded(self, x: torch.Tensor, length: int) -> torch.Tensor:
        """Pad columns inserted after the visual tokens, where the prompt's left padding sits."""
        pad = torch.zeros(x.shape[0], length - x.shape[1], *x.shape[2:], dtype=x.dtype, device=x.device)
        return torch.cat([x[:, : self.visual], pad, x[:, self.visual:]], 1)

    def rows(self, index: torch.Tensor) -> Prefix:
        hidden, mask = self.hidden[index], self.mask[index]
        padding = int((mask[:, self.visual:] == 0).sum(1).min())  # leading pad columns all rows share
        keep = torch.cat([torch.arange(self.visual), torch.arange(self.visual + padding, mask.shape[1])]).to(mask.device)
        return Prefix(hidden[:, keep], mask[:, keep], self.first)
