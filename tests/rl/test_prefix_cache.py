"""RL's adapter on the last decoder layers (`policy.lora.layers`) and the frozen layers below it
computed once per rollout epoch (`ppo.prefix_cache`): the same update to rounding."""

from __future__ import annotations

import pytest
import torch
from ppo_fixtures import TINY, adapted_layer_indices, lora_policy, one_update

from recoverfly.config import load_config
from recoverfly.errors import ConfigError
from recoverfly.policy import prefix_cache
from recoverfly.policy.model import build_policy, enable_lora
from recoverfly.policy.prefix_cache import first_trained_layer
from recoverfly.rl import log_keys as K

TWO_LAYERS = {**TINY, "policy.backbone.num_layers": 2, "policy.last_layer_rows": "read"}


def _cfg(**overrides):
    return load_config("default", {**TWO_LAYERS, "policy.lora.layers": None, "ppo.update_epochs": 2, "ppo.rollout_batch": 48,
                                   "ppo.global_batch": 16, "ppo.micro_batch": 8, **overrides})


_policy = lora_policy  # a seeded policy whose adapter moves it away from its reference


_update = one_update


def test_the_adapter_sits_on_the_last_layers_only():
    policy = _policy(_cfg(**{"policy.lora.layers": 1}))
    assert adapted_layer_indices(policy) == {"1"}
    assert first_trained_layer(policy) == 1
    everywhere = _policy(_cfg())
    assert adapted_layer_indices(everywhere) == {"0", "1"}
    assert first_trained_layer(everywhere) is None  # the first layer trains: nothing frozen to compute once
    with pytest.raises(ConfigError, match="policy.lora.layers is 3, but the language model has 2 decoder layers"):
        _policy(_cfg(**{"policy.lora.layers": 3}))


def test_nothing_is_cached_where_the_decoder_runs_every_row():
    assert first_trained_layer(_policy(_cfg(**{"policy.lora.layers": 1, "policy.last_layer_rows": "all"}))) is None


@pytest.mark.parametrize("reference_pass", ["rollout", "micro_batch"])
def test_the_cached_prefix_gives_the_same_update_to_rounding(tmp_path, monkeypatch, reference_pass):
    used = []
    rows = prefix_cache.PrefixCache.rows
    monkeypatch.setattr(prefix_cache.PrefixCache, "rows", lambda self, index: used.append(len(index)) or rows(self, index))
    kw = {"policy.lora.layers": 1, "ppo.reference_pass": reference_pass}
    cached, w1 = _update(_cfg(**kw, **{"ppo.prefix_cache": True}), tmp_path)
    # the policy's rows in 2 passes; the reference's once, or with the policy's in each micro-batch
    assert sum(used) == 2 * 48 + (48 if reference_pass == "rollout" else 0)
    used.clear()
    uncached, w2 = _update(_cfg(**kw, **{"ppo.prefix_cache": False}), tmp_path)
    assert not used
    for key in (K.LOSS, K.POLICY_LOSS, K.VALUE_LOSS, K.KL_REF, K.ENTROPY, K.GRAD_NORM):
        assert cached[key] == pytest.approx(uncached[key], rel=1e-4, abs=1e-7), key
    assert cached[K.KL_REF] > 0
    assert w1.keys() == w2.keys()
    moved = [k for k in w1 if "lora_B" in k]
    assert moved and all(torch.allclose(w1[k], w2[k], atol=1e-5) for k in w1)
    before = _policy(_cfg(**kw)).state_dict()
    assert any(not torch.equal(w1[k], before[k]) for k in moved)  # the update did move the adapter


def test_the_cached_update_is_deterministic(tmp_path):
    cfg = _cfg(**{"policy.lora.layers": 1})
    a, wa = _update(cfg, tmp_path / "a")
    b, wb = _update(cfg, tmp_path / "b")
    assert a == b and all(torch.equal(wa[k], wb[k]) for k in wa)


def test_the_keys_leave_published_hashes_as_they_were():
    """At its default (every layer) `lora.layers` is in no hash, `prefix_cache` never is; another
    placement is another RL stage but the same behaviour cloning (BC trains the full model)."""
    import json
    from pathlib import Path

    from recoverfly.rl.run_dir import STAGE_SECTIONS, TEST_SIZE_KEYS, pretrain_hash, stage_hash

    meta = json.loads((Path(__file__).parents[2] / "docs/results/default/init/train_meta.json").read_text())
    default = load_config("default")
    assert default.policy.lora.layers == 1
    every = load_config("default", {"policy.lora.layers": None})
    assert pretrain_hash(default) == pretrain_hash(every) == meta["config"]
    assert stage_hash(every) != stage_hash(default)
    assert stage_hash(load_config("default", {"ppo.prefix_cache": False})) == stage_hash(default)
    # at every layer the key is in no hash: the hash of a config from before the key existed
    assert stage_hash(every) == every.section_hash(*STAGE_SECTIONS, without={**TEST_SIZE_KEYS, "policy": ("lora.layers",)})
    lora_bc = {"bc.train": "lora"}
    assert pretrain_hash(load_config("default", {**lora_bc, "policy.lora.layers": 1})) != \
        pretrain_hash(load_config("default", {**lora_bc, "policy.lora.layers": None}))


@pytest.mark.parametrize("vlm", ["llava", "idefics3"])
def test_a_vlm_gets_its_adapter_on_its_language_models_last_layer(tmp_path, monkeypatch, vlm):
    import vlm_fixtures

    text_config = vlm_fixtures._text_config
    monkeypatch.setattr(vlm_fixtures, "_text_config", lambda tok: text_config(tok).__class__(
        **{**text_config(tok).to_dict(), "num_hidden_layers": 2}))
    path = vlm_fixtures.make_tiny_vlms(tmp_path)[vlm]
    cfg = load_config("default", {**TINY, "policy.backbone.path": str(path), "policy.lora.layers": 1})
    policy = build_policy(cfg, ["Fly forward and find the target."], seed=0)
    enable_lora(policy, cfg.policy.lora)
    assert policy.backbone.config.get_text_config().num_hidden_layers == 2
    assert adapted_layer_indices(policy.decoder()) == {"1"}
    in_decoder = sum("lora_" in n for n, _ in policy.decoder().named_parameters())
    assert in_decoder and sum("lora_" in n for n, _ in policy.named_parameters()) == in_decoder  # none in the tower
