"""PPO losses over action tokens (paper eqs. 5-7) and the health statistics of an update.

Shapes: B env steps (transitions), K padded action-token positions per step, A entries of
the restricted action vocabulary at each position. ``mask[t, k]`` marks valid action tokens
(by position, never by token id); ``M_t = max(1, sum_k mask[t, k])``.

Every reduction is the paper's: a per-step mean over valid tokens (1/M_t), then the mean
over the B steps (a step without valid tokens counts as a zero). Padded positions may hold
any finite or non-finite garbage: they are replaced before any arithmetic, so they get an
exact zero gradient and cannot produce NaN.

Shapes are checked strictly, never broadcast: a ``[B, 1]`` advantage against ``[B]``
log-probs would otherwise become a silent ``[B, B]`` outer product.
"""

from __future__ import annotations

import math
from typing import Literal

import torch

PolicyLevel = Literal["token", "sequence"]


# -- shape guards ------------------------------------------------------------------------
def _check_tokens(new_logp, old_logp, advantages, mask) -> None:
    if new_logp.dim() != 2:
        raise ValueError(f"new_logp must be [B, K], got {tuple(new_logp.shape)}")
    if old_logp.shape != new_logp.shape:
        raise ValueError(f"old_logp {tuple(old_logp.shape)} != new_logp {tuple(new_logp.shape)}")
    if mask.shape != new_logp.shape:
        raise ValueError(f"mask {tuple(mask.shape)} != new_logp {tuple(new_logp.shape)}")
    if mask.dtype != torch.bool:
        raise TypeError(f"mask must be a bool tensor, got {mask.dtype}")
    if advantages.shape != new_logp.shape[:1]:
        raise ValueError(
            f"advantages must be [B] = [{new_logp.shape[0]}], got {tuple(advantages.shape)}"
        )


def _check_same(name_a: str, a: torch.Tensor, name_b: str, b: torch.Tensor) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{name_a} {tuple(a.shape)} and {name_b} {tuple(b.shape)} differ")


