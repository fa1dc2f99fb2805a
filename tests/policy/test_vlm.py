"""Vision-language backbones (LLaVA with a CLIP tower, Idefics3), action tokens, LoRA targets."""

from __future__ import annotations

import pytest
import torch
from policy_fixtures import TEXTS, TINY, make_obs, spread_init

from recoverfly.config import load_config
from recoverfly.errors import ConfigError
from recoverfly.policy.checkpoint import load_policy, save_policy
from recoverfly.policy.decode import act, evaluate_actions, generate_tokens, prefill
from recoverfly.policy.inputs import build_inputs
from recoverfly.policy.model import build_policy, enable_lora
from recoverfly.policy.vlm import language_model_prefix, vision_tower

ARCHS = ("llava", "idefics3")


def vlm_cfg(path, **extra):
    return load_config("default", {**TINY, "policy.backbone.path": str(path), **extra})


@pytest.fixture(params=ARCHS)
def vlm(request, tiny_vlms):
    cfg = vlm_cfg(tiny_vlms[request.param])
    return cfg, spread_init(build_policy(cfg, TEXTS, seed=0))


def test_the_vlms_own_tower_and_processor_replace_the_built_in_encoder(vlm):
    cfg, policy = vlm
    assert policy.is_vlm and policy.vision is None and policy.image_processor is not None
    tower = vision_tower(policy.backbone)
    assert not any(p.requires_grad for p in tower.parameters())  # frozen by default
    pixels = build_inputs(policy, make_obs(2)).pixels
    feats = policy.visual_tokens(pixels)
    # the front and down views are that model's images, in order: [front tokens][down tokens]
    front = policy.visual_tokens(pixels[:, :1])
    assert feats.shape[1] == 2 * front.shape[1] and torch.allclose(feats[:, : front.shape[1]], front, atol=1e-6)


def test_greedy_decoder_equals_generate_with_the_grammar_processor(vlm):
    _, policy = vlm
    inputs = build_inputs(policy, make_obs(4))
    out = act(policy, inputs, greedy=True)
    assert len({tuple(t) for t in out.tokens.tolist()}) > 1  # the inputs give different actions
    assert torch.equal(out.tokens, generate_tokens(policy, inputs, greedy=True))
    assert all(a["invalid"] == 0 for a in out.actions)


def test_one_log_prob_function_and_the_value_of_the_last_prompt_state(vlm):
    _, policy = vlm
    inputs = build_inputs(policy, make_obs(3))
    out = act(policy, inputs, greedy=False, generator=torch.Generator().manual_seed(0))
    ev = evaluate_actions(policy, inputs, out.tokens, out.mask)
    assert torch.allclose(ev.logprobs, out.logprobs, atol=1e-5)
    h, *_ = prefill(policy, inputs)
    assert torch.allclose(ev.values, policy.value_head(h), atol=1e-5)


def test_lora_adapts_the_language_model_only(vlm):
    cfg, policy = vlm
    enable_lora(policy, cfg.policy.lora)
    lm = language_model_prefix(policy.backbone)
    lora = [n for n, _ in policy.backbone.named_parameters() if "lora_" in n]
    assert lora and all(n.startswith(lm + ".") for n in lora)
    trainable = [n for n, p in policy.named_parameters() if p.requires_grad]
    assert all("lora_" in n or n.startswith("value_head.") for n in trainable)
    assert policy.vision_frozen  # tower and projector fixed: act's visual tokens are reused in the update
    policy.set_full_finetune()  # full fine-tuning: the projector trains, the tower stays frozen
    assert not policy.vision_frozen and not any(p.requires_grad for p in vision_tower(policy.backbone).parameters())


def test_the_update_reuses_a_vlms_visual_tokens_under_lora(vlm):
    cfg, policy = vlm
    enable_lora(policy, cfg.policy.lora)
    inputs = build_inputs(policy, make_obs(4))
    out = act(policy, inputs, generator=torch.Generator().manual_seed(0))
    assert out.visual is not None and out.visual.shape[1] == policy.num_visual_tokens
    fresh = evaluate_actions(policy, inputs, out.tokens, out.mask)
    cached = evaluate_actions(policy, inputs, out.tokens, out.mask, visual=out.visual)
    assert torch.equal(fresh.log_dists, cached.log_dists) and torch.equal(fresh.values, cached.values)


def test_checkpoint_round_trip(vlm, tmp_path):
    cfg, policy = vlm
    enable_lora(policy, cfg.policy.lora)
    with torch.no_grad():
        for p in policy.adapter_parameters():
            p.add_(0.3 * torch.randn_like(p))
    inputs = build_inputs(policy, make_obs(4))
    out = act(policy, inputs, greedy=True)
    back = load_policy(save_policy(policy, tmp_path / "ck"), cfg)
    assert back.is_vlm and back.has_adapter and back.image_processor is not None
    again = act(back, build_inputs(back, make_obs(4)), greedy=True)
    assert torch.equal(again.tokens, out.tokens) and torch.allclose(again.values, out.values)


