"""FLOP counting, the matmul peak and the learner benchmarks' compute figures, on costs known
from the shapes."""

from __future__ import annotations

import re

import torch
from typer.testing import CliRunner

from recoverfly.cli import app
from recoverfly.perf import count_flops, matmul_peak, peak_rss_mib


def test_linear_forward_backward_is_six_flops_per_weight_and_row():
    layer = torch.nn.Linear(48, 24)
    x = torch.randn(10, 48, requires_grad=True)
    flops, _ = count_flops(lambda: layer(x).sum().backward())
    assert flops == 6 * 10 * 48 * 24  # forward, grad of the input, grad of the weight


def test_cpu_attention_is_counted():
    b, h, s, d = 2, 3, 7, 8
    q = torch.randn(b, h, s, d)
    mask = torch.ones(b, 1, s, s, dtype=torch.bool)
    flops, _ = count_flops(lambda: torch.nn.functional.scaled_dot_product_attention(q, q, q, attn_mask=mask))
    assert flops == 2 * (2 * b * h * s * s * d)  # q @ k^T, then probabilities @ v


def test_matmul_peak_and_memory():
    peak = matmul_peak(((64, 32, 16),), seconds=0.01)
    assert peak["threads"] == torch.get_num_threads() and peak["peak"] == peak["flops_per_s"]["64x32x16"] > 0
    rss = peak_rss_mib()
    assert 10 < rss["self"] < 64 * 1024


def _figure(pattern: str, text: str) -> float:
    m = re.search(pattern, text, re.M)
    assert m, text
    return float(m.group(1))


def test_bench_pretrain_counts_at_least_the_decoder_matmuls(tiny_run):
    """Every token of a sample passes every decoder weight matrix forward and backward (2 + 4
    FLOPs per weight): a floor the counted FLOPs per sample must reach, from the shapes alone."""
    from recoverfly.config import load_config
    from recoverfly.rl.bc import build_initial_policy

    overrides, _ = tiny_run
    res = CliRunner().invoke(app, ["bench", "pretrain", "-c", "tiny", "--episodes", "2",
                                   *[a for o in overrides for a in ("--set", o)]])
    assert res.exit_code == 0, res.output
    out = res.stdout
    mflop = _figure(r"^FLOPs\s+([\d.]+) MFLOP per sample", out)
    share = _figure(r"(\d+)% of the fp32 matmul peak", out)
    rss = _figure(r"^peak RSS\s+(\d+) MiB main process", out)
    assert _figure(r"^render\s+([\d.]+) demonstration samples/s", out) > 0
    assert _figure(r"^BC step\s+([\d.]+) samples/s", out) > 0
    cfg = load_config("tiny", overrides)
    policy = build_initial_policy(cfg, [])
    decoder_weights = sum(m.weight.numel() for m in policy.decoder().modules() if isinstance(m, torch.nn.Linear))
    tokens = policy.num_visual_tokens + 2 + 3  # visual tokens, at least BOS and "Action:", 3 teacher-forced actions
    assert mflop * 1e6 >= 6 * decoder_weights * tokens
    assert 0 <= share <= 100 and 100 < rss < 4096


def test_bench_train_counts_at_least_the_decoder_forwards(tiny_run):
    """One pass over the rollout: the policy's forward and, at least once, the reference's pass
    every decoder weight over every token (2 FLOPs each): a floor from the shapes alone."""
    from recoverfly.config import load_config
    from recoverfly.rl.bc import build_initial_policy

    overrides, _ = tiny_run
    res = CliRunner().invoke(app, ["bench", "train", "-c", "tiny", *[a for o in overrides for a in ("--set", o)]])
    assert res.exit_code == 0, res.output
    out = res.stdout
    mflop = _figure(r"^FLOPs\s+([\d.]+) MFLOP per transition", out)
    share = _figure(r"(\d+)% of the fp32 matmul peak", out)
    assert _figure(r"^PPO update\s+([\d.]+) GFLOP/s achieved", out) > 0
    policy = build_initial_policy(load_config("tiny", overrides), [])
    decoder_weights = sum(m.weight.numel() for m in policy.decoder().modules() if isinstance(m, torch.nn.Linear))
    assert mflop * 1e6 >= 4 * decoder_weights * (policy.num_visual_tokens + 2 + 3)
    assert 0 <= share <= 100 and 100 < _figure(r"^peak RSS\s+(\d+) MiB", out) < 4096
