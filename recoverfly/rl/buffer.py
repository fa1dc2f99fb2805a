"""One rollout epoch's steps in preallocated arrays `[transitions, ...]` (SB3's RolloutBuffer).

The collector `add`s a row per policy step (observation, action tokens, behaviour log-probs,
value) and fills in its reward, event, end flags and bootstrap value as they become known.
`finish` puts the rows in trajectory-segment order (a segment is one episode's part of the
epoch; rows of an episode re-run after a worker crash are dropped) and computes advantages and
returns once, with `compute_gae` over the whole buffer: every segment's last step ends the
lambda-chain, so one pass equals a pass per segment. The update then reads index batches
(`batches`: shuffled per pass, split into global batches, then micro-batches) and the policy
inputs of a batch (`policy_inputs`), the prompts tokenised once per epoch.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import numpy as np
import torch

# per-row tensors: name -> dtype (shape after the row axis comes from the first row added)
_FIELDS = {
    "front_rgb": torch.uint8, "down_rgb": torch.uint8,  # [H, W, 3]
    "tokens": torch.long, "mask": torch.bool, "logprobs": torch.float32,  # [K]
    "values": torch.float64, "rewards": torch.float64, "next_values": torch.float64,
    "terminated": torch.bool, "truncated": torch.bool, "cut": torch.bool, "invalid": torch.bool,
    "visual_tokens": torch.float32,  # [V, hidden] while the vision encoder is frozen, else one 0 per row
}


class RolloutBuffer:
    def __init__(self, capacity: int = 64) -> None:
        self.capacity = max(1, capacity)
        self.size = 0
        self.prompts: list[str] = []
        self.task_ids: list[str] = []
        self.events: list[str | None] = []
        self.advantages: torch.Tensor | None = None  # float32 [size], after finish()
        self.returns: torch.Tensor | None = None
        self._prompt_ids: tuple[torch.Tensor, torch.Tensor, int] | None = None
        self._allocated = False
        self._has_visual = False

    def __len__(self) -> int:
        return self.size

    # -- filling ----------------------------------------------------------------------
    def _allocate(self, row: dict) -> None:
        for name, dtype in _FIELDS.items():
            first = torch.as_tensor(row[name]) if name in row else None
            shape = tuple(first.shape) if first is not None else ()
            dtype = first.dtype if first is not None and name == "logprobs" else dtype  # as the policy gives them
            setattr(self, name, torch.zeros((self.capacity, *shape), dtype=dtype))
        self._allocated = True

    def _grow(self) -> None:
        self.capacity = max(1, 2 * self.capacity)
        for name in _FIELDS:
            old = getattr(self, name)
            new = torch.zeros((self.capacity, *old.shape[1:]), dtype=old.dtype)
            new[: self.size] = old[: self.size]
            setattr(self, name, new)

    def add(self, obs: dict, tokens: torch.Tensor, mask: torch.Tensor, logprobs: torch.Tensor, value: float,
            task_id: str, invalid: bool, visual: torch.Tensor | None = None) -> int:
        """Append one policy step (reward, flags and bootstrap filled in later); returns its row.
        `visual`: the step's visual tokens (`ActOutput.visual`), given for every row or none."""
        row = {"front_rgb": np.asarray(obs["front_rgb"]), "down_rgb": np.asarray(obs["down_rgb"]),
               "tokens": tokens, "mask": mask, "logprobs": logprobs}
        if visual is not None:
            row["visual_tokens"] = visual
        if not self._allocated:
            self._allocate(row)
            self._has_visual = visual is not None
        elif (visual is not None) != self._has_visual:
            raise ValueError("RolloutBuffer.add: visual tokens must be given for every row or for none")
        elif self.size == self.capacity:
            self._grow()
        i = self.size
        for name, value_ in row.items():
            getattr(self, name)[i] = torch.as_tensor(value_)
        self.values[i] = value
        self.invalid[i] = invalid
        self.prompts.append(obs["prompt"])
        self.task_ids.append(task_id)
        self.events.append(None)
        self.size += 1
        return i

    @property
    def visual(self) -> torch.Tensor | None:
        """The rows' visual tokens [size, V, hidden], or None when the rollout kept none."""
        return self.visual_tokens[: self.size] if self._has_visual else None

    def obs(self, row: int) -> dict:
        """The policy observation of a row (a view into the arrays)."""
        return {"front_rgb": self.front_rgb[row].numpy(), "down_rgb": self.down_rgb[row].numpy(),
                "prompt": self.prompts[row]}

    # -- closing the epoch --------------------------------------------------------------
    def finish(self, segments: Sequence[Sequence[int]], gamma: float, lam: float) -> None:
        """Keep the rows of `segments` in their order; advantages and returns by GAE."""
        from recoverfly.rl.gae import compute_gae

        order = [i for seg in segments for i in seg]
        self._take(torch.tensor(order, dtype=torch.long))
        if not self.size:
            return
        seg_end = torch.zeros(self.size, dtype=torch.bool)
        seg_end[torch.tensor(np.cumsum([len(s) for s in segments if len(s)]) - 1, dtype=torch.long)] = True
        adv, ret = compute_gae(self.rewards, self.values, self.next_values, self.terminated,
                               self.truncated | self.cut | seg_end, gamma, lam)
        self.advantages, self.returns = adv.float(), ret.float()

    def truncate(self, n: int) -> None:
        """Keep the first `n` rows (torchrun: every rank takes the same optimizer steps)."""
        self._take(torch.arange(min(n, self.size)))
        if self.advantages is not None:
            self.advantages, self.returns = self.advantages[: self.size], self.returns[: self.size]

    def _take(self, index: torch.Tensor) -> None:
        if self._allocated:
            for name in _FIELDS:
                setattr(self, name, getattr(self, name)[index])
        rows = index.tolist()
        self.prompts = [self.prompts[i] for i in rows]
        self.task_ids = [self.task_ids[i] for i in rows]
        self.events = [self.events[i] for i in rows]
        self.size = self.capacity = len(rows)
        self._prompt_ids = None

    # -- reading ------------------------------------------------------------------------
    def batches(self, passes: int, global_batch: int, micro_batch: int,
                generator: torch.Generator) -> Iterator[list[torch.Tensor]]:
        """Per optimizer step, its micro-batches' row indices: each pass shuffles the rows
        (one `randperm` from `generator`), splits them into global batches (the last may be
        short), and each global batch into micro-batches (RLinf's training loop)."""
        for _ in range(passes):
            order = torch.randperm(self.size, generator=generator)
            for start in range(0, self.size, global_batch):
                chunk = order[start:start + global_batch]
                yield [chunk[m:m + micro_batch] for m in range(0, len(chunk), micro_batch)]

    def optimizer_steps(self, passes: int, global_batch: int) -> int:
        return passes * math.ceil(self.size / global_batch)

    def policy_inputs(self, policy, index: torch.Tensor, pixels: bool = True):
        """The policy inputs of rows `index`, as `build_inputs` would give for their
        observations (the same ids, padding and pixels); prompts are tokenised once.
        `pixels=False`: none, for an update that reads the rows' kept visual tokens (the pixels
        of 32 rows cost 0.7 ms to build: ~1% of a `default` update, more where every
        micro-batch builds its inputs; issue 12)."""
        from recoverfly.policy.inputs import PolicyInputs, pad_prompts

        if self._prompt_ids is None:
            ids, attn = pad_prompts(policy.tokenizer, self.prompts)
            self._prompt_ids = (ids, attn, policy.tokenizer.pad_token_id)
        ids, attn, pad = self._prompt_ids
        # [B, 2, 3, H, W] contiguous, as build_inputs stacks them (the layout can change kernels)
        images = None
        if pixels:
            images = torch.stack([self.front_rgb[index], self.down_rgb[index]], 1).permute(0, 1, 4, 2, 3).contiguous()
            images = images.float().div_(255.0)
        inputs = PolicyInputs(images, ids[index], attn[index], pad).trimmed()
        return inputs.to(policy.device)
