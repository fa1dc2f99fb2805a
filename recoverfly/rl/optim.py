"""Optimiser construction and the guarded gradient step shared by BC and RL.

AdamW with one param group per role (``"policy"``: LoRA/backbone, ``"value"``: value head),
each with its own peak lr (paper: 5e-5 and 1e-4, weight decay 0.03). ``clip_and_check``
refuses to step on a non-finite loss or gradient: it raises ``NonFiniteError`` *before*
touching the gradients, so the caller can stop with a clear message instead of silently
writing NaN weights into a checkpoint.
"""

from __future__ import annotations

import math
from typing import Iterable, Mapping

import torch

from recoverfly.errors import UserError

GROUPS = ("policy", "value")


def split_params(model: torch.nn.Module) -> dict[str, list[torch.nn.Parameter]]:
    """``{"policy": trainable parameters outside the value head, "value": the value head's}``,
    in the model's parameter order: the two groups `build_optimizer` takes."""
    value = list(model.value_head.parameters())
    value_ids = {id(p) for p in value}
    return {"policy": [p for p in model.parameters() if p.requires_grad and id(p) not in value_ids], "value": value}


class NonFiniteError(UserError):
    """The loss or the gradient norm is NaN/Inf: training diverged."""


def build_optimizer(
    param_groups: Mapping[str, Iterable[torch.nn.Parameter]],
    policy_lr: float,
    value_lr: float,
    weight_decay: float,
) -> torch.optim.AdamW:
    """AdamW over ``{"policy": params, "value": params}``; groups keep ``group["name"]``.

    Parameters with ``requires_grad=False`` are left out; an empty group is left out too
    (e.g. no value head in BC), but at least one trainable parameter is required.
    """
    unknown = set(param_groups) - set(GROUPS)
    if unknown:
        raise ValueError(f"unknown param groups {sorted(unknown)}; expected {list(GROUPS)}")
    lrs = {"policy": policy_lr, "value": value_lr}
    groups, seen = [], set()
    for name in GROUPS:
        params = [p for p in param_groups.get(name, ()) if p.requires_grad]
        for p in params:
            if id(p) in seen:
                raise ValueError(f"a parameter is listed in more than one group (again in {name!r})")
            seen.add(id(p))
        if params:
            groups.append({"params": params, "lr": lrs[name], "weight_decay": weight_decay, "name": name})
    if not groups:
        raise ValueError("no trainable parameters were given to the optimizer")
    return torch.optim.AdamW(groups, lr=policy_lr, weight_decay=weight_decay)


def clip_and_check(
    params: Iterable[torch.nn.Parameter], max_norm: float, loss: torch.Tensor | float | None = None
) -> float:
    """Clip the global gradient L2 norm to ``max_norm``; return the norm *before* clipping.

    Raises ``NonFiniteError`` (gradients untouched) when ``loss`` or the norm is NaN/Inf.
    """
    if loss is not None:
        value = float(loss.detach()) if isinstance(loss, torch.Tensor) else float(loss)
        if not math.isfinite(value):
            raise NonFiniteError(
                f"the training loss is {value}: training diverged; lower the learning rate "
                "(ppo.policy_lr / ppo.value_lr) or resume from the last checkpoint"
            )
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return 0.0
    norm = torch.linalg.vector_norm(
        torch.stack([torch.linalg.vector_norm(g.detach(), 2.0).to(torch.float32) for g in grads]), 2.0
    )
    total = float(norm)
    if not math.isfinite(total):
        raise NonFiniteError(
            f"the gradient norm is {total}: training diverged; lower the learning rate "
            "(ppo.policy_lr / ppo.value_lr) or ppo.grad_clip, or resume from the last checkpoint"
        )
    coef = max_norm / (total + 1e-6)
    if coef < 1.0:
        for g in grads:
            g.detach().mul_(coef)
    return total