def test_action_tokens_add_grows_the_embedding_with_mean_rows(tiny_vlms):
    cfg = vlm_cfg(tiny_vlms["llava"])
    policy = build_policy(cfg, TEXTS, seed=0)
    from transformers import AutoModelForImageTextToText

    original = AutoModelForImageTextToText.from_pretrained(tiny_vlms["llava"]).get_input_embeddings().weight
    emb = policy.backbone.get_input_embeddings().weight
    old = original.shape[0]
    assert emb.shape[0] == len(policy.tokenizer) > old
    assert torch.equal(emb[:old], original)
    assert torch.allclose(emb[old:], original.mean(0).expand(emb.shape[0] - old, -1))
    assert min(policy.grammar.token_ids[:-1]) >= old  # the action tokens are the new rows


def test_action_tokens_reuse_tail_maps_onto_the_last_ordinary_tokens(tiny_vlms, tmp_path):
    cfg = vlm_cfg(tiny_vlms["idefics3"], **{"policy.action_tokens": "reuse_tail"})
    policy = spread_init(build_policy(cfg, TEXTS, seed=0))
    tok = policy.tokenizer
    assert policy.backbone.get_input_embeddings().weight.shape[0] == len(tok)  # nothing added
    ids = policy.grammar.token_ids[:-1]
    assert ids[0] == tok.vocab_size - 1 and list(ids) == sorted(ids, reverse=True)
    assert not set(ids) & set(tok.all_special_ids) and policy.grammar.eos_id == tok.eos_token_id
    inputs = build_inputs(policy, make_obs(4))
    out = act(policy, inputs, greedy=True)
    assert torch.equal(out.tokens, generate_tokens(policy, inputs))
    back = load_policy(save_policy(policy, tmp_path / "ck"), cfg)
    assert back.grammar.token_ids == policy.grammar.token_ids
    with pytest.raises(Exception, match="action_tokens"):
        load_policy(tmp_path / "ck", vlm_cfg(tiny_vlms["idefics3"]))


def test_reuse_tail_refuses_a_vocabulary_too_small(cfg):
    small = cfg.with_overrides({"policy.action_tokens": "reuse_tail"})
    with pytest.raises(Exception, match="reuse_tail needs 298 ordinary tokens"):
        build_policy(small, TEXTS, seed=0)


def test_gpt2_default_lora_targets_come_from_peft_and_bad_names_fail_in_one_line(tmp_path):
    from vlm_fixtures import make_tiny_gpt2

    cfg = load_config("default", {**TINY, "policy.backbone.path": str(make_tiny_gpt2(tmp_path))})
    policy = spread_init(build_policy(cfg, TEXTS, seed=0))
    enable_lora(policy, cfg.policy.lora)
    lora = {n.split(".lora_")[0].rsplit(".", 1)[-1] for n, _ in policy.backbone.named_parameters() if "lora_A" in n}
    assert lora == {"c_attn"}  # peft's default for gpt2
    inputs = build_inputs(policy, make_obs(4))
    assert torch.equal(act(policy, inputs, greedy=True).tokens, generate_tokens(policy, inputs))  # and it runs
    policy = build_policy(cfg, TEXTS, seed=0)
    bad = cfg.policy.lora.model_copy(update={"target_modules": ("q_proj", "nonsense")})
    with pytest.raises(ConfigError, match=r"match no linear layer of the gpt2 language model; its linear layers: c_attn"):
        enable_lora(policy, bad)
    policy = build_policy(cfg, TEXTS, seed=0)
    enable_lora(policy, cfg.policy.lora.model_copy(update={"target_modules": "all-linear"}))
    lora = {n.split(".lora_")[0].rsplit(".", 1)[-1] for n, _ in policy.backbone.named_parameters() if "lora_A" in n}
    assert lora == {"c_attn", "c_fc", "c_proj"}


def test_the_aerialvla_preset_needs_a_path_and_then_runs_a_vlm(tiny_vlms):
    with pytest.raises(ConfigError, match="policy.backbone.kind = vlm needs policy.backbone.path"):
        build_policy(load_config("aerialvla"), TEXTS)
    cfg = load_config("aerialvla", {"policy.backbone.path": str(tiny_vlms["llava"]), "run.dtype": "float32"})
    policy = build_policy(cfg, TEXTS, seed=0)
    assert policy.is_vlm and len(policy.grammar.token_ids) == 3 * 99 + 2
    lm = language_model_prefix(policy.backbone)
    linear = {n for n, m in policy.backbone.named_modules() if isinstance(m, torch.nn.Linear) and n.startswith(lm + ".")}
    enable_lora(policy, cfg.policy.lora)  # all-linear: every linear layer of the language model
    adapted = {n.split(".lora_A")[0] for n, _ in policy.backbone.named_parameters() if "lora_A" in n}
    assert linear and adapted == linear
    out = act(policy, build_inputs(policy, make_obs(2)), greedy=True)
    assert all(a["invalid"] == 0 for a in out.actions)


def test_without_a_saved_processor_the_views_are_resized_for_the_tower(tiny_vlms, tmp_path):
    import shutil

    bare = tmp_path / "bare"
    shutil.copytree(tiny_vlms["llava"], bare, ignore=shutil.ignore_patterns("preprocessor_config.json"))
    policy = build_policy(vlm_cfg(bare), TEXTS, seed=0)
    with_processor = build_policy(vlm_cfg(tiny_vlms["llava"]), TEXTS, seed=0)
    assert policy.image_processor is None
    pixels = build_inputs(policy, make_obs(2)).pixels
    assert policy.visual_tokens(pixels).shape == with_processor.visual_tokens(pixels).shape
