import math

import pytest
import torch

from recoverfly.policy.decode import (
    NEG, GrammarLogitsProcessor, act, act_inference, evaluate_actions, generate_tokens, masked_entropy,
    masked_log_probs, position_ids_from_mask, prefix_embeddings, state_values,
)
from recoverfly.policy.model import enable_lora
from recoverfly.policy.inputs import PolicyInputs, build_inputs

from policy_fixtures import make_obs


def test_masked_log_probs_uniform_and_finite():
    logits = torch.zeros(2, 6)
    allowed = torch.tensor([[1, 1, 1, 0, 0, 0], [0, 0, 0, 0, 1, 1]], dtype=torch.bool)
    logp = masked_log_probs(logits, allowed, 0.7)
    assert torch.isfinite(logp).all()
    torch.testing.assert_close(logp.exp().sum(-1), torch.ones(2))
    torch.testing.assert_close(masked_entropy(logp, allowed), torch.tensor([3.0, 2.0]).log())
    assert (logp.exp()[~allowed] == 0).all()


def test_masked_entropy_over_the_allowed_entries_only():
    valid = torch.tensor([[[True, True, True, False, False], [True, True, True, True, True]]])
    ld = masked_log_probs(torch.zeros(1, 2, 5), valid, 1.0)
    assert masked_entropy(ld, valid).tolist()[0] == pytest.approx([math.log(3), math.log(5)], rel=1e-6)
    few = torch.tensor([[[True, True, True, False]]])
    peaked = masked_log_probs(torch.tensor([[[0.0, 50.0, 0.0, 3.0]]]), few, 1.0)
    assert 0 <= masked_entropy(peaked, few).item() < 1e-12
    rand = masked_entropy(masked_log_probs(torch.randn(3, 2, 5), valid.expand(3, 2, 5), 1.0), valid.expand(3, 2, 5))
    assert (rand[:, 0] <= math.log(3) + 1e-6).all() and (rand >= 0).all()
    assert not torch.isnan(masked_entropy(ld.masked_fill(~valid, -float("inf")), valid)).any()


def test_logprobs_equal_direct_computation(policy, inputs):
    temp = 0.6
    out = act(policy, inputs, greedy=False, temperature=temp, generator=torch.Generator().manual_seed(1))
    # direct: full-vocabulary logits of a plain teacher-forced LM call, manual log_softmax over the valid set
    embeds, mask = prefix_embeddings(policy, inputs)
    seq = torch.cat([embeds, policy.embed_tokens(out.tokens[:, :3])], 1)
    am = torch.cat([mask, torch.ones(len(inputs), 3, dtype=mask.dtype)], 1)
    with torch.no_grad():
        logits = policy.backbone(inputs_embeds=seq, attention_mask=am, position_ids=position_ids_from_mask(am)).logits[:, -4:]
    g = policy.grammar
    for k, valid in enumerate([g.allowed_ids(0), g.allowed_ids(1), g.allowed_ids(2), g.allowed_ids(3)]):
        valid = torch.tensor(valid)
        lsm = torch.log_softmax(logits[:, k, valid].double() / temp, -1)
        taken = (out.tokens[:, k : k + 1] == valid).double().argmax(-1)
        expected = lsm.gather(1, taken[:, None]).squeeze(1)
        torch.testing.assert_close(out.logprobs[:, k].double(), expected, atol=1e-5, rtol=0)
    assert out.mask[:, :4].all() and not out.mask[:, 4].any()
    assert (out.logprobs[:, 4] == 0).all()


def test_act_and_evaluate_agree(policy, inputs):
    out = act(policy, inputs, greedy=False, temperature=0.8, generator=torch.Generator().manual_seed(3))
    ev = evaluate_actions(policy, inputs, out.tokens, out.mask, temperature=0.8)
    assert (ev.logprobs - out.logprobs).abs().max() < 1e-5
    assert (ev.values - out.values).abs().max() < 1e-5
    assert ev.log_dists.shape == (len(inputs), 5, 3 * policy.grammar.n_bins + 2)
    # entropies over the valid set only; zero outside the decision mask
    assert (ev.entropy[:, :3] <= torch.log(torch.tensor(99.0)) + 1e-5).all() and (ev.entropy[:, :3] > 0).all()
    assert (ev.entropy[:, 4] == 0).all()
    assert (ev.log_dists[~ev.allowed] <= NEG / 2).all()
    torch.testing.assert_close(ev.log_dists.exp().sum(-1), torch.ones(len(inputs), 5))
    # the gradient flows into the policy
    ev.logprobs.sum().backward()
    assert policy.vision.convs[0].weight.grad.abs().sum() > 0


