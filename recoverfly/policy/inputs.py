"""Observations -> policy tensors: the two RGB views and the left-padded prompt ids.

Only `front_rgb`, `down_rgb` and `prompt` are read (the pose is privileged). Text is
`<s> {prompt} Action:`; a batch is left-padded to its longest prompt and every forward derives
position ids from the attention mask, so a row's result does not depend on its batch-mates'
padding (re-padding through `PolicyInputs.cat` is therefore safe).
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from recoverfly.policy.tokenizer import ACTION_SUFFIX


@dataclass
class PolicyInputs:
    pixels: torch.Tensor | None  # float32[B, 2, 3, H, W] in [0, 1]; view 0 front, view 1 down; None where
    # the visual tokens come from elsewhere (a rollout's, `RolloutBuffer.policy_inputs(pixels=False)`)
    input_ids: torch.LongTensor  # [B, L], left-padded
    attention_mask: torch.LongTensor  # [B, L]
    pad_id: int = 0

    def __len__(self) -> int:
        return self.input_ids.shape[0]

    def to(self, device: torch.device | str) -> "PolicyInputs":
        pixels = None if self.pixels is None else self.pixels.to(device)
        return PolicyInputs(pixels, self.input_ids.to(device), self.attention_mask.to(device), self.pad_id)

    def select(self, index: torch.Tensor | Sequence[int] | slice) -> "PolicyInputs":
        """Rows `index`, with common left padding trimmed."""
        if not isinstance(index, slice):
            index = torch.as_tensor(index, dtype=torch.long, device=self.input_ids.device)
        pixels = None if self.pixels is None else self.pixels[index]
        return PolicyInputs(pixels, self.input_ids[index], self.attention_mask[index], self.pad_id).trimmed()

    def trimmed(self) -> "PolicyInputs":
        """Drop the leading columns that are padding in every row."""
        keep = int(self.attention_mask.sum(1).max().item()) if len(self) else 0
        return PolicyInputs(self.pixels, self.input_ids[:, -keep:] if keep else self.input_ids[:, :0],
                            self.attention_mask[:, -keep:] if keep else self.attention_mask[:, :0], self.pad_id)

    @staticmethod
    def cat(parts: Sequence["PolicyInputs"]) -> "PolicyInputs":
        """Stack batches, re-padding on the left to the longest prompt."""
        if not parts:
            raise ValueError("PolicyInputs.cat needs at least one batch")
        length = max(p.input_ids.shape[1] for p in parts)
        pad_id = parts[0].pad_id

        def left_pad(x: torch.Tensor, value: int) -> torch.Tensor:
            return torch.nn.functional.pad(x, (length - x.shape[1], 0), value=value)

        with_pixels = [p.pixels is not None for p in parts]
        if any(with_pixels) and not all(with_pixels):
            raise ValueError("PolicyInputs.cat: batches with pixels and batches without")
        return PolicyInputs(
            torch.cat([p.pixels for p in parts]) if all(with_pixels) else None,
            torch.cat([left_pad(p.input_ids, pad_id) for p in parts]),
            torch.cat([left_pad(p.attention_mask, 0) for p in parts]),
            pad_id,
        )


def images_to_tensor(obs: dict[str, Any]) -> torch.Tensor:
    """uint8 front/down [H, W, 3] -> float32[2, 3, H, W] in [0, 1]."""
    views = []
    for key in ("front_rgb", "down_rgb"):
        img = np.asarray(obs[key])
        if img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"observation {key!r} must be [H, W, 3], got shape {img.shape}")
        views.append(torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1))
    return torch.stack(views).float().div_(255.0)


_PROMPT_IDS: "weakref.WeakKeyDictionary[Any, dict[tuple[int, int, str], tuple[int, ...]]]" = weakref.WeakKeyDictionary()
_PROMPT_CACHE_SIZE = 65536  # distinct prompts kept per tokenizer (the benchmark's are a few hundred)


def prompt_ids(tokenizer: Any, prompt: str) -> list[int]:
    """`<s> prompt Action:` as token ids. Memoised per tokenizer: an episode's prompt repeats at
    every step, and tokenising 16 of them costs ~1.0 ms of an ~11 ms policy step (0.15 ms
    remembered; issue 12)."""
    try:
        cache = _PROMPT_IDS.setdefault(tokenizer, {})
    except TypeError:  # a tokenizer that cannot be weakly referenced: no cache
        cache = None
    key = (len(tokenizer), tokenizer.bos_token_id, prompt)  # tokens added or BOS changed later: a new entry
    ids = cache.get(key) if cache is not None else None
    if ids is None:
        text = f"{prompt.strip()} {ACTION_SUFFIX}".strip()
        ids = (tokenizer.bos_token_id, *tokenizer(text, add_special_tokens=False)["input_ids"])
        if cache is not None and len(cache) < _PROMPT_CACHE_SIZE:
            cache[key] = ids
    return list(ids)


def build_inputs(policy: Any, obs_list: Sequence[dict[str, Any]], device: torch.device | str | None = None) -> PolicyInputs:
    """A batch of env observations -> PolicyInputs on the policy's device."""
    input_ids, mask = pad_prompts(policy.tokenizer, [o["prompt"] for o in obs_list])
    pixels = torch.stack([images_to_tensor(o) for o in obs_list])
    return PolicyInputs(pixels, input_ids, mask, policy.tokenizer.pad_token_id).to(
        device if device is not None else policy.device)


def pad_prompts(tokenizer: Any, prompts: Sequence[str]) -> tuple[torch.LongTensor, torch.LongTensor]:
    """Prompt ids left-padded to the longest, and their attention mask: `[B, L]` each."""
    ids = [prompt_ids(tokenizer, p) for p in prompts]
    length = max(len(i) for i in ids)
    pad = tokenizer.pad_token_id
    input_ids = torch.tensor([[pad] * (length - len(i)) + i for i in ids], dtype=torch.long)
    mask = torch.tensor([[0] * (length - len(i)) + [1] * len(i) for i in ids], dtype=torch.long)
    return input_ids, mask