# -- reductions --------------------------------------------------------------------------
def masked_step_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``mean_t (1/M_t) sum_k mask[t,k] x[t,k]`` for ``x, mask: [B, K]`` (eqs. 5 and 6)."""
    _check_same("x", x, "mask", mask)
    x = torch.where(mask, x, torch.zeros((), dtype=x.dtype, device=x.device))
    m_t = mask.sum(dim=1).clamp(min=1).to(x.dtype)
    return (x.sum(dim=1) / m_t).mean()


def _masked_token_mean(x: torch.Tensor, mask: torch.Tensor) -> float:
    n = int(mask.sum())
    return float(x[mask].sum()) / n if n else 0.0


def _ratio_stats(ratio: torch.Tensor, logratio: torch.Tensor, valid: torch.Tensor, clip: float) -> dict:
    """k3 approx KL (behaviour vs new), clip fraction and ratio range over valid entries."""
    with torch.no_grad():
        k3 = (ratio - 1.0) - logratio
        clipped = ((ratio - 1.0).abs() > clip).to(ratio.dtype)
        if bool(valid.any()):
            r = ratio[valid]
            rmin, rmax, rmean = float(r.min()), float(r.max()), float(r.mean())
        else:
            rmin = rmax = rmean = 1.0
        return {
            "approx_kl": _masked_token_mean(k3, valid),
            "clip_frac": _masked_token_mean(clipped, valid),
            "ratio_min": rmin,
            "ratio_max": rmax,
            "ratio_mean": rmean,
            "tokens": int(valid.sum()),
        }


# -- policy losses -----------------------------------------------------------------------
def token_ppo_loss(
    new_logp: torch.Tensor,
    old_logp: torch.Tensor,
    advantages: torch.Tensor,
    mask: torch.Tensor,
    clip: float,
) -> tuple[torch.Tensor, dict]:
    """Negative token-level clipped surrogate, eq. 5 (the loss to minimise).

    ``rho_tk = exp(new - old)``, ``s_tk = min(rho A_t, clip(rho, 1-eps, 1+eps) A_t)``,
    ``loss = -mean_t (1/M_t) sum_k m_tk s_tk``: each valid token is clipped on its own and
    shares its step's advantage. Stats (floats, over valid tokens): approx_kl (k3,
    ``(rho-1) - log rho``), clip_frac (``|rho-1| > eps``), ratio_min/max/mean, tokens.
    """
    _check_tokens(new_logp, old_logp, advantages, mask)
    zero = torch.zeros((), dtype=new_logp.dtype, device=new_logp.device)
    logratio = torch.where(mask, new_logp - old_logp.detach(), zero)
    ratio = torch.exp(logratio)
    adv = advantages.detach().to(new_logp.dtype).unsqueeze(1)
    surrogate = torch.minimum(ratio * adv, ratio.clamp(1.0 - clip, 1.0 + clip) * adv)
    loss = -masked_step_mean(surrogate, mask)
    return loss, _ratio_stats(ratio, logratio, mask, clip)


def sequence_ppo_loss(
    new_logp: torch.Tensor,
    old_logp: torch.Tensor,
    advantages: torch.Tensor,
    mask: torch.Tensor,
    clip: float,
) -> tuple[torch.Tensor, dict]:
    """Negative sequence-level clipped surrogate (the paper's Appendix C baseline).

    One joint ratio per step, ``rho_t = exp(sum_k m_tk (new - old))``, and one clip decision:
    ``loss = -mean_t min(rho_t A_t, clip(rho_t) A_t)`` over steps with a valid token (a step
    without one contributes zero). Stats as in ``token_ppo_loss`` but per step.
    """
    _check_tokens(new_logp, old_logp, advantages, mask)
    zero = torch.zeros((), dtype=new_logp.dtype, device=new_logp.device)
    logratio = torch.where(mask, new_logp - old_logp.detach(), zero).sum(dim=1)
    ratio = torch.exp(logratio)
    adv = advantages.detach().to(new_logp.dtype)
    surrogate = torch.minimum(ratio * adv, ratio.clamp(1.0 - clip, 1.0 + clip) * adv)
    has_token = mask.any(dim=1)
    loss = -torch.where(has_token, surrogate, zero).mean()
    return loss, _ratio_stats(ratio, logratio, has_token, clip)


def ppo_policy_loss(
    level: PolicyLevel,
    new_logp: torch.Tensor,
    old_logp: torch.Tensor,
    advantages: torch.Tensor,
    mask: torch.Tensor,
    clip: float,
) -> tuple[torch.Tensor, dict]:
    """Dispatch on ``cfg.ppo.level``: ``"token"`` (eq. 5) or ``"sequence"`` (baseline)."""
    if level == "token":
        return token_ppo_loss(new_logp, old_logp, advantages, mask, clip)
    if level == "sequence":
        return sequence_ppo_loss(new_logp, old_logp, advantages, mask, clip)
    raise ValueError(f"unknown PPO level {level!r}; expected 'token' or 'sequence'")


# -- value loss --------------------------------------------------------------------------
def clipped_value_loss(
    values: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor, clip: float
) -> torch.Tensor:
    """``0.5 * mean max((v - R)^2, (v_old + clip(v - v_old, -c, c) - R)^2)`` over ``[B]``."""
    _check_same("values", values, "old_values", old_values)
    _check_same("values", values, "returns", returns)
    old = old_values.detach()
    target = returns.detach()
    clipped = old + (values - old).clamp(-clip, clip)
    return 0.5 * torch.maximum((values - target) ** 2, (clipped - target) ** 2).mean()


def value_clip_fraction(values: torch.Tensor, old_values: torch.Tensor, clip: float) -> float:
    """Share of steps whose value moved more than ``clip`` from the rollout value."""
    _check_same("values", values, "old_values", old_values)
    with torch.no_grad():
        return float(((values - old_values).abs() > clip).float().mean())


# -- distributions over the valid action tokens -----------------------------------------
def support(log_dist: torch.Tensor) -> torch.Tensor:
    """Entries inside the restricted vocabulary: finite and above ``finfo.min / 2``.

    Invalid entries are expected as ``-inf`` or ``finfo.min`` (the ``finfo.min`` masking
    before ``log_softmax``); both fall outside.
    """
    return torch.isfinite(log_dist) & (log_dist > torch.finfo(log_dist.dtype).min / 2)


def _safe(log_dist: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
    return torch.where(inside, log_dist, torch.zeros((), dtype=log_dist.dtype, device=log_dist.device))


def exact_kl(log_p: torch.Tensor, log_ref: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Reference KL of eq. 6: ``mean_t (1/M_t) sum_k m_tk KL(p_tk || ref_tk)``.

    ``log_p, log_ref: [B, K, A]`` are log-distributions over the restricted action vocabulary
    (normalised over its valid entries); ``mask: [B, K]``. Per position
    ``KL = sum_{a in supp(p)} p_a (log p_a - log ref_a)``: entries outside p's support add
    exactly 0 (no ``0 * -inf``); an entry where p > 0 but ref is masked gives ``+inf``
    (a reference that forbids a policy action). Computed in at least float32.
    """
    if log_p.dim() != 3:
        raise ValueError(f"log_p must be [B, K, A], got {tuple(log_p.shape)}")
    _check_same("log_p", log_p, "log_ref", log_ref)
    _check_same("mask", mask, "log_p[..., 0]", log_p[..., 0])
    if mask.dtype != torch.bool:
        raise TypeError(f"mask must be a bool tensor, got {mask.dtype}")
    dtype = torch.promote_types(log_p.dtype, torch.float32)
    lp, lr = log_p.to(dtype), log_ref.to(dtype)
    inside = support(lp) & mask.unsqueeze(-1)
    lp_s, lr_s = _safe(lp, inside), torch.where(inside, lr, torch.zeros((), dtype=dtype, device=lr.device))
    per_entry = torch.where(inside, lp_s.exp() * (lp_s - lr_s), torch.zeros((), dtype=dtype, device=lp.device))
    return masked_step_mean(per_entry.sum(dim=-1), mask)



def explained_variance(values: torch.Tensor, returns: torch.Tensor) -> float:
    """``1 - Var[R - V] / Var[R]``: 1 is a perfect critic, 0 a constant one; NaN if Var[R] = 0."""
    _check_same("values", values, "returns", returns)
    with torch.no_grad():
        v = values.detach().double().flatten()
        r = returns.detach().double().flatten()
        var_r = float(r.var(unbiased=False)) if r.numel() else 0.0
        if var_r == 0.0:
            return math.nan
        return 1.0 - float((r - v).var(unbiased=False)) / var_r
