import json

import pytest
import torch
from policy_fixtures import TEXTS, TINY, make_obs
from transformers import LlamaConfig, LlamaForCausalLM

from recoverfly.config import load_config
from recoverfly.errors import CheckpointError
from recoverfly.policy.checkpoint import load_policy, read_extra, save_policy
from recoverfly.policy.decode import act
from recoverfly.policy.inputs import build_inputs
from recoverfly.policy.model import build_policy, enable_lora


def test_round_trip_identical_actions(policy, cfg, tmp_path):
    inputs = build_inputs(policy, make_obs(6, seed=1))
    before = act(policy, inputs, greedy=True)
    path = save_policy(policy, tmp_path / "init", extra={"stage": "bc", "update": 3})
    names = {p.name for p in path.iterdir()}
    assert {"config.json", "model.safetensors", "generation_config.json", "tokenizer.json", "vision.safetensors",
            "value_head.safetensors", "grammar.json", "policy.json", "extra.json", "README.md", "manifest.json"} <= names
    assert "adapter" not in names  # no adapter: nothing to save
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp dirs left
    assert "load_policy('init')" in (path / "README.md").read_text()  # the card names the final directory
    back = load_policy(path, cfg)
    after = act(back, build_inputs(back, make_obs(6, seed=1)), greedy=True)
    assert torch.equal(before.tokens, after.tokens) and torch.equal(before.values, after.values)
    assert read_extra(path) == {"stage": "bc", "update": 3}
    save_policy(back, path, extra={"stage": "again"})  # overwrite in place
    assert read_extra(path) == {"stage": "again"}


def _live_adapter(policy, lora_cfg):
    """A fresh adapter moved away from zero, so the adapted policy differs from its base."""
    enable_lora(policy, lora_cfg)
    with torch.no_grad():
        for n, p in policy.named_parameters():
            if "lora_B" in n:
                p.normal_(0, 0.3)
    return policy


def test_round_trip_with_live_adapter(policy, cfg, tmp_path):
    _live_adapter(policy, cfg.policy.lora)
    inputs = build_inputs(policy, make_obs(4, seed=2))
    before = act(policy, inputs, greedy=True)
    with policy.reference_mode():
        ref = act(policy, inputs, greedy=True)
    back = load_policy(save_policy(policy, tmp_path / "stage1"), cfg)
    assert back.has_adapter
    assert torch.equal(act(back, inputs, greedy=True).logprobs, before.logprobs)
    with back.reference_mode():
        assert torch.equal(act(back, inputs, greedy=True).logprobs, ref.logprobs)


def test_refuses_missing_incomplete_and_mismatched(policy, cfg, tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_policy(tmp_path / "nope", cfg)
    path = save_policy(policy, tmp_path / "ck")
    with pytest.raises(CheckpointError, match="grammar"):
        load_policy(path, load_config("default", {**TINY, "sim.actions.n_bins": 51}))
    with pytest.raises(CheckpointError, match="grammar"):
        load_policy(path, load_config("default", {**TINY, "sim.actions.forward": [0.0, 4.0]}))
    with pytest.raises(CheckpointError, match="policy.backbone"):
        load_policy(path, load_config("default", {**TINY, "policy.backbone.hidden_size": 64}))
    (path / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="missing model.safetensors"):
        load_policy(path, cfg)
    (path / "manifest.json").unlink()
    with pytest.raises(CheckpointError, match="incomplete"):
        load_policy(path, cfg)


def test_backbone_path_loads_a_local_causal_lm(tmp_path):
    lm = LlamaForCausalLM(LlamaConfig(vocab_size=40, hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                                      num_attention_heads=2, num_key_value_heads=2, max_position_embeddings=128))
    lm.save_pretrained(str(tmp_path / "tiny-lm"))
    saved_row = lm.get_input_embeddings().weight[7].detach().clone()
    cfg = load_config("default", {**TINY, "policy.backbone.path": str(tmp_path / "tiny-lm")})
    policy = build_policy(cfg, TEXTS, seed=0)
    rows = policy.backbone.get_input_embeddings().weight.shape[0]
    assert rows == len(policy.tokenizer) > 40  # resized for the text + action tokens
    assert torch.equal(policy.backbone.get_input_embeddings().weight[7], saved_row)  # pretrained rows kept
    inputs = build_inputs(policy, make_obs(3))
    out = act(policy, inputs, greedy=True)
    assert all(a["invalid"] == 0 for a in out.actions)
    back = load_policy(save_policy(policy, tmp_path / "ck"), cfg)
    assert torch.equal(act(back, inputs, greedy=True).tokens, out.tokens)
    with pytest.raises(CheckpointError, match="cannot load"):
        build_policy(load_config("default", {**TINY, "policy.backbone.path": str(tmp_path / "missing")}), TEXTS)


def test_grammar_json_records_the_codec(policy, tmp_path):
    data = json.loads((save_policy(policy, tmp_path / "ck") / "grammar.json").read_text())
    assert data["n_bins"] == 99 and data["forward"] == [0.0, 5.0] and data["decision_positions"] == [0, 1, 2, 3]


def test_an_adapter_on_the_last_layer_comes_back_there(tmp_path):
    """`policy.lora.layers` is saved with the adapter: the loaded policy adapts the same layer
    and acts the same, whatever the config it is loaded with says."""
    cfg = load_config("default", {**TINY, "policy.backbone.num_layers": 2, "policy.lora.layers": 1})
    policy = _live_adapter(build_policy(cfg, TEXTS, seed=0), cfg.policy.lora)
    inputs = build_inputs(policy, make_obs(4, seed=2))
    before = act(policy, inputs, greedy=True)
    back = load_policy(save_policy(policy, tmp_path / "stage1"), load_config("default", {**TINY, "policy.backbone.num_layers": 2}))
    assert {n.split(".layers.")[1].split(".")[0] for n, _ in back.named_parameters() if "lora_" in n} == {"1"}
    assert torch.equal(act(back, inputs, greedy=True).logprobs, before.logprobs)
