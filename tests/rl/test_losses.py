"""PPO losses with numbers: ratio 1 before the first step, clipping kills the gradient, exact KL,
masks, shape guards, the direction of the update, token vs sequence level, gradient accumulation."""

from __future__ import annotations

import math

import pytest
import torch

from recoverfly.rl.losses import (
    clipped_value_loss,
    exact_kl,
    explained_variance,
    masked_step_mean,
    ppo_policy_loss,
    sequence_ppo_loss,
    token_ppo_loss,
    value_clip_fraction,
)

NEG = torch.finfo(torch.float32).min


def _batch(seed=0, B=6, K=4):
    g = torch.Generator().manual_seed(seed)
    old = -torch.rand(B, K, generator=g) * 3
    new = old + 0.3 * torch.randn(B, K, generator=g)
    adv = torch.randn(B, generator=g)
    mask = torch.rand(B, K, generator=g) < 0.7
    mask[:, 0] = True
    return new, old, adv, mask


@pytest.mark.parametrize("level", ["token", "sequence"])
def test_ratio_is_one_when_new_equals_old(level):
    _, old, adv, mask = _batch()
    new = old.clone().requires_grad_(True)
    loss, stats = ppo_policy_loss(level, new, old, adv, mask, 0.2)
    assert stats["ratio_min"] == 1.0 and stats["ratio_max"] == 1.0
    assert stats["clip_frac"] == 0.0 and stats["approx_kl"] == 0.0
    # At ratio 1 both losses are -mean(A) over steps with a valid token.
    assert loss.item() == pytest.approx(-adv.mean().item(), abs=1e-6)


def test_gradient_is_zero_outside_clip_band_and_exact_inside():
    old = torch.zeros(4, 1)
    adv = torch.tensor([1.0, -1.0, 2.0, -0.5])
    ratio = torch.tensor([1.5, 0.5, 1.1, 0.9])
    new = ratio.log().unsqueeze(1).clone().requires_grad_(True)
    mask = torch.ones(4, 1, dtype=torch.bool)
    loss, stats = token_ppo_loss(new, old, adv, mask, 0.2)
    loss.backward()
    B, M = 4, 1
    assert new.grad[0, 0].item() == 0.0  # ratio 1.5, A > 0: clipped
    assert new.grad[1, 0].item() == 0.0  # ratio 0.5, A < 0: clipped
    assert new.grad[2, 0].item() == pytest.approx(-2.0 * 1.1 / (M * B), rel=1e-6)
    assert new.grad[3, 0].item() == pytest.approx(0.5 * 0.9 / (M * B), rel=1e-6)
    assert stats["clip_frac"] == 0.5
    assert stats["ratio_min"] == pytest.approx(0.5) and stats["ratio_max"] == pytest.approx(1.5)


def test_inside_band_gradient_uses_per_step_token_count():
    # Step 0 has 3 valid tokens, step 1 has 1: grad = -A * rho / (M_t * B).
    old = torch.zeros(2, 3)
    new = torch.full((2, 3), math.log(1.05)).requires_grad_(True)
    mask = torch.tensor([[True, True, True], [True, False, False]])
    adv = torch.tensor([0.6, -1.2])
    loss, _ = token_ppo_loss(new, old, adv, mask, 0.2)
    loss.backward()
    assert new.grad[0].tolist() == pytest.approx([-0.6 * 1.05 / 6] * 3, rel=1e-6)
    assert new.grad[1, 0].item() == pytest.approx(1.2 * 1.05 / 2, rel=1e-6)
    assert new.grad[1, 1:].tolist() == [0.0, 0.0]


def test_reference_surrogate_matches_hand_computation():
    # Ratios 1.3 (A=2 -> clipped to 1.2*2), 0.7 (A=2 -> 0.7*2), 1.1 (A=-1 -> -1.1), one pad.
    old = torch.zeros(2, 2)
    new = torch.tensor([[math.log(1.3), math.log(0.7)], [math.log(1.1), 123.0]])
    mask = torch.tensor([[True, True], [True, False]])
    adv = torch.tensor([2.0, -1.0])
    loss, stats = token_ppo_loss(new, old, adv, mask, 0.2)
    step0 = (min(1.3 * 2, 1.2 * 2) + min(0.7 * 2, 0.8 * 2)) / 2
    step1 = min(1.1 * -1, 1.1 * -1) / 1
    assert loss.item() == pytest.approx(-(step0 + step1) / 2, rel=1e-6)
    assert stats["clip_frac"] == pytest.approx(2 / 3)
    k3 = [(r - 1) - math.log(r) for r in (1.3, 0.7, 1.1)]
    assert stats["approx_kl"] == pytest.approx(sum(k3) / 3, rel=1e-5)


