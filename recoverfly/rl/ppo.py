"""One PPO update over a rollout: eq. 7, L = -J_token + c_v L_V + beta L_KL.

Log-probs, values and the reference distributions are recomputed with the policy's one
teacher-forced function (`evaluate_actions`), the same numerics as the behaviour pass, so the
ratio is exactly 1 before the first step. Health metrics are means over all minibatches.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Callable

import torch

from recoverfly.config import RecoverflyConfig
from recoverfly.rl.rollout import Rollout


def stack_field(transitions, name: str) -> torch.Tensor:
    return torch.stack([getattr(t, name) for t in transitions])


def update_passes(update_epochs: int, transitions: int, global_batch: int) -> int:
    """Passes over a rollout: `update_epochs` for a full epoch, proportionally fewer (at least
    one) for a short one, e.g. the last epoch of a stage that the fresh-task budget cut off.

    Without this, the few episodes of such an epoch get as many passes as a full batch: every
    step pushes the same two or three trajectories and the ratios run away (measured on
    `default` with 8 passes: KL to the reference 0.10 -> 0.89 in one such update)."""
    share = min(1.0, transitions / max(1, global_batch))
    return max(1, round(update_epochs * share))


def ppo_update(
    policy,
    rollout: Rollout,
    cfg: RecoverflyConfig,
    optimizer_step: Callable[[torch.Tensor], float],
    generator: torch.Generator,
    reference: Callable | None = None,
    global_batch: int | None = None,
) -> dict[str, float]:
    """Run `update_passes(...)` passes of minibatch updates; returns averaged health metrics.

    `optimizer_step(loss) -> grad_norm` does backward, all-reduce, clipping and the step.
    `reference(inputs, tokens, mask) -> log_dists` gives the frozen reference's distributions.
    `global_batch` is this rank's full epoch size (default `cfg.ppo.global_batch`).
    """
    from recoverfly.policy.decode import evaluate_actions
    from recoverfly.policy.inputs import build_inputs
    from recoverfly.rl.losses import (clipped_value_loss, exact_kl, explained_variance, masked_step_mean,
                                      ppo_policy_loss)

    p = cfg.ppo
    trs = rollout.transitions
    n = len(trs)
    dev = policy.device
    tokens, masks = stack_field(trs, "tokens").to(dev), stack_field(trs, "mask").to(dev)
    old_logp = stack_field(trs, "logprobs").to(dev)
    old_values = torch.tensor([t.value for t in trs], dtype=torch.float32, device=dev)
    advantages, returns = rollout.advantages.to(dev), rollout.returns.to(dev)
    if p.normalize_advantages and n > 1:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    sums: dict[str, float] = defaultdict(float)
    count = 0
    policy.eval()  # gradients still flow; dropout stays off so the ratio starts at exactly 1
    passes = update_passes(p.update_epochs, n, global_batch if global_batch is not None else p.global_batch)
    for _ in range(passes):
        order = torch.randperm(n, generator=generator).to(dev)
        for start in range(0, n, p.minibatch):
            idx = order[start:start + p.minibatch]
            inputs = build_inputs(policy, [trs[i].obs for i in idx.tolist()])
            out = evaluate_actions(policy, inputs, tokens[idx], masks[idx], temperature=p.temperature)
            policy_loss, stats = ppo_policy_loss(p.level, out.logprobs, old_logp[idx], advantages[idx], masks[idx], p.clip)
            value_loss = clipped_value_loss(out.values, old_values[idx], returns[idx], p.value_clip)
            if reference is not None:
                with torch.no_grad():
                    ref_dists = reference(inputs, tokens[idx], masks[idx])
                kl = exact_kl(out.log_dists, ref_dists, masks[idx])
            else:
                kl = torch.zeros(())
            loss = policy_loss + p.value_coef * value_loss
            if cfg.kl.enabled and reference is not None:
                loss = loss + cfg.kl.beta * kl
            grad_norm = optimizer_step(loss)
            entropy = masked_step_mean(out.entropy, masks[idx])  # the 1/M_t average, as the loss
            for key, value in {
                "loss": loss.item(), "policy_loss": policy_loss.item(), "value_loss": value_loss.item(),
                "kl_ref": kl.item(), "entropy": entropy.item(), "grad_norm": grad_norm,
                "approx_kl": stats["approx_kl"], "clip_frac": stats["clip_frac"],
            }.items():
                sums[key] += value
            sums["ratio_min"] = min(sums.get("ratio_min", float("inf")), stats["ratio_min"])
            sums["ratio_max"] = max(sums.get("ratio_max", float("-inf")), stats["ratio_max"])
            count += 1
    metrics = {k: (v if k in ("ratio_min", "ratio_max") else v / max(count, 1)) for k, v in sums.items()}
    metrics["explained_variance"] = explained_variance(old_values, returns)
    metrics["adv_mean"] = float(rollout.advantages.mean())
    metrics["adv_std"] = float(rollout.advantages.std()) if n > 1 else 0.0
    metrics["minibatches"] = count
    metrics["passes"] = passes
    metrics["transitions"] = n
    return metrics

