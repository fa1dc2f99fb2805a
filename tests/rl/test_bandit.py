"""Learning probes: PPO with our losses solves a 2-position grammar bandit; value probes.

The toy token policy mirrors the VLA action head: position 0 picks one of 3 control tokens
or LAND (which ends the action, masking position 1); position 1 picks one of 3 tokens given
the context and the first token. Distributions are restricted to each position's valid ids
by finfo.min masking, exactly like the real decoder.
"""

from __future__ import annotations

import math

import pytest
import torch

from recoverfly.policy.decode import masked_entropy
from recoverfly.rl.gae import compute_gae
from recoverfly.rl.losses import (
    clipped_value_loss,
    exact_kl,
    masked_step_mean,
    token_ppo_loss,
)
from recoverfly.rl.optim import build_optimizer, clip_and_check

VOCAB, LAND = 8, 3
POS0 = torch.zeros(VOCAB, dtype=torch.bool)
POS0[:4] = True  # ids 0..2 control, 3 LAND
POS1 = torch.zeros(VOCAB, dtype=torch.bool)
POS1[4:7] = True  # ids 4..6; id 7 is never valid
# Context -> the one rewarded action (None: LAND ends it after one token).
CORRECT = [(0, 4), (1, 6), (2, 5), (LAND, None), (0, 6), (2, 4), (1, 5), (LAND, None),
           (0, 5), (1, 4), (2, 6), (0, 4), (1, 6), (2, 5), (0, 6), (1, 5), (2, 4), (LAND, None),
           (0, 5), (1, 4)]
N_CTX = len(CORRECT)
NEG = torch.finfo(torch.float32).min


