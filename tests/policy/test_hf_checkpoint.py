"""A policy directory is read by transformers and peft as they are: the LM by AutoModelForCausalLM,
the tokenizer by AutoTokenizer, the RL adapter (unmerged) by PeftModel; the card says what it is."""

from __future__ import annotations

import json

import pytest
import torch
from peft import PeftModel
from policy_fixtures import make_obs
from transformers import AutoModelForCausalLM, AutoTokenizer

import recoverfly
from recoverfly.errors import CheckpointError
from recoverfly.policy.card import add_evaluation
from recoverfly.policy.checkpoint import load_policy, save_policy
from recoverfly.policy.decode import act, position_ids_from_mask, prefix_embeddings
from recoverfly.policy.inputs import build_inputs
from recoverfly.policy.model import enable_lora


def lm_logits(lm, policy, inputs):
    """Full-vocabulary logits of `lm` over the policy's [visual][prompt] prefix."""
    embeds, mask = prefix_embeddings(policy, inputs)
    with torch.no_grad():
        return lm(inputs_embeds=embeds, attention_mask=mask, position_ids=position_ids_from_mask(mask)).logits


def save_format1(policy, directory):
    """The format-1 layout written by recoverfly before this one (every tensor in one file)."""
    from safetensors.torch import save_file

    directory.mkdir(parents=True)
    save_file({k: v.detach().clone() for k, v in policy.state_dict().items()}, str(directory / "model.safetensors"))
    (directory / "backbone_config.json").write_text(json.dumps(policy.backbone.config.to_dict()))
    policy.tokenizer.save_pretrained(str(directory / "tokenizer"))
    (directory / "grammar.json").write_text(json.dumps(policy.grammar.to_dict()))
    (directory / "policy.json").write_text(json.dumps({
        "format": "recoverfly-policy/1", "policy": policy.cfg.model_dump(mode="json"),
        "lora": policy.lora_cfg.model_dump(mode="json") if policy.has_adapter else None}))
    (directory / "extra.json").write_text("{}")
    files = ["model.safetensors", "backbone_config.json", "grammar.json", "policy.json", "extra.json", "tokenizer"]
    (directory / "manifest.json").write_text(json.dumps({"format": "recoverfly-policy/1", "files": files}))
    return directory


def same_policy(a, b, inputs) -> bool:
    """Bit-identical weights and actions, and the same draw from the global RNG after loading."""
    return (a.state_dict().keys() == b.state_dict().keys()
            and all(torch.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())
            and torch.equal(act(a, inputs, greedy=True).logprobs, act(b, inputs, greedy=True).logprobs))


def trained_adapter(policy, cfg):
    """A LoRA adapter with non-zero B (as after RL), so merged != base. peft draws A from the
    global generator: seeded, so the test does not depend on what ran before it."""
    torch.manual_seed(1)
    enable_lora(policy, cfg.policy.lora)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for n, p in policy.named_parameters():
            if "lora_B" in n:
                p.copy_(torch.randn(p.shape, generator=g) * 0.1)
    return policy


def test_lm_and_tokenizer_load_with_auto_classes(policy, cfg, tmp_path):
    path = save_policy(policy, tmp_path / "init", config=cfg)
    assert json.loads((path / "config.json").read_text())["model_type"] == "llama"
    lm = AutoModelForCausalLM.from_pretrained(path).eval()
    tok = AutoTokenizer.from_pretrained(path)
    assert tok.convert_tokens_to_ids(policy.tokenizer.convert_ids_to_tokens(policy.grammar.token_ids)) == list(policy.grammar.token_ids)
    inputs = build_inputs(policy, make_obs(3, seed=4))
    policy.eval()
    torch.testing.assert_close(lm_logits(lm, policy, inputs), lm_logits(policy.backbone, policy, inputs), atol=1e-5, rtol=1e-5)


