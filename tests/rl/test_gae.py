"""GAE: literal example, closed form, loop reference, split invariance, strict shapes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from recoverfly.rl.gae import compute_gae


def test_hand_computed_example_with_terminal_and_truncation():
    # gamma 0.9, lam 0.8 (gamma*lam = 0.72). Step 2 terminates (its next value 9.0 must be
    # ignored); step 3 is a one-step episode cut by a time limit whose final observation has
    # V = 0.7 (bootstrapped, not V[4] of the next episode); the rollout ends after step 5.
    r = torch.tensor([1.0, 0.0, 2.0, -1.0, 0.5, 1.0], dtype=torch.float64)
    v = torch.tensor([0.5, 1.0, 1.5, 0.2, 0.4, 0.6], dtype=torch.float64)
    nv = torch.tensor([1.0, 1.5, 9.0, 0.7, 0.6, 0.8], dtype=torch.float64)
    term = torch.tensor([False, False, True, False, False, False])
    trunc = torch.tensor([False, False, False, True, False, False])
    adv, ret = compute_gae(r, v, nv, term, trunc, gamma=0.9, lam=0.8)
    # deltas: 1.4, 0.35, 0.5, -0.57, 0.64, 1.12
    expected_adv = [1.9112, 0.71, 0.5, -0.57, 1.4464, 1.12]
    expected_ret = [2.4112, 1.71, 2.0, -0.37, 1.8464, 1.72]
    assert adv.tolist() == pytest.approx(expected_adv, abs=1e-12)
    assert ret.tolist() == pytest.approx(expected_ret, abs=1e-12)


def test_constant_value_terminal_reward_closed_form():
    # Reward only at the terminal step T-1; V == c everywhere. Then
    # delta_t = (gamma - 1) c for t < T-1, delta_{T-1} = R - c and
    # A_t = sum_l (gamma lam)^l delta_{t+l}.
    T, gamma, lam, c, R = 7, 0.95, 0.9, 0.3, 2.0
    r = torch.zeros(T, dtype=torch.float64)
    r[-1] = R
    v = torch.full((T,), c, dtype=torch.float64)
    term = torch.zeros(T, dtype=torch.bool)
    term[-1] = True
    adv, ret = compute_gae(r, v, v.clone(), term, torch.zeros(T, dtype=torch.bool), gamma, lam)
    gl = gamma * lam
    for t in range(T):
        n = T - 1 - t  # number of non-terminal deltas before the terminal one
        expected = (gamma - 1) * c * (1 - gl**n) / (1 - gl) + gl**n * (R - c)
        assert adv[t].item() == pytest.approx(expected, abs=1e-12)
    # lam = 1: the return is the discounted Monte-Carlo return.
    _, ret1 = compute_gae(r, v, v.clone(), term, torch.zeros(T, dtype=torch.bool), gamma, 1.0)
    assert ret1.tolist() == pytest.approx([gamma ** (T - 1 - t) * R for t in range(T)], abs=1e-12)


def _loop_reference(r, v, nv, term, trunc, gamma, lam):
    T, N = r.shape
    adv = np.zeros((T, N))
    for n in range(N):
        nxt = 0.0
        for t in reversed(range(T)):
            boot = 0.0 if term[t, n] else nv[t, n]
            delta = r[t, n] + gamma * boot - v[t, n]
            cont = 0.0 if (term[t, n] or trunc[t, n]) else 1.0
            nxt = delta + gamma * lam * cont * nxt
            adv[t, n] = nxt
    return adv


def test_vectorised_equals_loop_reference():
    rng = np.random.default_rng(0)
    T, N = 23, 5
    r, v, nv = (rng.normal(size=(T, N)) for _ in range(3))
    term = rng.random((T, N)) < 0.1
    trunc = rng.random((T, N)) < 0.1
    adv, ret = compute_gae(*(torch.from_numpy(x) for x in (r, v, nv, term, trunc)), 0.99, 0.95)
    ref = _loop_reference(r, v, nv, term, trunc, 0.99, 0.95)
    np.testing.assert_allclose(adv.numpy(), ref, atol=1e-12)
    np.testing.assert_allclose(ret.numpy(), ref + v, atol=1e-12)


def test_split_trajectory_invariance():
    # Splitting a rollout at an episode boundary gives the same advantages as one pass.
    rng = np.random.default_rng(1)
    T, N, cut = 16, 3, 9
    r, v, nv = (torch.from_numpy(rng.normal(size=(T, N))) for _ in range(3))
    term = torch.zeros(T, N, dtype=torch.bool)
    trunc = torch.zeros(T, N, dtype=torch.bool)
    term[cut - 1, 0] = True
    trunc[cut - 1, 1:] = True
    full, _ = compute_gae(r, v, nv, term, trunc, 0.97, 0.9)
    a, _ = compute_gae(r[:cut], v[:cut], nv[:cut], term[:cut], trunc[:cut], 0.97, 0.9)
    b, _ = compute_gae(r[cut:], v[cut:], nv[cut:], term[cut:], trunc[cut:], 0.97, 0.9)
    torch.testing.assert_close(torch.cat([a, b]), full, rtol=0, atol=1e-12)
    # Independent env slots: a slot's result does not depend on the others.
    one, _ = compute_gae(r[:, 2], v[:, 2], nv[:, 2], term[:, 2], trunc[:, 2], 0.97, 0.9)
    torch.testing.assert_close(one, full[:, 2], rtol=0, atol=1e-12)


def test_truncation_bootstraps_but_termination_does_not():
    r = torch.zeros(1, 1)
    v = torch.zeros(1, 1)
    nv = torch.full((1, 1), 5.0)
    f, t = torch.zeros(1, 1, dtype=torch.bool), torch.ones(1, 1, dtype=torch.bool)
    adv_trunc, _ = compute_gae(r, v, nv, f, t, 0.9, 0.95)
    adv_term, _ = compute_gae(r, v, nv, t, f, 0.9, 0.95)
    assert adv_trunc.item() == pytest.approx(4.5)
    assert adv_term.item() == 0.0


def test_float_flags_accepted_and_no_grad():
    v = torch.ones(3, requires_grad=True)
    adv, ret = compute_gae(torch.ones(3), v, v, torch.tensor([0.0, 0.0, 1.0]), torch.zeros(3), 1.0, 1.0)
    assert not adv.requires_grad and not ret.requires_grad
    assert adv.tolist() == pytest.approx([2.0, 1.0, 0.0])  # deltas 1, 1, 0


@pytest.mark.parametrize(
    "field,bad",
    [
        ("values", torch.zeros(4, 1)),
        ("next_values", torch.zeros(5)),
        ("terminated", torch.zeros(4, 2, dtype=torch.bool)),
        ("truncated", torch.tensor([0.0, 0.5, 0.0, 0.0])),
        ("rewards", torch.zeros(4, dtype=torch.long)),
    ],
)
def test_strict_shapes_and_types(field, bad):
    args = {
        "rewards": torch.zeros(4),
        "values": torch.zeros(4),
        "next_values": torch.zeros(4),
        "terminated": torch.zeros(4, dtype=torch.bool),
        "truncated": torch.zeros(4, dtype=torch.bool),
    }
    args[field] = bad
    with pytest.raises((ValueError, TypeError)):
        compute_gae(**args, gamma=0.9, lam=0.9)
