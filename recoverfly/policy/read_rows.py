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
at rounding level (`default` reads the rows with `auto`; the code default and
`earlier_semantics` keep `all`, the numerics their results were made with). With gradient
checkpointing the last layer is recomputed in backward as the others are. Supported for Llama
decoders (`LlamaModel`: the built-in backbone, and the text model of a Llama-based VLM such as
LLaVA): the model's `rotary_emb`, `norm` and `layers`,
each with `self_attn.{q,k,v,o}_proj`, `input_layernorm`, `post_attention_layernorm` and
`mlp`; the mask is the one the model itself builds (`create_causal_mask`), cut to the rows
read. Another family needs its own attention checked first (Qwen3's head norms, Mistral's
sliding window), so it is refused in one line.
"""

from __future__ import annotations

import sys

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint
from transformers.masking_utils import create_causal_mask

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
                      read: int, cache=None, first: int = 0) -> torch.Tensor:
    """The final (normed) hidden states of the last `read` positions, [B, read, hidden], as
    `decoder(...).last_hidden_state[:, -read:]` (with `cache`, filled as that call fills it).
    `first`: `embeds` are the hidden states entering that layer (`layers_forward` of the layers
    below, computed before: `policy/prefix_cache.py`)."""
    causal, position_embeddings = _layer_inputs(decoder, embeds, mask, position_ids, cache)
    hidden = _run(decoder.layers[first:-1], embeds, causal, position_embeddings, position_ids, cache)
    last = decoder.layers[-1]
    if getattr(last, "gradient_checkpointing", False) and last.training and torch.is_grad_enabled():
        rows = checkpoint(_last_layer, last, hidden, causal, position_embeddings, read, cache, use_reentrant=False)
    else:
        rows = _last_layer(last, hidden, causal, position_embeddings, read, cache)
    return decoder.norm(rows)


def layers_forward(decoder: nn.Module, embeds: torch.Tensor, mask: torch.Tensor, position_ids: torch.Tensor,
                   stop: int) -> torch.Tensor:
    """The hidden states leaving decoder layer `stop - 1` (entering layer `stop`), [B, L, hidden]."""
    causal, position_embeddings = _layer_inputs(decoder, embeds, mask, position_ids, None)
    return _run(decoder.layers[:stop], embeds, causal, position_embeddings, position_ids, None)


def _layer_inputs(decoder: nn.Module, hidden: torch.Tensor, mask: torch.Tensor, position_ids: torch.Tensor, cache):
    """The model's own causal mask (`create_causal_mask`) and rotary embeddings for a forward."""
    causal = create_causal_mask(decoder.config, hidden, mask, cache, position_ids)
    return causal, decoder.rotary_emb(hidden, position_ids=position_ids)


def _run(layers, hidden: torch.Tensor, causal, position_embeddings, position_ids: torch.Tensor, cache) -> torch.Tensor:
    for layer in layers:
        hidden = layer(hidden, attention_mask=causal, position_embeddings=position_embeddings,
                       position_ids=position_ids, cache=cache, use_cache=cache is not None)
    return hidden


def _last_layer(layer: nn.Module, hidden: torch.Tensor, causal: torch.Tensor | None, position_embeddings,
                read: int, cache) -> torch.Tensor:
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
    q, k = _rotated(module, q, cos[:, -read:], sin[:, -read:]), _rotated(module, k, cos, sin)
    if cache is not None:
        k, v = cache.update(k, v, attn.layer_idx)
    if causal is None:  # sdpa without padding, left to `is_causal`: a cut query block needs the mask
        causal = torch.ones(k.shape[2], k.shape[2], dtype=torch.bool, device=k.device).tril()[None, None]
    attention = module.ALL_ATTENTION_FUNCTIONS.get_interface(attn.config._attn_implementation,
                                                             module.eager_attention_forward)  # as the layer picks it
    out, _ = attention(attn, q, k, v, causal[:, :, -read:], dropout=0.0, scaling=attn.scaling)
    out = attn.o_proj(out.reshape(batch, read, -1).contiguous())
    rows = hidden[:, -read:] + out
    return rows + layer.mlp(layer.post_attention_layernorm(rows))


def _rotated(module, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """One tensor's rotary embedding, as the family's `apply_rotary_pos_emb` computes it (which
    takes queries and keys of one length: called with the keys twice, it rotates them twice)."""
    return x * cos.unsqueeze(1) + module.rotate_half(x) * sin.unsqueeze(1)
