"""Learning-rate schedule: linear warm-up, then cosine decay to ``decay * peak`` (paper:
cosine, 10 warm-up steps, decay factor 0.01 = final lr / peak lr).

A "step" is one ``scheduler.step()`` call; the trainer decides whether that is an
optimizer step or a rollout epoch. Multiplier m(step) of the peak lr:

    step < warmup:  m = (step + 1) / warmup           (the first step already learns)
    otherwise:      p = (step - warmup) / max(1, total_steps - 1 - warmup), clipped to [0, 1]
                    m = decay + (1 - decay) * (1 + cos(pi p)) / 2

so m = 1 at step ``warmup`` and m = ``decay`` at the last step ``total_steps - 1`` (and
after it). With warmup >= total_steps the run never leaves warm-up.
"""

from __future__ import annotations

import math
from functools import partial

import torch


def lr_lambda(step: int, total_steps: int, warmup: int, decay: float) -> float:
    """The multiplier of the peak learning rate at ``step`` (0-based)."""
    if total_steps < 1 or warmup < 0 or not 0.0 <= decay <= 1.0 or step < 0:
        raise ValueError(
            f"need total_steps >= 1, warmup >= 0, 0 <= decay <= 1, step >= 0; got "
            f"{total_steps}, {warmup}, {decay}, {step}"
        )
    if step < warmup:
        return (step + 1) / warmup
    p = min(1.0, (step - warmup) / max(1, total_steps - 1 - warmup))
    return decay + (1.0 - decay) * 0.5 * (1.0 + math.cos(math.pi * p))


def build_scheduler(
    optimizer: torch.optim.Optimizer, total_steps: int, warmup: int, decay: float
) -> torch.optim.lr_scheduler.LambdaLR:
    """A ``LambdaLR`` applying ``lr_lambda`` to every param group (each keeps its own peak)."""
    lr_lambda(0, total_steps, warmup, decay)  # validate once, eagerly
    fn = partial(_multiplier, total_steps=total_steps, warmup=warmup, decay=decay)
    return torch.optim.lr_scheduler.LambdaLR(optimizer, fn)


def _multiplier(step: int, total_steps: int, warmup: int, decay: float) -> float:
    return lr_lambda(step, total_steps, warmup, decay)