def test_sequence_vs_token_ratio_two_token_example():
    # Token ratios 1.1 and 1.15 -> joint ratio 1.265 (outside the band at eps 0.2).
    old = torch.zeros(1, 2)
    new = torch.tensor([[math.log(1.1), math.log(1.15)]], requires_grad=True)
    mask = torch.ones(1, 2, dtype=torch.bool)
    adv = torch.tensor([1.0])
    tok, tstats = token_ppo_loss(new, old, adv, mask, 0.2)
    seq, sstats = sequence_ppo_loss(new, old, adv, mask, 0.2)
    assert tok.item() == pytest.approx(-(1.1 + 1.15) / 2, rel=1e-6)
    assert seq.item() == pytest.approx(-1.2, rel=1e-6)  # one clip decision for the step
    assert sstats["ratio_max"] == pytest.approx(1.265, rel=1e-6)
    assert tstats["clip_frac"] == 0.0 and sstats["clip_frac"] == 1.0
    (g_tok,) = torch.autograd.grad(tok, new)
    (g_seq,) = torch.autograd.grad(seq, new)
    assert g_tok.tolist()[0] == pytest.approx([-1.1 / 2, -1.15 / 2], rel=1e-6)
    assert g_seq.tolist()[0] == [0.0, 0.0]  # the whole action loses its gradient


@pytest.mark.parametrize("level", ["token", "sequence"])
def test_padding_invariance_with_garbage(level):
    new, old, adv, mask = _batch(seed=3)
    base, bstats = ppo_policy_loss(level, new, old, adv, mask, 0.2)
    pad = 3
    garbage_new = torch.cat([new, torch.tensor([[float("nan"), float("inf"), 1e30]]).expand(6, pad)], 1)
    garbage_old = torch.cat([old, torch.tensor([[-float("inf"), 5.0, float("nan")]]).expand(6, pad)], 1)
    # Also garbage at the already-masked positions of the original layout.
    garbage_new = torch.where(torch.cat([mask, torch.zeros(6, pad, dtype=torch.bool)], 1), garbage_new, float("nan"))
    garbage_new.requires_grad_(True)
    mask2 = torch.cat([mask, torch.zeros(6, pad, dtype=torch.bool)], 1)
    padded, pstats = ppo_policy_loss(level, garbage_new, garbage_old, adv, mask2, 0.2)
    assert padded.item() == pytest.approx(base.item(), abs=1e-7)
    assert pstats == pytest.approx(bstats)
    padded.backward()
    assert torch.isfinite(garbage_new.grad).all()
    assert (garbage_new.grad[~mask2] == 0).all()


def test_step_without_valid_tokens_counts_as_zero():
    new = torch.zeros(2, 2)
    mask = torch.tensor([[True, True], [False, False]])
    adv = torch.tensor([1.0, 5.0])
    for level in ("token", "sequence"):
        loss, _ = ppo_policy_loss(level, new, new, adv, mask, 0.2)
        assert loss.item() == pytest.approx(-0.5)


def test_shape_guards():
    logp = torch.zeros(4, 1)
    mask = torch.ones(4, 1, dtype=torch.bool)
    with pytest.raises(ValueError):  # [B, 1] advantage: the outer-product trap
        token_ppo_loss(logp, logp, torch.zeros(4, 1), mask, 0.2)
    with pytest.raises(ValueError):  # [B] log-probs instead of [B, K]
        token_ppo_loss(torch.zeros(4), torch.zeros(4), torch.zeros(4), torch.ones(4, dtype=torch.bool), 0.2)
    with pytest.raises(ValueError):
        sequence_ppo_loss(logp, torch.zeros(4, 2), torch.zeros(4), mask, 0.2)
    with pytest.raises(TypeError):
        token_ppo_loss(logp, logp, torch.zeros(4), mask.float(), 0.2)
    with pytest.raises(ValueError):
        ppo_policy_loss("joint", logp, logp, torch.zeros(4), mask, 0.2)
    with pytest.raises(ValueError):
        clipped_value_loss(torch.zeros(4), torch.zeros(4, 1), torch.zeros(4), 0.2)


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("level", ["token", "sequence"])
def test_direction(sign, level):
    logits = torch.zeros(1, 2, 5, requires_grad=True)
    taken = torch.tensor([[1, 3]])
    mask = torch.ones(1, 2, dtype=torch.bool)

    def logp():
        return torch.log_softmax(logits, -1).gather(-1, taken.unsqueeze(-1)).squeeze(-1)

    before = logp().detach()
    loss, _ = ppo_policy_loss(level, logp(), before, torch.tensor([sign]), mask, 0.2)
    loss.backward()
    with torch.no_grad():
        logits -= 0.1 * logits.grad
    change = (logp() - before).sum().item()
    assert change * sign > 0


