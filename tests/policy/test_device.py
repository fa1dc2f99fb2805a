"""Device, precision and memory decisions; the CUDA branches through the same pure functions."""

from __future__ import annotations

import pytest
import torch
from policy_fixtures import TEXTS, TINY

from recoverfly.config import load_config
from recoverfly.errors import ConfigError
from recoverfly.policy.decode import act, evaluate_actions
from recoverfly.policy.device import (autocast_dtype, check_device, format_memory_report, memory_report,
                                      process_group_backend, rank_device)
from recoverfly.policy.model import build_policy, enable_lora


def test_torchrun_ranks_take_their_local_rank_gpu_with_nccl():
    assert rank_device("cuda", 3) == "cuda:3" and rank_device("cuda:0", 1) == "cuda:1"
    assert rank_device("cpu", 3) == "cpu"
    assert process_group_backend("cuda:2") == "nccl" and process_group_backend("cpu") == "gloo"


def test_bf16_autocasts_on_cuda_only():
    assert autocast_dtype("cuda", "bfloat16") == torch.bfloat16 and autocast_dtype("cuda:1", "bfloat16") == torch.bfloat16
    assert autocast_dtype("cuda", "float32") is None and autocast_dtype("cpu", "bfloat16") is None


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without CUDA")
def test_a_device_that_is_not_here_is_one_line():
    with pytest.raises(ConfigError, match="run.device = 'cuda' is not allowed: no CUDA device is available here"):
        check_device("cuda")
    with pytest.raises(ConfigError, match="not a torch device"):
        check_device("gpu0")
    assert check_device("cpu") == "cpu"


def test_memory_report_counts_parameters_and_the_trainable_share(cfg):
    policy = build_policy(cfg, TEXTS, seed=0)
    enable_lora(policy, cfg.policy.lora)
    report = memory_report(policy, "cpu")
    lora = sum(p.numel() for n, p in policy.named_parameters() if "lora_" in n)
    value = sum(p.numel() for p in policy.value_head.parameters())
    assert report["parameters"] == sum(p.numel() for p in policy.parameters())
    assert report["trainable"] == lora + value and 0 < report["trainable_share"] < 1
    assert report["peak_memory_gib"] is None and "% trainable" in format_memory_report(report)


def test_a_bf16_backbone_keeps_log_probs_and_values_in_fp32(tiny_vlms, inputs):
    cfg = load_config("default", {**TINY, "policy.backbone.path": str(tiny_vlms["llava"]), "run.dtype": "bfloat16"})
    policy = build_policy(cfg, TEXTS, seed=0)
    assert policy.backbone.get_input_embeddings().weight.dtype == torch.bfloat16
    enable_lora(policy, cfg.policy.lora)
    assert all(p.dtype == torch.float32 for p in policy.adapter_parameters())  # peft keeps the adapter in fp32
    from recoverfly.policy.inputs import build_inputs
    from policy_fixtures import make_obs

    x = build_inputs(policy, make_obs(2))
    out = act(policy, x, greedy=True)
    ev = evaluate_actions(policy, x, out.tokens, out.mask)
    assert ev.log_dists.dtype == torch.float32 and ev.values.dtype == torch.float32
    ev.logprobs.sum().backward()
    assert all(p.grad is not None for p in policy.adapter_parameters())


@pytest.mark.parametrize("rows", ["all", "read"])
def test_gradient_checkpointing_gives_the_same_gradients(cfg, inputs, rows):
    grads, calls = [], []
    for on in (False, True):
        policy = build_policy(cfg.with_overrides({"policy.gradient_checkpointing": on, "policy.last_layer_rows": rows}),
                              TEXTS, seed=0)
        out = act(policy, inputs, greedy=True)
        norm = policy.backbone.model.layers[-1].input_layernorm  # the last layer: `read` runs it itself
        count = []
        norm.register_forward_hook(lambda module, *_: count.append(module.training))
        policy.train()
        ev = evaluate_actions(policy, inputs, out.tokens, out.mask)
        ev.logprobs.sum().backward()
        assert not any(count)  # every call in eval mode (dropout off), the recompute too
        grads.append({n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None})
        calls.append(len(count))
    assert calls == [1, 2]  # with checkpointing the layer is recomputed in backward
    assert grads[0].keys() == grads[1].keys()
    assert all(torch.allclose(grads[0][n], grads[1][n], atol=1e-6) for n in grads[0])
