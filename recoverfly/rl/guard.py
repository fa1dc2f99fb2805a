"""Stop a diverging run before it saves: the weights and the sampling distribution after an update.

The optimiser step already refuses a NaN/Inf loss or gradient (`TrainLoop.step`), but an update
with finite gradients can still leave weights that overflow (`ppo.policy_lr=1e30`) or a policy
whose action distribution is NaN; saved, they would break the next epoch's sampler, `--resume`
and every evaluation. `check_update` runs before anything of the epoch is written, so the last
good `checkpoint/` and `train_state.pt` stay. It reads only (no RNG, no gradients, eval mode),
so a healthy run's results are unchanged.
"""

from __future__ import annotations

import torch

from recoverfly.rl.loop import TrainingDiverged

WEIGHT_LIMIT = 1e6  # |w| beyond this is an exploded update (trained weights are O(1))
PROBE = 4  # observations of the epoch the distribution is checked on


def check_weights(module: torch.nn.Module, when: str) -> None:
    """Every floating-point parameter finite and below WEIGHT_LIMIT in magnitude."""
    with torch.no_grad():
        for name, p in module.named_parameters():
            if not p.is_floating_point():
                continue
            if not bool(torch.isfinite(p).all()):
                raise TrainingDiverged(f"weights became non-finite ({name}) {when}; stopped before saving, "
                                       "the last good checkpoint is kept (lower the learning rate)")
            peak = float(p.abs().max()) if p.numel() else 0.0
            if peak > WEIGHT_LIMIT:
                raise TrainingDiverged(f"weights exploded ({name}: |w| = {peak:.3g}) {when}; stopped before "
                                       "saving, the last good checkpoint is kept (lower the learning rate)")


def check_distribution(policy, buffer, temperature: float, when: str) -> None:
    """The policy's action distribution on a few of the epoch's observations (a RolloutBuffer) is finite."""
    from recoverfly.policy.decode import evaluate_actions
    from recoverfly.policy.inputs import build_inputs

    n = min(PROBE, len(buffer))
    if n == 0:
        return
    tokens, mask = buffer.tokens[:n].to(policy.device), buffer.mask[:n].to(policy.device)
    with torch.no_grad():
        out = evaluate_actions(policy, build_inputs(policy, [buffer.obs(i) for i in range(n)]), tokens, mask,
                               temperature=temperature)
    # each decision's distribution sums to 1 (logsumexp 0); NaN, +inf or an all -inf row do not
    total = torch.logsumexp(out.log_dists.float(), dim=-1)[mask]
    if not bool(torch.isfinite(total).all()) or not bool(torch.isfinite(out.values).all()):
        raise TrainingDiverged(f"the sampling distribution became non-finite {when}; stopped before saving, "
                               "the last good checkpoint is kept (lower the learning rate)")


def check_update(policy, buffer, temperature: float, when: str) -> None:
    check_weights(policy, when)
    check_distribution(policy, buffer, temperature, when)