class ToyPolicy(torch.nn.Module):
    """Tabular logits: position 0 from the context, position 1 from (context, first token).

    Starts at zero logits, i.e. uniform over each position's valid tokens."""

    def __init__(self) -> None:
        super().__init__()
        self.pos0 = torch.nn.Embedding(N_CTX, VOCAB)
        self.pos1 = torch.nn.Embedding(N_CTX * VOCAB, VOCAB)
        self.value = torch.nn.Embedding(N_CTX, 1)
        for emb in (self.pos0, self.pos1, self.value):
            torch.nn.init.zeros_(emb.weight)

    def _logits(self, ctx: torch.Tensor, z0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        l0 = self.pos0(ctx).masked_fill(~POS0, NEG)
        l1 = self.pos1(ctx * VOCAB + z0).masked_fill(~POS1, NEG)
        return l0, l1

    def log_dist(self, ctx: torch.Tensor, z0: torch.Tensor) -> torch.Tensor:
        """[B, 2, VOCAB] restricted log-distributions (teacher-forced on z0)."""
        l0, l1 = self._logits(ctx, z0)
        return torch.log_softmax(torch.stack([l0, l1], 1), -1)

    def values(self, ctx: torch.Tensor) -> torch.Tensor:
        return self.value(ctx).squeeze(-1)

    @torch.no_grad()
    def act(self, ctx: torch.Tensor, greedy: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        l0, _ = self._logits(ctx, torch.zeros_like(ctx))
        z0 = l0.argmax(-1) if greedy else torch.distributions.Categorical(logits=l0).sample()
        _, l1 = self._logits(ctx, z0)
        z1 = l1.argmax(-1) if greedy else torch.distributions.Categorical(logits=l1).sample()
        tokens = torch.stack([z0, z1], 1)
        mask = torch.stack([torch.ones_like(z0, dtype=torch.bool), z0 != LAND], 1)
        return tokens, mask


def taken_logp(policy: ToyPolicy, ctx, tokens) -> tuple[torch.Tensor, torch.Tensor]:
    dist = policy.log_dist(ctx, tokens[:, 0])
    return dist.gather(-1, tokens.unsqueeze(-1)).squeeze(-1), dist


WANT0 = torch.tensor([a for a, _ in CORRECT])
WANT1 = torch.tensor([-1 if b is None else b for _, b in CORRECT])


def reward(ctx: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
    """1 for the context's rewarded action (LAND needs no second token), else 0."""
    ok0 = tokens[:, 0] == WANT0[ctx]
    ok1 = (WANT0[ctx] == LAND) | (tokens[:, 1] == WANT1[ctx])
    return (ok0 & ok1).float()


def greedy_rate(policy: ToyPolicy) -> float:
    ctx = torch.arange(N_CTX)
    tokens, _ = policy.act(ctx, greedy=True)
    return reward(ctx, tokens).mean().item()


def train(seed: int, updates: int, lr: float = 5e-2, beta: float = 0.01, ent_coef: float = 0.0, log=None) -> ToyPolicy:
    torch.manual_seed(seed)
    policy = ToyPolicy()
    ref = ToyPolicy()
    ref.load_state_dict(policy.state_dict())
    opt = build_optimizer(
        {"policy": [*policy.pos0.parameters(), *policy.pos1.parameters()],
         "value": list(policy.value.parameters())},
        policy_lr=lr, value_lr=3 * lr, weight_decay=0.0,
    )
    g = torch.Generator().manual_seed(seed)
    for _ in range(updates):
        ctx = torch.randint(0, N_CTX, (64,), generator=g)
        tokens, mask = policy.act(ctx)
        with torch.no_grad():
            old_logp, _ = taken_logp(policy, ctx, tokens)
            old_v = policy.values(ctx)
        r = reward(ctx, tokens)
        # Single-step episodes: T = 1, every step terminates.
        adv, ret = compute_gae(r[None], old_v[None], torch.zeros(1, 64), torch.ones(1, 64, dtype=torch.bool),
                               torch.zeros(1, 64, dtype=torch.bool), gamma=0.99, lam=0.95)
        adv, ret = adv[0], ret[0]
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        for _epoch in range(2):
            for idx in torch.randperm(64, generator=g).split(32):
                new_logp, dist = taken_logp(policy, ctx[idx], tokens[idx])
                pl, stats = token_ppo_loss(new_logp, old_logp[idx], adv[idx], mask[idx], 0.2)
                vl = clipped_value_loss(policy.values(ctx[idx]), old_v[idx], ret[idx], 0.2)
                with torch.no_grad():
                    ref_dist = ref.log_dist(ctx[idx], tokens[idx, 0])
                kl = exact_kl(dist, ref_dist, mask[idx])
                entropy = masked_step_mean(masked_entropy(dist, torch.ones_like(dist, dtype=torch.bool)), mask[idx])
                loss = pl + 0.5 * vl + beta * kl - ent_coef * entropy
                opt.zero_grad()
                loss.backward()
                clip_and_check(policy.parameters(), 1.0, loss)
                opt.step()
                if log is not None:
                    log.append({**stats, "kl": kl.item(), "entropy": entropy.item(), "loss": loss.item()})
    return policy


@pytest.fixture(autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_ppo_solves_grammar_bandit():
    log: list[dict] = []
    policy = train(seed=0, updates=150, log=log)
    assert greedy_rate(policy) >= 0.95
    ctx = torch.arange(N_CTX).repeat(10)
    tokens, _ = policy.act(ctx)
    assert reward(ctx, tokens).mean().item() > 0.8  # the sampling policy too
    # Health: the KL to the initial (uniform) policy grows from exactly 0; entropy falls.
    assert log[0]["kl"] == pytest.approx(0.0, abs=1e-6)
    assert log[-1]["kl"] > 0.1
    assert log[-1]["entropy"] < 0.5 * log[0]["entropy"]
    # Uniform start: each step's entropy is (log 4 + log 3) / 2 (two tokens) or log 4 (LAND).
    assert (math.log(4) + math.log(3)) / 2 - 1e-6 <= log[0]["entropy"] <= math.log(4) + 1e-6
    # The critic learned the success probability (about 1 everywhere).
    with torch.no_grad():
        v = policy.values(torch.arange(N_CTX))
    assert (v - 1.0).abs().max().item() < 0.2


def test_untrained_policy_is_not_optimal():
    torch.manual_seed(0)
    assert greedy_rate(ToyPolicy()) < 0.5


def test_zero_lr_update_keeps_ratio_exactly_one_and_is_deterministic():
    # lr = 0: every epoch sees ratio 1; and the same seed gives the same losses.
    log_a: list[dict] = []
    train(seed=1, updates=3, lr=0.0, log=log_a)
    assert all(s["ratio_min"] == 1.0 and s["ratio_max"] == 1.0 for s in log_a)
    assert all(s["approx_kl"] == 0.0 and s["clip_frac"] == 0.0 and s["kl"] == 0.0 for s in log_a)
    log_b: list[dict] = []
    train(seed=5, updates=3, log=log_b)
    log_c: list[dict] = []
    train(seed=5, updates=3, log=log_c)
    assert [s["loss"] for s in log_b] == [s["loss"] for s in log_c]


def _fit_value(rewards_fn, T, term_last, trunc_last, gamma, iters=60):
    v = torch.nn.Parameter(torch.zeros(()))
    opt = torch.optim.Adam([v], lr=0.3)
    for _ in range(iters):
        with torch.no_grad():
            vals = v.detach().expand(T, 1).clone()
        term = torch.zeros(T, 1, dtype=torch.bool)
        trunc = torch.zeros(T, 1, dtype=torch.bool)
        term[-1], trunc[-1] = term_last, trunc_last
        _, ret = compute_gae(rewards_fn(T), vals, vals.clone(), term, trunc, gamma, 0.95)
        for _ in range(5):
            loss = clipped_value_loss(v.expand(T, 1), vals, ret, clip=1e6)
            opt.zero_grad()
            loss.backward()
            opt.step()
    return v.item()


def test_value_probe_one_step_reward():
    assert _fit_value(lambda T: torch.full((T, 1), 0.7), 1, True, False, 0.99) == pytest.approx(0.7, abs=0.02)


def test_value_probe_infinite_horizon_bootstraps_through_time_limit():
    # Reward 1 forever, a time limit every 10 steps: V -> 1 / (1 - gamma) = 10 only if the
    # truncation bootstraps; treating the time limit as terminal fits the average of the
    # 1..10-step returns instead (about 4.3).
    ones = lambda T: torch.ones(T, 1)  # noqa: E731
    assert _fit_value(ones, 10, False, True, 0.9) == pytest.approx(10.0, abs=0.05)
    assert _fit_value(ones, 10, True, False, 0.9) < 5.0
