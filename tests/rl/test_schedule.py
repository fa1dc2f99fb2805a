"""LR schedule endpoints, the LambdaLR builder, optimiser groups and the NaN guard."""

from __future__ import annotations

import math

import pytest
import torch

from recoverfly.errors import UserError
from recoverfly.rl.optim import NonFiniteError, build_optimizer, clip_and_check
from recoverfly.rl.schedule import build_scheduler, lr_lambda


def test_lr_lambda_endpoints_paper_settings():
    total, warm, decay = 100, 10, 0.01
    assert lr_lambda(0, total, warm, decay) == pytest.approx(0.1)
    assert lr_lambda(4, total, warm, decay) == pytest.approx(0.5)
    assert lr_lambda(9, total, warm, decay) == pytest.approx(1.0)
    assert lr_lambda(10, total, warm, decay) == pytest.approx(1.0)
    mid = 10 + (total - 1 - 10) / 2  # half-way through the cosine: (1 + decay) / 2
    assert lr_lambda(int(mid), total, warm, decay) == pytest.approx(0.505, abs=0.02)
    assert lr_lambda(99, total, warm, decay) == pytest.approx(0.01)
    assert lr_lambda(500, total, warm, decay) == pytest.approx(0.01)
    seq = [lr_lambda(s, total, warm, decay) for s in range(10, 100)]
    assert all(a >= b for a, b in zip(seq, seq[1:]))  # monotone decay after warm-up


def test_lr_lambda_without_warmup_and_degenerate():
    assert lr_lambda(0, 5, 0, 0.1) == 1.0
    assert lr_lambda(4, 5, 0, 0.1) == pytest.approx(0.1)
    assert lr_lambda(0, 1, 0, 0.1) == 1.0  # a single step run stays at the peak
    assert lr_lambda(1, 2, 2, 0.1) == 1.0  # warm-up longer than the run
    with pytest.raises(ValueError):
        lr_lambda(0, 10, 2, 1.5)


def test_scheduler_drives_both_groups_from_their_own_peaks():
    pol, val = torch.nn.Linear(2, 2), torch.nn.Linear(2, 1)
    opt = build_optimizer({"policy": pol.parameters(), "value": val.parameters()}, 5e-5, 1e-4, 0.03)
    assert [g["name"] for g in opt.param_groups] == ["policy", "value"]
    assert [g["weight_decay"] for g in opt.param_groups] == [0.03, 0.03]
    sched = build_scheduler(opt, total_steps=20, warmup=4, decay=0.01)
    lrs = []
    for _ in range(20):
        lrs.append([g["lr"] for g in opt.param_groups])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx([5e-5 / 4, 1e-4 / 4])
    assert lrs[4] == pytest.approx([5e-5, 1e-4])
    assert lrs[19] == pytest.approx([5e-7, 1e-6])


def test_build_optimizer_rules():
    lin = torch.nn.Linear(2, 2)
    lin.bias.requires_grad_(False)
    opt = build_optimizer({"policy": lin.parameters(), "value": []}, 1e-3, 1e-3, 0.0)
    assert len(opt.param_groups) == 1 and len(opt.param_groups[0]["params"]) == 1
    with pytest.raises(ValueError):
        build_optimizer({"policy": [lin.weight], "value": [lin.weight]}, 1e-3, 1e-3, 0.0)
    with pytest.raises(ValueError):
        build_optimizer({"critic": [lin.weight]}, 1e-3, 1e-3, 0.0)
    with pytest.raises(ValueError):
        build_optimizer({"policy": []}, 1e-3, 1e-3, 0.0)


def test_clip_and_check_clips_and_returns_pre_clip_norm():
    p = torch.nn.Parameter(torch.zeros(2))
    q = torch.nn.Parameter(torch.zeros(1))
    p.grad, q.grad = torch.tensor([3.0, 0.0]), torch.tensor([4.0])
    assert clip_and_check([p, q], max_norm=1.0, loss=torch.tensor(0.3)) == pytest.approx(5.0)
    assert math.sqrt(float(p.grad.pow(2).sum() + q.grad.pow(2).sum())) == pytest.approx(1.0, rel=1e-5)
    p.grad = torch.tensor([0.3, 0.4])
    q.grad = None
    assert clip_and_check([p, q], max_norm=1.0) == pytest.approx(0.5)
    assert p.grad.tolist() == pytest.approx([0.3, 0.4])  # under the limit: untouched


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_clip_and_check_raises_on_non_finite(bad):
    p = torch.nn.Parameter(torch.zeros(2))
    p.grad = torch.tensor([1.0, bad])
    with pytest.raises(NonFiniteError, match="gradient norm"):
        clip_and_check([p], 1.0)
    assert math.isnan(p.grad[1]) or math.isinf(p.grad[1])  # raised before any scaling
    assert p.grad[0].item() == 1.0
    p.grad = torch.ones(2)
    with pytest.raises(NonFiniteError, match="loss"):
        clip_and_check([p], 1.0, loss=torch.tensor(bad))
    assert issubclass(NonFiniteError, UserError)
