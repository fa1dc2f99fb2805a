"""The last decoder layer at the rows that are read (`policy.last_layer_rows: read`).

The policy reads the final hidden state of a few positions only: the last prompt token after a
prefill, the four decision positions in a teacher-forced pass (PPO update, reference, BC).
Every layer but the last has to run at every position, since the keys and values of all of
them feed the rows read. The last layer's keys and values still cover every position (they
fill a prefill's KV cache), but its queries, attention output, o-projection and MLP are needed
at the rows read only. On `default` (2 layers, ~36 positions) this cuts the FLOPs of a PPO
update from 243 to 152 MFLOP per transition (issue 12).

The same mathematics, not the same bits: the gradients of the last layer's weights sum over
the rows read only, and the batched kernels see other shapes, so results differ from `all`'s
at rounding level. Hence `all` stays the default, the numerics every published result was
made with. Supported for Llama decoders (`LlamaModel`: the built-in backbone, and the text
model of a Llama-based VLM such as LLaVA): the model's `rotary_emb`, `norm` and `layers`,
each with `self_attn.{q,k,v,o}_proj`, `input_layernorm`, `post_attention_layernorm` and
`mlp`; the mask is the one the model itself builds (`create_causal_mask`), cut to the rows
read. Another family needs its own attention checked first (Qwen3's head norms, Mistral's
sliding window), so it is refused in one line.
"""

from __future__ import annotations

import inspect
import sys

import torch
from torch import nn

SUPPORTED_ATTENTION = ("LlamaAttention",)
ATTENTION_IMPLEMENTATIONS = ("sdpa", "eager")


def unsupported_reason(decoder: nn.Module) -> str | None:
    """Why `read_rows_forward` cannot run this decoder, or None when it can."""
    layers = getattr(decoder, "layers", None)
    if not layers or not all(hasattr(decoder, name) for name in ("rotary_emb", "norm", "config")):
        return f"a {type(decoder).__name__} (no layers, rotary_emb and norm)"
    attention = type(getattr(layers[-1], "self_attn", None)).__name__
    if attention not in SUPPORTED_ATTENTION:
        return f"{attention} layers (supported: {', '.join(SUPPORTED_ATTENTION)})"
    config = decoder.config
    impl = getattr(config, "_attn_implementation", None)
    if impl not in ATTENTION_IMPLEMENTATIONS:
        return f"the {impl!r} attention implementation (supported: {', '.join(ATTENTION_IMPLEMENTATIONS)})"
    return None


def read_rows_forward(decoder: nn.Module, embeds: torch.Tensor, mask: torch.Tensor, position_ids: torch.Tensor,
                      read: int, cache=None) -> torch.Tensor:
    """The final (normed) hidden states of the last `read` positions, [B, read, hidden], as
    `decoder(...).last_hidden_state[:, -read:]` (with `cache`, filled as that call fills it)."""
    from transformers.masking_utils import create_causal_mask

    causal = create_causal_mask(decoder.config, embeds, mask, cache, position_ids)  # the model's own mask
    position_embeddings = decoder.rotary_emb(embeds, position_ids=position_ids)
    cache_kwargs = {_cache_keyword(decoder.layers[0]): cache, "use_cache": cache is not None}
    hidden = embeds
    for layer in decoder.layers[:-1]:
        hidden = layer(hidden, attention_mask=causal, position_embeddings=position_embeddings,
                       position_ids=position_ids, **cache_kwargs)
    hidden = _last_layer(decoder.layers[-1], hidden, causal, mask, position_embeddings, read, cache,
                         decoder.config._attn_implementation)
    return decoder.norm(hidden)


def _cache_keyword(layer: nn.Module) -> str:
    """The layers' name for the KV cache (`cache` in transformers 5, `past_key_values` before)."""
    return "cache" if "cache" in inspect.signature(type(layer).forward).parameters else "past_key_values"


def _last_layer(layer: nn.Module, hidden: torch.Tensor, causal, mask: torch.Tensor, position_embeddings,
                read: int, cache, implementation: str) -> torch.Tensor:
    """The decoder layer's forward (pre-norm attention, then pre-norm MLP, each with its
    residual) with queries, o-projection and MLP at the last `read` rows only."""
    attn = layer.self_attn
    module = sys.modules[type(attn).__module__]  # the model family's own rotary and attention functions
    batch, length, _ = hidden.shape
    x = layer.input_layernorm(hidden)
    q = attn.q_proj(x[:, -read:]).view(batch, read, -1, attn.head_dim).transpose(1, 2)
    k = attn.k_proj(x).view(batch, length, -1, attn.head_dim).transpose(1, 2)
    v = attn.v_proj(x).view(batch, length, -1, attn.head_dim).transpose(1, 2)
    cos, sin = position_embeddings
    q, _ = module.apply_rotary_pos_emb(q, q, cos[:, -read:], sin[:, -read:])
    _, k = module.apply_rotary_pos_emb(k, k, cos, sin)
    if cache is not None:
        k, v = cache.update(k, v, attn.layer_idx)
    rows_mask = causal[:, :, -read:] if causal is not None else _causal_rows(mask, read, k.shape[2])
    if implementation == "eager" and rows_mask.dtype == torch.bool:
        rows_mask = torch.zeros(rows_mask.shape, dtype=q.dtype, device=q.device).masked_fill(
            ~rows_mask, torch.finfo(q.dtype).min)
    attention = module.eager_attention_forward if implementation == "eager" else \
        module.ALL_ATTENTION_FUNCTIONS[implementation]
    out, _ = attention(attn, q, k, v, rows_mask, dropout=0.0, scaling=attn.scaling)
    out = attn.o_proj(out.reshape(batch, read, -1).contiguous())
    rows = hidden[:, -read:] + out
    return rows + layer.mlp(layer.post_attention_layernorm(rows))


def _causal_rows(mask: torch.Tensor, read: int, kv_length: int) -> torch.Tensor:
    """The causal mask of the last `read` queries over `kv_length` keys, [B, 1, read, kv], where
    the model left it to `is_causal` (no padding): a cut query block needs it explicit."""
    keys = torch.arange(kv_length, device=mask.device)
    queries = torch.arange(kv_length - read, kv_length, device=mask.device)
    allowed = keys[None, :] <= queries[:, None]
    return (allowed[None] & mask[:, -kv_length:].bool()[:, None, :])[:, None]