def test_inference_mode_gives_the_same_bits(policy, cfg):
    """Evaluation and rollouts act under inference mode: the same tokens, log-probs, values and
    visual tokens, bit for bit, as `act` (sampled with a seeded generator and greedy, prompts of
    several lengths, the LoRA-wrapped RL policy with its frozen vision encoder)."""
    enable_lora(policy, cfg.policy.lora)
    batch = build_inputs(policy, make_obs(6, seed=2))
    assert (batch.attention_mask == 0).any()
    for kwargs in ({"greedy": True}, {"greedy": False, "temperature": 0.8}):
        plain = act(policy, batch, generator=torch.Generator().manual_seed(4), **kwargs)
        fast = act_inference(policy, batch, generator=torch.Generator().manual_seed(4), **kwargs)
        assert fast.tokens.is_inference() and fast.visual is not None
        for name in ("tokens", "mask", "logprobs", "values", "visual"):
            assert torch.equal(getattr(plain, name), getattr(fast, name)), name
        assert [a["command"].tolist() for a in plain.actions] == [a["command"].tolist() for a in fast.actions]
    assert torch.equal(state_values(policy, batch), plain.values)


def test_value_head_input_detached_by_default(policy, inputs):
    ev = evaluate_actions(policy, inputs, act(policy, inputs, greedy=True).tokens, act(policy, inputs, greedy=True).mask)
    ev.values.sum().backward()
    assert policy.vision.convs[0].weight.grad is None
    assert policy.value_head.net[0].weight.grad.abs().sum() > 0


def test_sampling_is_seeded_and_valid(policy, inputs):
    a = act(policy, inputs, temperature=1.0, generator=torch.Generator().manual_seed(5))
    b = act(policy, inputs, temperature=1.0, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a.tokens, b.tokens)
    assert all(x["invalid"] == 0 for x in a.actions)
    for row, action in zip(a.tokens, a.actions):
        expected = policy.grammar.decode(row)
        assert (expected["command"] == action["command"]).all() and expected["land"] == action["land"]
    # the sampled tokens are distributed as the logprobs say: a different seed gives other tokens
    c = act(policy, inputs, temperature=1.0, generator=torch.Generator().manual_seed(6))
    assert not torch.equal(a.tokens, c.tokens)
    with pytest.raises(ValueError):
        act(policy, inputs, temperature=0.0)


def test_batch_equals_single(policy):
    obs = make_obs(6, seed=2)
    batch = build_inputs(policy, obs)
    assert (batch.attention_mask == 0).any(), "the prompts must differ in length for this test"
    out = act(policy, batch, greedy=False, temperature=1.0, generator=torch.Generator().manual_seed(0))
    ev = evaluate_actions(policy, batch, out.tokens, out.mask)
    greedy = act(policy, batch, greedy=True)
    for i in range(len(obs)):
        single = build_inputs(policy, obs[i : i + 1])
        ev1 = evaluate_actions(policy, single, out.tokens[i : i + 1], out.mask[i : i + 1])
        assert (ev1.logprobs - ev.logprobs[i]).abs().max() < 1e-5
        assert (ev1.values - ev.values[i]).abs().max() < 1e-5
        assert torch.equal(act(policy, single, greedy=True).tokens[0], greedy.tokens[i])
    # re-padding through cat/select changes nothing
    again = PolicyInputs.cat([batch.select([0, 1]), batch.select(slice(2, 6))])
    ev2 = evaluate_actions(policy, again, out.tokens, out.mask)
    assert (ev2.logprobs - ev.logprobs).abs().max() < 1e-5


def test_greedy_equals_generate(policy):
    batch = build_inputs(policy, make_obs(8, seed=4))
    ours = act(policy, batch, greedy=True)
    theirs = generate_tokens(policy, batch, greedy=True)
    assert torch.equal(ours.tokens, theirs)
    assert len({tuple(t.tolist()) for t in ours.tokens}) > 1, "inputs must give different actions"


def test_logits_processor_masks_per_position(policy):
    g = policy.grammar
    vocab = policy.backbone.get_output_embeddings().weight.shape[0]
    proc = GrammarLogitsProcessor(g, vocab)
    scores = torch.zeros(2, vocab)
    for k in range(5):
        out = proc(torch.zeros(2, k, dtype=torch.long), scores.clone())
        allowed = (out > NEG).nonzero()[:, 1].unique().tolist()
        expected = sorted(g.allowed_ids(k) if k < 4 else (g.eos_id,))
        assert allowed == expected


def test_pose_is_not_used(policy, obs):
    a = build_inputs(policy, obs)
    for o in obs:
        o["pose"] = o["pose"] + 100.0
        o["front_depth"] = o["front_depth"] * 0
    b = build_inputs(policy, obs)
    assert torch.equal(act(policy, a, greedy=True).tokens, act(policy, b, greedy=True).tokens)


def test_eval_mode_switches_a_training_module_and_leaves_an_evaluating_one_alone():
    import torch

    from recoverfly.policy.decode import eval_mode

    net = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Dropout(0.5))
    with eval_mode(net):
        assert not net.training and not net[1].training
    assert net.training and net[1].training  # back to training
    net.eval()
    calls = []
    net.train = lambda mode=True: calls.append(mode)  # an evaluating module is not walked again
    with eval_mode(net):
        assert not net[1].training
    assert calls == [] and not net.training