def test_rl_adapter_is_a_peft_adapter_over_the_start_policy(policy, cfg, tmp_path):
    start = save_policy(policy, tmp_path / "init", config=cfg)
    trained_adapter(policy, cfg)
    inputs = build_inputs(policy, make_obs(4, seed=5))
    policy.eval()
    unmerged = act(policy, inputs, greedy=True)
    stage = save_policy(policy, tmp_path / "stage1" / "policy", config=cfg, merge_over=start)
    assert not policy.has_adapter  # merged in memory, as merge_lora: stage 2 starts from this policy
    adapter_cfg = json.loads((stage / "adapter" / "adapter_config.json").read_text())
    assert adapter_cfg["base_model_name_or_path"] == str(start.resolve()) and adapter_cfg["r"] == cfg.policy.lora.r
    targets = adapter_cfg["target_modules"]  # peft's set, written in one order whatever the process's hash seed
    assert targets == sorted(targets) and set(targets) == set(cfg.policy.lora.target_modules)
    assert (stage / "adapter" / "adapter_model.safetensors").is_file()

    old = save_format1(policy, tmp_path / "format1")  # the merged policy as recoverfly saved it before
    torch.manual_seed(0)
    loaded = load_policy(stage, cfg).eval()
    after_new = torch.rand(3)
    torch.manual_seed(0)
    legacy = load_policy(old, cfg).eval()
    assert torch.equal(after_new, torch.rand(3))  # loading draws the same randomness (a LoRA enabled next starts alike)
    assert not loaded.has_adapter
    # RL (stage 2 and its reference) and evaluation compute exactly what they computed before
    assert same_policy(loaded, legacy, inputs)
    # peft over the start checkpoint's LM: the policy's logits to 1e-5, and the same actions
    peft = PeftModel.from_pretrained(AutoModelForCausalLM.from_pretrained(adapter_cfg["base_model_name_or_path"]),
                                     stage / "adapter").eval()
    ours = lm_logits(loaded.backbone, loaded, inputs)
    # peft adds x A B s to x W, the merged policy computes x (W + B A s): the roundings differ
    # by ~1e-5 on these spread weights (1.03e-5 seen); the adapter itself moves them by > 1e-2
    torch.testing.assert_close(lm_logits(peft, loaded, inputs), ours, atol=5e-5, rtol=1e-5)
    base = lm_logits(AutoModelForCausalLM.from_pretrained(start).eval(), loaded, inputs)
    assert (base - ours).abs().max() > 1e-2  # the adapter matters: the comparison can fail
    assert torch.equal(unmerged.tokens, act(loaded, inputs, greedy=True).tokens)


def test_live_adapter_checkpoint_is_base_plus_adapter(policy, cfg, tmp_path):
    trained_adapter(policy, cfg)
    inputs = build_inputs(policy, make_obs(4, seed=6))
    policy.eval()
    path = save_policy(policy, tmp_path / "checkpoint", config=cfg)
    assert policy.has_adapter  # still live: training goes on
    back = load_policy(path, cfg).eval()
    assert back.has_adapter and same_policy(back, load_policy(save_format1(policy, tmp_path / "format1"), cfg).eval(), inputs)
    peft = PeftModel.from_pretrained(AutoModelForCausalLM.from_pretrained(path), path / "adapter").eval()
    torch.testing.assert_close(lm_logits(peft, back, inputs), lm_logits(back.backbone, back, inputs), atol=1e-5, rtol=1e-5)


def test_public_load_policy_reads_the_saved_config_and_stage_dirs(policy, cfg, tmp_path):
    stage_dir = tmp_path / "init"
    save_policy(policy, stage_dir / "policy", config=cfg)
    inputs = build_inputs(policy, make_obs(2))
    for where in (stage_dir, stage_dir / "policy"):
        back = recoverfly.load_policy(where)
        assert torch.equal(act(back, inputs, greedy=True).tokens, act(policy, inputs, greedy=True).tokens)
    save_policy(policy, tmp_path / "bare")  # no config given: none saved
    with pytest.raises(CheckpointError, match="no config.yaml"):
        recoverfly.load_policy(tmp_path / "bare")
    with pytest.raises(CheckpointError, match="does not exist"):
        recoverfly.load_policy(tmp_path / "nowhere")


def test_model_card_says_what_it_is_and_shows_its_evaluation(policy, cfg, tmp_path):
    path = save_policy(policy, tmp_path / "init", extra={"stage": 0}, config=cfg)
    card = (path / "README.md").read_text()
    assert "initial policy (behaviour cloning" in card and "Not evaluated yet" in card
    assert "AutoModelForCausalLM.from_pretrained" in card and f"LoRA r {cfg.policy.lora.r}" in card
    metrics = {"seen": {"full": {"NE": 12.5, "NE_std": 1.0, "SR": 37.5, "SR_std": 2.5, "OSR": 50.0, "SPL": 30.25, "n": 8}}}
    add_evaluation(path, metrics)
    card = (path / "README.md").read_text()
    assert "| seen | 12.5 ± 1.0 | 37.5 ± 2.5 | 50.0 | 30.2 | 8 |" in card and "Not evaluated yet" not in card
    assert load_policy(path, cfg) is not None  # the card and metrics.json leave the checkpoint loadable
