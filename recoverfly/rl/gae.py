"""Generalised advantage estimation (paper eq. 4) with terminated and truncated kept apart.

Layout: time-major tensors ``[T, N]`` (T steps of N parallel env slots), or ``[T]`` for one
sequence. Row ``t`` of slot ``n`` is one env step; an auto-reset slot simply continues with
the next episode in the following row, and the episode boundary is marked by the flags.

    delta_t = r_t + gamma * (1 - terminated_t) * V(s_{t+1}) - V(s_t)
    A_t     = delta_t + gamma * lam * (1 - done_t) * A_{t+1},   done_t = terminated_t | truncated_t
    R_t     = A_t + V(s_t)                                       (the value target)

``next_values[t]`` is V of the *true* next state of step t: for a truncated step (time limit,
rollout cut) it is V of the final observation before auto-reset, so truncation bootstraps;
for a terminated step it is ignored. The lambda-chain is cut at every episode boundary and
at the end of the rollout (A_T = 0), where ``next_values[T-1]`` supplies the bootstrap.
"""

from __future__ import annotations

import torch


def _flag(name: str, x: torch.Tensor) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dtype == torch.bool:
        return x
    if not bool(((x == 0) | (x == 1)).all()):
        raise ValueError(f"{name} must be boolean or hold only 0/1")
    return x != 0


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    terminated: torch.Tensor,
    truncated: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Return ``(advantages, returns)``, both shaped like ``rewards`` (``[T, N]`` or ``[T]``).

    All five inputs must have exactly the same shape (no broadcasting: a ``[T]`` against a
    ``[T, 1]`` is an error, not an outer product). Computed without gradient, in the dtype
    of ``rewards`` (use float32 or float64).
    """
    tensors = {"rewards": rewards, "values": values, "next_values": next_values}
    for name, x in tensors.items():
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        if not x.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got {x.dtype}")
    shape = rewards.shape
    if rewards.dim() not in (1, 2) or shape[0] == 0:
        raise ValueError(f"rewards must be [T] or [T, N] with T >= 1, got {tuple(shape)}")
    for name, x in {**tensors, "terminated": terminated, "truncated": truncated}.items():
        if isinstance(x, torch.Tensor) and x.shape != shape:
            raise ValueError(f"{name} has shape {tuple(x.shape)}, expected {tuple(shape)} like rewards")
    if not (0.0 <= gamma <= 1.0 and 0.0 <= lam <= 1.0):
        raise ValueError(f"gamma and lam must lie in [0, 1], got gamma={gamma}, lam={lam}")
    term = _flag("terminated", terminated)
    done = term | _flag("truncated", truncated)

    with torch.no_grad():
        dtype = rewards.dtype
        r = rewards.detach()
        v = values.detach().to(dtype)
        nv = next_values.detach().to(dtype)
        not_term = (~term).to(dtype)
        not_done = (~done).to(dtype)
        deltas = r + gamma * not_term * nv - v
        advantages = torch.zeros_like(r)
        running = torch.zeros_like(r[0])
        for t in range(shape[0] - 1, -1, -1):
            running = deltas[t] + gamma * lam * not_done[t] * running
            advantages[t] = running
        returns = advantages + v
    return advantages, returns