def test_clipped_value_loss_numbers():
    v = torch.tensor([1.0, 0.0, 2.0], requires_grad=True)
    old = torch.tensor([0.5, 0.5, 1.0])
    R = torch.tensor([2.0, 1.0, 1.0])
    loss = clipped_value_loss(v, old, R, 0.2)
    # per step: max((v-R)^2, (old+clip(v-old)-R)^2)
    terms = [max(1.0, (0.7 - 2) ** 2), max(1.0, (0.3 - 1) ** 2), max(1.0, (1.2 - 1) ** 2)]
    assert loss.item() == pytest.approx(0.5 * sum(terms) / 3, rel=1e-6)
    loss.backward()
    # step 0: clipped term dominates -> zero gradient; others: (v - R) / 3
    assert v.grad.tolist() == pytest.approx([0.0, -1.0 / 3, 1.0 / 3], rel=1e-6)
    assert value_clip_fraction(v, old, 0.2) == pytest.approx(1.0)
    assert value_clip_fraction(old + 0.1, old, 0.2) == 0.0


def _masked_log_dist(logits, valid):
    return torch.log_softmax(logits.masked_fill(~valid, NEG), -1)


def test_exact_kl_zero_nonneg_and_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    B, K, A = 5, 4, 7
    valid = torch.rand(B, K, A, generator=g) < 0.6
    valid[..., 0] = True
    mask = torch.rand(B, K, generator=g) < 0.7
    mask[:, 0] = True
    lp = _masked_log_dist(torch.randn(B, K, A, generator=g), valid)
    lr = _masked_log_dist(torch.randn(B, K, A, generator=g), valid)
    assert exact_kl(lp, lp.clone(), mask).item() == 0.0
    kl = exact_kl(lp, lr, mask)
    assert kl.item() > 0
    p = torch.distributions.Categorical(logits=torch.randn(B, K, A, generator=g).masked_fill(~valid, NEG))
    q = torch.distributions.Categorical(logits=torch.randn(B, K, A, generator=g).masked_fill(~valid, NEG))
    ref = torch.distributions.kl_divergence(p, q)  # [B, K]
    ours = exact_kl(p.logits, q.logits, mask)
    assert ours.item() == pytest.approx(masked_step_mean(ref, mask).item(), rel=1e-5)
    # -inf masking (instead of finfo.min) gives the same number and no NaN, also in grads.
    lp_inf = lp.masked_fill(~valid, -float("inf")).requires_grad_(True)
    lr_inf = lr.masked_fill(~valid, -float("inf"))
    val = exact_kl(lp_inf, lr_inf, mask)
    assert val.item() == pytest.approx(kl.item(), rel=1e-6)
    val.backward()
    assert torch.isfinite(lp_inf.grad).all()
    assert (lp_inf.grad[~valid] == 0).all()


def test_exact_kl_ignores_masked_positions():
    lp = _masked_log_dist(torch.randn(2, 3, 4), torch.ones(2, 3, 4, dtype=torch.bool))
    lr = _masked_log_dist(torch.randn(2, 3, 4), torch.ones(2, 3, 4, dtype=torch.bool))
    mask = torch.tensor([[True, False, False], [True, True, False]])
    lr_garbage = lr.clone()
    lr_garbage[~mask] = float("nan")
    assert exact_kl(lp, lr_garbage, mask).item() == pytest.approx(exact_kl(lp, lr, mask).item())


def test_explained_variance():
    R = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert explained_variance(R, R) == 1.0
    assert explained_variance(torch.full((4,), 2.5), R) == pytest.approx(0.0)
    assert explained_variance(R * 0.5, R) == pytest.approx(0.75)  # residual 0.5 R
    assert math.isnan(explained_variance(R, torch.ones(4)))


@pytest.mark.parametrize("level", ["token", "sequence"])
def test_microbatch_accumulation_equals_full_batch(level):
    # 1 x 8 == 8 x 1 gradient accumulation (each microbatch loss / 8).
    new, old, adv, mask = _batch(seed=7, B=8, K=4)
    full_in = new.clone().requires_grad_(True)
    ppo_policy_loss(level, full_in, old, adv, mask, 0.2)[0].backward()
    acc_in = new.clone().requires_grad_(True)
    for i in range(8):
        loss, _ = ppo_policy_loss(level, acc_in[i : i + 1], old[i : i + 1], adv[i : i + 1], mask[i : i + 1], 0.2)
        (loss / 8).backward()
    torch.testing.assert_close(acc_in.grad, full_in.grad, rtol=1e-6, atol=1e-7)
