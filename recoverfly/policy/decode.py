"""Batched, KV-cached, grammar-constrained decoding and THE one action log-prob function.

Every action probability (sampling, behaviour log-probs, PPO update, entropy, exact KL) goes
through `masked_log_probs`: fp32 logits over the action vocabulary, divided by the
temperature, non-grammatical entries filled with `finfo.min` (not -inf, so entropies never
hit 0 * -inf), log-softmax. All forwards run with the module in eval mode (dropout off,
LoRA dropout included) and under the policy's precision (bf16 autocast on CUDA with
`run.dtype: bfloat16`; the logits are cast to fp32 before the log-softmax).

Sequence layout: `[visual tokens][left padding][BOS prompt Action:][action tokens]`. The
padding of the text sits after the visual tokens, but it is masked out and position ids are
derived from the attention mask (cumsum - 1, as `generate()` does), so every row sees exactly
the sequence `[visual][BOS prompt Action:]...` at positions 0, 1, 2, ... whatever its
batch-mates' lengths.

Decode steps: one prefill over visual + prompt, then the bins at positions 0..2 and LAND|EOS
at position 3, one cached forward each. Position 4 (EOS after LAND) is forced, so it needs no
forward; its log-prob is 0 and it is outside the decision mask.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from transformers import DynamicCache, LogitsProcessor, LogitsProcessorList

from recoverfly.policy.actions import K_MAX, ActionGrammar
from recoverfly.policy.inputs import PolicyInputs
from recoverfly.policy.model import VlaPolicy
from recoverfly.policy.read_rows import read_rows_forward

NEG = torch.finfo(torch.float32).min
N_DECISIONS = 4


@dataclass
class ActOutput:
    tokens: torch.LongTensor  # [B, K] vocabulary ids, pad beyond the realised length
    mask: torch.BoolTensor  # [B, K] decision positions (0..3)
    logprobs: torch.Tensor  # [B, K] behaviour log-probs, 0 where mask is False
    values: torch.Tensor  # [B]
    actions: list[dict[str, Any]]  # env actions
    visual: torch.Tensor | None = None  # [B, V, hidden] visual tokens, kept when the vision encoder is frozen


@dataclass
class EvalOutput:
    logprobs: torch.Tensor  # [B, K], 0 where mask is False
    entropy: torch.Tensor  # [B, K] over the allowed tokens, 0 where mask is False
    values: torch.Tensor  # [B]
    log_dists: torch.Tensor  # [B, K, A] log-probs over the action vocabulary (NEG off-grammar)
    allowed: torch.BoolTensor  # [B, K, A] grammar-allowed entries of log_dists


def masked_log_probs(logits: torch.Tensor, allowed: torch.Tensor, temperature: float) -> torch.Tensor:
    """THE log-prob function: fp32 log-softmax of logits/temperature over the allowed entries."""
    if temperature <= 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    z = logits.float() / temperature
    return torch.log_softmax(z.masked_fill(~allowed, NEG), dim=-1)


def masked_entropy(logp: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """Entropy over the allowed entries only (uniform over n allowed -> log n)."""
    return -(logp.exp() * logp).masked_fill(~allowed, 0.0).sum(-1)


@contextlib.contextmanager
def eval_mode(module: torch.nn.Module) -> Iterator[None]:
    """Dropout off for the duration, then the previous mode back. A module already in eval mode
    (`eval()` sets every submodule's flag) is left alone: `train()` walks every submodule, 0.8 ms
    a walk on `default`'s LoRA-wrapped policy (196 modules), two walks per forward."""
    if not module.training:
        yield
        return
    module.eval()
    try:
        yield
    finally:
        module.train()


def position_ids_from_mask(mask: torch.Tensor) -> torch.Tensor:
    return (mask.long().cumsum(-1) - 1).masked_fill(mask == 0, 0)


def prefix_embeddings(policy: VlaPolicy, inputs: PolicyInputs,
                      visual: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """[visual][padded prompt] embeddings and their attention mask; `visual`: the inputs' visual
    tokens computed before (by `policy.visual_tokens`), else they are computed here."""
    if visual is None and inputs.pixels is None:
        raise ValueError("policy inputs without pixels need their visual tokens")
    vis = visual if visual is not None else policy.visual_tokens(inputs.pixels)
    txt = policy.embed_tokens(inputs.input_ids)
    ones = torch.ones(vis.shape[:2], dtype=inputs.attention_mask.dtype, device=vis.device)
    return torch.cat([vis.to(txt.dtype), txt], 1), torch.cat([ones, inputs.attention_mask], 1)


def _forced_tail(batch: int, grammar: ActionGrammar, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Position 4's distribution: EOS with probability 1."""
    allowed = torch.zeros(batch, 1, grammar.num_actions, dtype=torch.bool, device=device)
    allowed[..., grammar.num_actions - 1] = True
    logp = torch.full(allowed.shape, NEG, device=device).masked_fill(allowed, 0.0)
    return logp, allowed


def _finish(policy: VlaPolicy, tokens: torch.Tensor) -> torch.Tensor:
    """Write the forced EOS after LAND (position 4); other rows keep pad there."""
    g = policy.grammar
    tokens[:, 4] = torch.where(tokens[:, 3] == g.land_id, torch.full_like(tokens[:, 4], g.eos_id), tokens[:, 4])
    return tokens


def final_hidden(policy: VlaPolicy, decoder, embeds: torch.Tensor, mask: torch.Tensor, pos: torch.Tensor,
                 read: int, cache=None) -> torch.Tensor:
    """The final hidden states of the last `read` positions, [B, read, hidden]: the decoder at
    every position, or where `policy.last_layer_rows` reads the rows (read; auto on a Llama
    decoder) its last layer at these rows only (`policy/read_rows.py`). `cache`: a KV cache to
    fill (a prefill)."""
    if policy.reads_rows:
        return read_rows_forward(decoder, embeds, mask, pos, read, cache)
    return decoder(inputs_embeds=embeds, attention_mask=mask, position_ids=pos, cache=cache,
                   use_cache=cache is not None).last_hidden_state[:, -read:]


@torch.no_grad()
def prefill(policy: VlaPolicy, inputs: PolicyInputs, decoder=None, visual: torch.Tensor | None = None):
    """Vision encoder + one pass over visual and prompt tokens, filling a KV cache.

    Returns the last prompt token's hidden state, the attention mask, the position ids and the
    cache. Every decoder (ours and `generate()`) pays this cost once per step."""
    decoder = decoder or policy.decoder()
    embeds, mask = prefix_embeddings(policy, inputs, visual)
    pos = position_ids_from_mask(mask)
    cache = DynamicCache(config=policy.backbone.config)
    h = final_hidden(policy, decoder, embeds, mask, pos, 1, cache)[:, -1]
    return h, mask, pos, cache


def _sample(probs: torch.Tensor, generator: torch.Generator | Sequence[torch.Generator] | None) -> torch.Tensor:
    """One draw per row: from one shared generator, or from one generator per row (so that a
    row's draws do not depend on which other rows share its batch)."""
    if generator is None or isinstance(generator, torch.Generator):
        return _multinomial(probs, generator).squeeze(-1)
    return torch.cat([_multinomial(p[None], g) for p, g in zip(probs, generator, strict=True)]).squeeze(-1)


def _multinomial(probs: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """Draw on the generator's device (CPU generators drive GPU policies too: torch refuses a
    generator of another device), so a seed gives the same draws on every device."""
    if generator is None or generator.device == probs.device:
        return torch.multinomial(probs, 1, generator=generator)
    return torch.multinomial(probs.to(generator.device), 1, generator=generator).to(probs.device)


@torch.no_grad()
def act(policy: VlaPolicy, inputs: PolicyInputs, greedy: bool = False, temperature: float = 1.0,
        generator: torch.Generator | Sequence[torch.Generator] | None = None) -> ActOutput:
    """One policy step for a batch: prefill with KV cache, then the action tokens under the grammar.

    `generator` is one generator for the batch or one per row (see `_sample`)."""
    with eval_mode(policy), policy.precision():
        decoder = policy.decoder()
        visual = policy.visual_tokens(inputs.pixels)
        h, mask, pos, cache = prefill(policy, inputs, decoder, visual)
        b = h.shape[0]
        values = policy.value(h)
        next_pos = pos[:, -1:] + 1
        tokens = torch.full((b, K_MAX), policy.tokenizer.pad_token_id, dtype=torch.long, device=h.device)
        logps = torch.zeros(b, K_MAX, device=h.device)
        for k in range(N_DECISIONS):
            logp = masked_log_probs(policy.action_logits(h), policy.position_masks[k].expand(b, -1), temperature)
            if greedy:
                a = logp.argmax(-1)
            else:
                a = _sample(logp.exp(), generator)
            logps[:, k] = logp.gather(1, a[:, None]).squeeze(1)
            tokens[:, k] = policy.action_ids[a]
            if k < N_DECISIONS - 1:
                mask = torch.cat([mask, torch.ones_like(mask[:, :1])], 1)
                h = decoder(inputs_embeds=policy.embed_tokens(tokens[:, k : k + 1]), attention_mask=mask,
                            position_ids=next_pos, cache=cache, use_cache=True).last_hidden_state[:, -1]
                next_pos = next_pos + 1
        tokens = _finish(policy, tokens)
        dmask = torch.zeros(b, K_MAX, dtype=torch.bool, device=h.device)
        dmask[:, :N_DECISIONS] = True
        actions = [policy.grammar.decode(row) for row in tokens.cpu()]
    return ActOutput(tokens, dmask, logps, values, actions, visual if policy.vision_frozen else None)


def act_inference(policy: VlaPolicy, inputs: PolicyInputs, **kwargs) -> ActOutput:
    """`act` under `torch.inference_mode` (no version counters, no view tracking): the same
    kernels, so the same bits, 4-5% faster on `default` at 16 slots (22.1 against 23.1 ms on one
    thread; issue 12). For callers that only read the outputs or copy them (evaluation, a
    rollout's buffer): inference tensors cannot be saved for a backward, so an output that
    goes into a graph as it is (e.g. `tokens` into `evaluate_actions` with grad) needs `act`."""
    with torch.inference_mode():
        return act(policy, inputs, **kwargs)


@torch.inference_mode()
def state_values(policy: VlaPolicy, inputs: PolicyInputs) -> torch.Tensor:
    """V(s) alone: the prefill and the value head, the values `act` returns, without decoding an
    action (the bootstrap at a rollout cut or a truncation). Under inference mode (see
    `act_inference`): the values are read as numbers."""
    with eval_mode(policy), policy.precision():
        h, *_ = prefill(policy, inputs)
        return policy.value(h)


def teacher_forced_sequence(policy: VlaPolicy, inputs: PolicyInputs, tokens: torch.Tensor,
                            visual: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """[visual][padded prompt][the first three action tokens] embeddings and their attention
    mask: the sequence whose last `N_DECISIONS` positions predict the decisions."""
    embeds, am = prefix_embeddings(policy, inputs, visual)
    b = embeds.shape[0]
    seq = torch.cat([embeds, policy.embed_tokens(tokens[:, : N_DECISIONS - 1])], 1)
    return seq, torch.cat([am, torch.ones(b, N_DECISIONS - 1, dtype=am.dtype, device=am.device)], 1)


def evaluate_actions(policy: VlaPolicy, inputs: PolicyInputs | None, tokens: torch.Tensor, mask: torch.Tensor,
                     temperature: float = 1.0, visual: torch.Tensor | None = None, prefix=None) -> EvalOutput:
    """Teacher-forced log-probs, entropies, values and full action distributions (with grad).
    `visual`: the inputs' visual tokens from before (e.g. `ActOutput.visual`), else computed.
    `prefix` (`policy.prefix_cache.Prefix`): the hidden states entering the first trained decoder
    layer, computed before; the forward starts there and `inputs` are not read."""
    g = policy.grammar
    with eval_mode(policy), policy.precision():
        if prefix is not None:
            hidden = read_rows_forward(policy.decoder(), prefix.hidden, prefix.mask, position_ids_from_mask(prefix.mask),
                                       N_DECISIONS, first=prefix.first)
        else:
            seq, am = teacher_forced_sequence(policy, inputs, tokens, visual)
            hidden = final_hidden(policy, policy.decoder(), seq, am, position_ids_from_mask(am), N_DECISIONS)
        b = hidden.shape[0]
        values = policy.value(hidden[:, 0])
        allowed = policy.position_masks[:N_DECISIONS].unsqueeze(0).expand(b, -1, -1)
        logp = masked_log_probs(policy.action_logits(hidden), allowed, temperature)
        tail_logp, tail_allowed = _forced_tail(b, g, hidden.device)
        log_dists = torch.cat([logp, tail_logp], 1)
        allowed = torch.cat([allowed, tail_allowed], 1)
        idx = g.action_index(tokens)
        ok = (idx >= 0) & allowed.gather(2, idx.clamp(min=0).unsqueeze(-1)).squeeze(-1)
        if bool((mask & ~ok).any()):
            raise ValueError("evaluate_actions: a masked position holds a token the grammar does not allow there")
        lp = log_dists.gather(2, idx.clamp(min=0).unsqueeze(-1)).squeeze(-1)
        lp = torch.where(mask, lp, torch.zeros_like(lp))
        ent = torch.where(mask, masked_entropy(log_dists, allowed), torch.zeros_like(lp))
    return EvalOutput(lp, ent, values, log_dists, allowed)


class GrammarLogitsProcessor(LogitsProcessor):
    """The same grammar for `generate()`: scores outside the allowed set -> finfo.min."""

    def __init__(self, grammar: ActionGrammar, vocab_size: int, prompt_length: int = 0) -> None:
        self.grammar = grammar
        self.prompt_length = prompt_length
        self.masks = torch.zeros(K_MAX + 1, vocab_size, dtype=torch.bool)
        for k in range(3):
            self.masks[k, list(grammar.allowed_ids(k))] = True
        self.masks[3, [grammar.land_id, grammar.eos_id]] = True
        self.masks[4:, grammar.eos_id] = True  # after LAND; rows that ended are padded by generate

    def __call__(self, input_ids: torch.LongTensor, scores: torch.Tensor) -> torch.Tensor:
        k = min(input_ids.shape[1] - self.prompt_length, K_MAX)
        allowed = self.masks[k].to(scores.device)
        return scores.masked_fill(~allowed, torch.finfo(scores.dtype).min)


@torch.no_grad()
def generate_tokens(policy: VlaPolicy, inputs: PolicyInputs, greedy: bool = True, temperature: float = 1.0) -> torch.Tensor:
    """Action tokens via `transformers.generate()` with the grammar processor ([B, K], pad-filled)."""
    with eval_mode(policy), policy.precision():
        embeds, mask = prefix_embeddings(policy, inputs)
        vocab = policy.backbone.get_output_embeddings().weight.shape[0]
        proc = GrammarLogitsProcessor(policy.grammar, vocab)
        pad = policy.tokenizer.pad_token_id
        kwargs: dict[str, Any] = {"do_sample": False} if greedy else {"do_sample": True, "temperature": temperature,
                                                                      "top_k": None, "top_p": None}
        out = policy.backbone.generate(
            inputs_embeds=embeds, attention_mask=mask, max_new_tokens=K_MAX, logits_processor=LogitsProcessorList([proc]),
            pad_token_id=pad, eos_token_id=policy.grammar.eos_id, **kwargs,
        )
    tokens = torch.full((out.shape[0], K_MAX), pad, dtype=torch.long, device=out.device)
    tokens[:, : out.shape[1]] = out[:, :K_MAX]
    return tokens
