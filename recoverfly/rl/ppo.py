"""One PPO update over a rollout buffer: eq. 7, L = -J_token + c_v L_V + beta L_KL.

Batch semantics as RLinf's training loop: each pass shuffles the epoch's transitions, splits
them into global batches of `ppo.global_batch` (over all ranks: each rank takes its share),
and every global batch is one optimizer step, its gradient accumulated over micro-batches of
`ppo.micro_batch` (each micro-batch's mean loss weighted by its share of the step, so the step
does not depend on the micro-batch size beyond fp32 rounding). The LR schedule steps once per
optimizer step (`ppo.lr_schedule_unit: optimizer_step`, RLinf) or once per update (`epoch`,
the published tiny/default results).

Log-probs, values and the reference distributions are recomputed with the policy's one
teacher-forced function (`evaluate_actions`), the same numerics as the behaviour pass, so the
ratio is exactly 1 before the first step. Health metrics are means over all micro-batches.

Work done once per rollout instead of per micro-batch: the frozen reference's distributions
(`ppo.reference_pass: rollout`; they cannot change during the update, but rows batched with
other rows round differently, so tiny/default keep `micro_batch`), and, while the vision
encoder is frozen, the visual tokens, taken from the rollout (`ppo.visual_cache`,
bit-identical: the encoder's per-sample results do not depend on the batch), and, with the
adapter on the last decoder layers only (`policy.lora.layers`), the frozen layers below it
(`ppo.prefix_cache`, `policy/prefix_cache.py`; other rounding).
"""

from __future__ import annotations

import math
from collections import defaultdict

import torch

from recoverfly.config import RecoverflyConfig
from recoverfly.rl import log_keys as K
from recoverfly.rl.buffer import RolloutBuffer
from recoverfly.rl.reference import Reference


def update_passes(update_epochs: int, transitions: int, rollout_batch: int) -> int:
    """Passes over a rollout: `update_epochs` for a full epoch, proportionally fewer (at least
    one) for a short one, e.g. the last epoch of a stage that the fresh-task budget cut off.

    Without this, the few episodes of such an epoch get as many passes as a full batch: every
    step pushes the same two or three trajectories and the ratios run away (measured on
    `default` with 8 passes: KL to the reference 0.10 -> 0.89 in one such update)."""
    share = min(1.0, transitions / max(1, rollout_batch))
    return max(1, round(update_epochs * share))


