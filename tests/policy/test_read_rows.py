"""`policy.last_layer_rows: read`: the last decoder layer at the rows the policy reads only.

The same mathematics as every row (`all`), up to rounding; less work; refused in one line for
a decoder it does not know."""

import pytest
import torch
from policy_fixtures import TEXTS, TINY, make_obs, spread_init

from recoverfly.config import load_config
from recoverfly.errors import ConfigError
from recoverfly.perf import count_flops
from recoverfly.policy.decode import act, evaluate_actions, prefill
from recoverfly.policy.inputs import build_inputs
from recoverfly.policy.model import build_policy, enable_lora


TWO_LAYERS = {**TINY, "policy.backbone.num_layers": 2}  # a layer before the last one: its cache, its outputs


def _policy(rows: str, attention: str = "sdpa", finetune: str = "lora"):
    """The RL policy (a LoRA with non-zero weights over the spread initial policy), or with
    `finetune="full"` the policy as BC trains it (every weight), one seed."""
    cfg = load_config("default", {**TWO_LAYERS, "policy.last_layer_rows": rows, "policy.attn_implementation": attention})
    policy = spread_init(build_policy(cfg, TEXTS, seed=0))
    if finetune == "full":
        return policy
    enable_lora(policy, cfg.policy.lora)
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in policy.adapter_parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.05)
    return policy


def _run(policy, obs):
    """Teacher-forced outputs and gradients, greedy and sampled actions, a prefill and its cache."""
    inputs = build_inputs(policy, obs)
    sampled = act(policy, inputs, greedy=False, generator=torch.Generator().manual_seed(2))
    ev = evaluate_actions(policy, inputs, sampled.tokens, sampled.mask)
    (ev.logprobs.sum() + ev.entropy.sum() + ev.values.sum()).backward()
    grads = {n: p.grad for n, p in policy.named_parameters() if p.grad is not None}
    h, _, _, cache = prefill(policy, inputs)
    return {"ev": ev, "grads": grads, "greedy": act(policy, inputs, greedy=True), "sampled": sampled,
            "prefill": h, "cache": [(layer.keys, layer.values) for layer in cache.layers]}


@pytest.mark.parametrize("attention, finetune", [("sdpa", "lora"), ("eager", "lora"), ("sdpa", "full")])
@pytest.mark.parametrize("padded", [True, False])
def test_read_rows_give_what_every_row_gives(attention, finetune, padded):
    obs = make_obs(6, seed=2) if padded else make_obs(6, seed=2)[:1] * 6
    full, read = (_run(_policy(rows, attention, finetune), obs) for rows in ("all", "read"))
    assert (build_inputs(_policy("all"), obs).attention_mask == 0).any() == padded
    close = dict(atol=2e-5, rtol=1e-4)
    for name in ("logprobs", "entropy", "values", "log_dists"):
        torch.testing.assert_close(getattr(read["ev"], name), getattr(full["ev"], name), **close)
    assert full["grads"].keys() == read["grads"].keys() and any("layers.1." in n for n in full["grads"])
    for name, grad in full["grads"].items():  # the last layer's adapters learn from the rows read alone
        torch.testing.assert_close(read["grads"][name], grad, **close)
    assert torch.equal(read["greedy"].tokens, full["greedy"].tokens)
    assert torch.equal(read["sampled"].tokens, full["sampled"].tokens)
    torch.testing.assert_close(read["sampled"].logprobs, full["sampled"].logprobs, **close)
    torch.testing.assert_close(read["prefill"], full["prefill"], **close)
    for (k_read, v_read), (k_full, v_full) in zip(read["cache"], full["cache"], strict=True):
        torch.testing.assert_close(k_read, k_full, **close)  # the last layer's keys cover every position
        torch.testing.assert_close(v_read, v_full, **close)


def test_read_rows_do_less_work_per_transition():
    obs = make_obs(8, seed=3)

    def update_flops(rows: str) -> int:
        policy = _policy(rows)
        inputs = build_inputs(policy, obs)
        out = act(policy, inputs, greedy=False, generator=torch.Generator().manual_seed(0))
        flops, _ = count_flops(lambda: evaluate_actions(policy, inputs, out.tokens, out.mask).logprobs.sum().backward())
        return flops

    full, read = update_flops("all"), update_flops("read")
    assert read < 0.85 * full, (read, full)  # 2 layers; the last one's MLP and queries at 4 of ~30 rows


def test_read_rows_refuse_a_decoder_they_do_not_know_in_one_line(tmp_path):
    from vlm_fixtures import make_tiny_gpt2

    cfg = load_config("default", {**TWO_LAYERS, "policy.backbone.path": str(make_tiny_gpt2(tmp_path)),
                                  "policy.last_layer_rows": "read"})
    with pytest.raises(ConfigError, match=r"^policy.last_layer_rows: read needs a Llama decoder; this backbone has "
                                          r"a GPT2Model \(no layers, rotary_emb and norm\) \(auto runs every row there\)$"):
        build_policy(cfg, TEXTS, seed=0)
    assert not build_policy(cfg.with_overrides({"policy.last_layer_rows": "auto"}), TEXTS, seed=0).reads_rows


def test_the_key_is_in_no_hash():
    """`last_layer_rows` changes rounding only, like the thread count: at either value a config's
    hashes are those from before the key existed, so the committed initial policy of `default`
    (made with `all`) is fresh for `default`, which sets `auto`."""
    import json
    from pathlib import Path

    from recoverfly.rl.run_dir import pretrain_hash, stage_hash

    meta = json.loads((Path(__file__).parents[2] / "docs/results/default/init/train_meta.json").read_text())
    assert load_config("default").policy.last_layer_rows == "auto"
    for rows in ("all", "read", "auto"):
        assert pretrain_hash(load_config("default", {"policy.last_layer_rows": rows})) == meta["config"]
        assert stage_hash(load_config("default", {"policy.last_layer_rows": rows})) == stage_hash(load_config("default"))


@pytest.mark.parametrize("vlm", ["llava", "idefics3"])
def test_read_rows_run_the_text_model_of_a_llama_based_vlm(tiny_vlms, vlm):
    outputs = {}
    for rows in ("all", "read", "auto"):
        cfg = load_config("default", {**TINY, "policy.backbone.path": str(tiny_vlms[vlm]), "policy.last_layer_rows": rows})
        policy = build_policy(cfg, TEXTS, seed=0)
        assert policy.reads_rows == (rows != "all")
        inputs = build_inputs(policy, make_obs(3))
        out = act(policy, inputs, greedy=True)
        outputs[rows] = (out.tokens, evaluate_actions(policy, inputs, out.tokens, out.mask).logprobs)
    assert torch.equal(outputs["read"][0], outputs["all"][0])
    torch.testing.assert_close(outputs["read"][1], outputs["all"][1], atol=2e-5, rtol=1e-4)