def rank_batches(cfg: RecoverflyConfig, world_size: int) -> tuple[int, int, int]:
    """This rank's (rollout batch, global batch, micro-batch): the first two are split over
    the ranks; the micro-batch is a per-rank forward chunk (as RLinf's micro_batch_size)."""
    p = cfg.ppo
    rollout = max(1, p.rollout_batch // world_size)
    step = max(1, p.global_batch // world_size)
    return rollout, step, min(p.micro_batch, step)


def planned_optimizer_steps(cfg: RecoverflyConfig) -> int:
    """Optimizer steps of a stage of full epochs: what the LR schedule spans in the
    `optimizer_step` unit (episodes unit: each epoch counted at `rollout_batch` transitions;
    steps past the plan keep the final factor)."""
    p = cfg.ppo
    return p.rollout_epochs * p.update_epochs * math.ceil(p.rollout_batch / p.global_batch)


def ppo_update(
    policy,
    buffer: RolloutBuffer,
    cfg: RecoverflyConfig,
    loop,
    generator: torch.Generator,
    reference: Reference | None = None,
    world_size: int = 1,
    value_only: bool = False,
) -> dict[str, float]:
    """Run `update_passes(...)` passes of optimizer steps over `buffer`; returns the log's
    `train/` metrics (and the rollout's advantage statistics).

    `loop` is the `TrainLoop` (gradient accumulation, all-reduce, clipped step, LR schedule).
    `reference` (`rl.reference.Reference`) gives the frozen reference's distributions.
    `value_only` (a critic warm-up epoch): only the value head learns, from c_v L_V; the policy
    is not updated, so it stays equal to its reference (KL 0, not recomputed).
    """
    from recoverfly.policy.decode import evaluate_actions
    from recoverfly.policy.prefix_cache import PrefixCache, first_trained_layer
    from recoverfly.rl.losses import (clipped_value_loss, exact_kl, explained_variance, masked_step_mean,
                                      ppo_policy_loss)
    from recoverfly.rl.optim import split_params

    p = cfg.ppo
    n = len(buffer)
    dev = policy.device
    rollout_batch, global_batch, micro_batch = rank_batches(cfg, world_size)
    tokens, masks = buffer.tokens.to(dev), buffer.mask.to(dev)
    old_logp = buffer.logprobs.to(dev)
    old_values = buffer.values.float().to(dev)
    advantages, returns = buffer.advantages.to(dev), buffer.returns.to(dev)
    if p.normalize_advantages and n > 1:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    frozen = split_params(policy)["policy"] if value_only else ()
    cached_visual = buffer.visual if p.visual_cache and policy.vision_frozen else None

    # pixels only where the images are encoded: with the visual tokens kept the vision path is
    # frozen, so the reference is the same model with its adapter off and reads them too
    pixels = cached_visual is None

    def visual(idx_cpu):
        return None if cached_visual is None else cached_visual[idx_cpu].to(dev)

    def inputs_of(rows):
        return buffer.policy_inputs(policy, rows, pixels=pixels)

    first = first_trained_layer(policy) if p.prefix_cache and n else None
    prefixes = None if first is None else PrefixCache(
        policy, first, ((inputs_of(rows), tokens[rows.to(dev)], visual(rows))
                        for rows in torch.arange(n).split(micro_batch)), policy.num_visual_tokens)

    def forward_inputs(idx_cpu):
        """A micro-batch's (inputs, visual tokens, prefix): the prefix alone when it is cached."""
        if prefixes is not None:
            return None, None, prefixes.rows(idx_cpu.to(dev))
        return inputs_of(idx_cpu), visual(idx_cpu), None

    def reference_batch(idx_cpu):
        inputs, vis, prefix = forward_inputs(idx_cpu)
        idx = idx_cpu.to(dev)
        return inputs, tokens[idx], masks[idx], vis, prefix

    ref_all = None
    if reference is not None and not value_only and p.reference_pass == "rollout":
        with torch.no_grad():
            ref_all = torch.cat(reference.many(reference_batch(rows) for rows in torch.arange(n).split(micro_batch))) \
                if n else None
    sums: dict[str, float] = defaultdict(float)
    micro_count = steps = 0
    lrs = loop.lrs()  # the learning rates of the update's first optimizer step
    policy.eval()  # gradients still flow; dropout stays off so the ratio starts at exactly 1
    passes = update_passes(p.update_epochs, n, rollout_batch)
    for micro_batches in buffer.batches(passes, global_batch, micro_batch, generator):
        step_size = sum(len(m) for m in micro_batches)
        for idx_cpu in micro_batches:
            idx = idx_cpu.to(dev)
            inputs, vis, prefix = forward_inputs(idx_cpu)
            out = evaluate_actions(policy, inputs, tokens[idx], masks[idx], temperature=p.temperature, visual=vis,
                                   prefix=prefix)
            policy_loss, stats = ppo_policy_loss(p.level, out.logprobs, old_logp[idx], advantages[idx], masks[idx], p.clip)
            value_loss = clipped_value_loss(out.values, old_values[idx], returns[idx], p.value_clip)
            if reference is not None and not value_only:
                if ref_all is not None:
                    ref_dists = ref_all[idx]
                else:
                    with torch.no_grad():
                        ref_dists = reference(inputs, tokens[idx], masks[idx], visual=vis, prefix=prefix)
                kl = exact_kl(out.log_dists, ref_dists, masks[idx])
            else:
                kl = torch.zeros(())
            if value_only:
                loss = p.value_coef * value_loss
            else:
                loss = policy_loss + p.value_coef * value_loss
                if cfg.kl.enabled and reference is not None:
                    loss = loss + cfg.kl.beta * kl
            # each micro-batch's mean weighted by its share: the step's loss is the global batch's mean
            loop.accumulate(loss if len(micro_batches) == 1 else loss * (len(idx_cpu) / step_size))
            entropy = masked_step_mean(out.entropy, masks[idx])  # the 1/M_t average, as the loss
            for key, value in {
                K.LOSS: loss.item(), K.POLICY_LOSS: policy_loss.item(), K.VALUE_LOSS: value_loss.item(),
                K.KL_REF: kl.item(), K.ENTROPY: entropy.item(),
                K.APPROX_KL: stats["approx_kl"], K.CLIP_FRAC: stats["clip_frac"],
            }.items():
                sums[key] += value
            sums[K.RATIO_MIN] = min(sums.get(K.RATIO_MIN, float("inf")), stats["ratio_min"])
            sums[K.RATIO_MAX] = max(sums.get(K.RATIO_MAX, float("-inf")), stats["ratio_max"])
            micro_count += 1
        sums[K.GRAD_NORM] += loop.apply(frozen)
        steps += 1
        if p.lr_schedule_unit == "optimizer_step":
            loop.schedule_step()
    if p.lr_schedule_unit == "epoch":
        loop.schedule_step()
    metrics = {k: v if k in (K.RATIO_MIN, K.RATIO_MAX) else v / max(micro_count, 1) for k, v in sums.items()}
    metrics[K.GRAD_NORM] = sums[K.GRAD_NORM] / max(steps, 1)
    metrics[K.EXPLAINED_VARIANCE] = explained_variance(old_values, returns)
    metrics[K.ADV_MEAN] = float(buffer.advantages.mean())
    metrics[K.ADV_STD] = float(buffer.advantages.std()) if n > 1 else 0.0
    metrics[K.OPTIMIZER_STEPS] = steps
    metrics[K.MICRO_BATCHES] = micro_count
    metrics[K.PASSES] = passes
    metrics[K.TRANSITIONS] = n
    metrics[K.VALUE_ONLY] = value_only
    metrics[K.LR_POLICY] = lrs.get("lr_policy", 0.0)
    metrics[K.LR_VALUE] = lrs.get("lr_value", 0.0)
    return metrics
