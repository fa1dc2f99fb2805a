"""VlaPolicy: a small vision encoder + a Hugging Face causal LM (+ peft LoRA) + a value head.

Layout (Prismatic/OpenVLA): `[visual tokens front][visual tokens down][BOS prompt "Action:"]`
then the action tokens. Visual tokens enter the LM as `inputs_embeds` before the text. Only
the two RGB views and the prompt are inputs; the privileged pose is never used.

LoRA (PPO.md "LoRA trap"): `enable_lora` wraps the backbone with a FRESH adapter whose B is
zero (peft's default init) and trains only the adapter and the value head. No
`modules_to_save`, so "adapter disabled" (`reference_mode()`) is exactly the pre-LoRA policy.

Value head: an MLP on the final (normed) hidden state of the last prompt token. With
`cfg.policy.value_detach` (default) its input is detached, so the value loss never moves the
backbone or the vision encoder; the value head then has its own parameters only.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import torch
from torch import nn
from transformers import AutoModelForCausalLM, LlamaConfig, LlamaForCausalLM, PreTrainedModel, PreTrainedTokenizerBase

from recoverfly.config.policy import LoraConfig, PolicyConfig
from recoverfly.policy.actions import ActionGrammar


def _grid(tokens: int) -> tuple[int, int]:
    """rows x cols = tokens, as square as possible (4 -> 2x2, 2 -> 1x2, 16 -> 4x4)."""
    rows = max(r for r in range(1, int(math.isqrt(tokens)) + 1) if tokens % r == 0)
    return rows, tokens // rows


class VisionEncoder(nn.Module):
    """Conv net shared by both views + an MLP projector: one view -> `tokens` LM embeddings."""

    def __init__(self, channels: int, tokens: int, hidden_size: int) -> None:
        super().__init__()
        c = channels
        self.grid = _grid(tokens)
        # a 4x4 patchify stem (ViT-style) keeps the per-image cost low on a CPU, then two stride-2 convs
        self.convs = nn.Sequential(
            nn.Conv2d(3, c, 4, stride=4), nn.GroupNorm(1, c), nn.GELU(),
            nn.Conv2d(c, c, 3, stride=2, padding=1), nn.GroupNorm(1, c), nn.GELU(),
            nn.Conv2d(c, 2 * c, 3, stride=2, padding=1), nn.GELU(),
            nn.AdaptiveAvgPool2d(self.grid),
        )
        self.projector = nn.Sequential(nn.Linear(2 * c, hidden_size), nn.GELU(), nn.Linear(hidden_size, hidden_size))
        # which view and which cell a token comes from (the LM's positions only give order)
        self.slot = nn.Parameter(torch.zeros(2, tokens, hidden_size))
        nn.init.normal_(self.slot, std=0.02)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        """float[B, 2, 3, H, W] in [0, 1] -> [B, 2 * tokens, hidden]."""
        b, v = pixels.shape[:2]
        x = (pixels.flatten(0, 1) - 0.5) / 0.25
        feats = self.convs(x).flatten(2).transpose(1, 2)  # [B*2, tokens, 2c]
        emb = self.projector(feats).view(b, v, -1, self.slot.shape[-1]) + self.slot[:v]
        return emb.flatten(1, 2)


class ValueHead(nn.Module):
    def __init__(self, hidden_size: int, value_hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(hidden_size, value_hidden), nn.GELU(), nn.Linear(value_hidden, 1))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.net(h).squeeze(-1)


def build_backbone(cfg: PolicyConfig, tokenizer: PreTrainedTokenizerBase) -> PreTrainedModel:
    """LlamaForCausalLM from cfg sizes, or a local AutoModelForCausalLM resized to the tokenizer."""
    b = cfg.backbone
    if b.path:
        from recoverfly.errors import CheckpointError

        try:
            lm = AutoModelForCausalLM.from_pretrained(b.path, local_files_only=True, dtype=torch.float32)
        except (OSError, ValueError) as exc:
            raise CheckpointError(f"policy.backbone.path {b.path!r}: cannot load a causal LM ({str(exc).splitlines()[0]})") from None
        if lm.get_input_embeddings().weight.shape[0] < len(tokenizer):
            lm.resize_token_embeddings(len(tokenizer), mean_resizing=False)
    else:
        config = LlamaConfig(
            vocab_size=len(tokenizer), hidden_size=b.hidden_size, intermediate_size=b.intermediate_size,
            num_hidden_layers=b.num_layers, num_attention_heads=b.num_heads, num_key_value_heads=b.num_heads,
            max_position_embeddings=b.max_position_embeddings, tie_word_embeddings=False,
            attention_dropout=0.0, pad_token_id=tokenizer.pad_token_id, bos_token_id=tokenizer.bos_token_id,
            eos_token_id=tokenizer.eos_token_id,
        )
        config._attn_implementation = cfg.attn_implementation
        lm = LlamaForCausalLM(config)
    lm.config.pad_token_id = tokenizer.pad_token_id
    lm.config.eos_token_id = tokenizer.eos_token_id
    lm.config.bos_token_id = tokenizer.bos_token_id
    return lm


class VlaPolicy(nn.Module):
    """Observation (2 views + prompt) -> grammar-constrained action tokens, and a value."""

    def __init__(self, cfg: PolicyConfig, tokenizer: PreTrainedTokenizerBase, grammar: ActionGrammar,
                 backbone: PreTrainedModel | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.tokenizer = tokenizer
        self.grammar = grammar  # bound to the tokenizer's ids
        self.backbone = backbone if backbone is not None else build_backbone(cfg, tokenizer)
        hidden = self.backbone.get_input_embeddings().weight.shape[1]
        self.vision = VisionEncoder(cfg.vision.channels, cfg.vision.tokens_per_view, hidden)
        self.value_head = ValueHead(hidden, cfg.value_hidden)
        self.register_buffer("action_ids", torch.tensor(grammar.token_ids, dtype=torch.long), persistent=False)
        self.register_buffer("position_masks", grammar.position_masks(), persistent=False)
        self.peft_model = None  # PeftModel wrapper while an adapter is active (not a submodule)
        self.lora_cfg: LoraConfig | None = None

    # -- pieces the decoder uses ----------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return self.action_ids.device

    @property
    def num_visual_tokens(self) -> int:
        return 2 * self.cfg.vision.tokens_per_view

    def visual_tokens(self, pixels: torch.Tensor) -> torch.Tensor:
        """THE vision path: float[B, 2, 3, H, W] in [0, 1] -> the LM's visual tokens [B, V, hidden]."""
        return self.vision(pixels)

    @property
    def vision_frozen(self) -> bool:
        """No vision parameter trains (the LoRA RL setting): an observation's visual tokens then
        stay the same through an update, so they can be computed once and reused."""
        return not any(p.requires_grad for p in self.vision.parameters())

    def decoder(self) -> nn.Module:
        return self.backbone.get_decoder()

    def embed_tokens(self, ids: torch.Tensor) -> torch.Tensor:
        return self.backbone.get_input_embeddings()(ids)

    def action_logits(self, hidden: torch.Tensor) -> torch.Tensor:
        """Final hidden states [..., H] -> fp32 logits over the action vocabulary [..., A]."""
        logits = self.backbone.get_output_embeddings()(hidden)
        return logits.float().index_select(-1, self.action_ids)

    def value(self, hidden_last: torch.Tensor) -> torch.Tensor:
        h = hidden_last.detach() if self.cfg.value_detach else hidden_last
        return self.value_head(h.float())

    # -- adapter ------------------------------------------------------------------------
    @property
    def has_adapter(self) -> bool:
        return self.peft_model is not None

    @contextlib.contextmanager
    def reference_mode(self) -> Iterator[None]:
        """The adapter disabled: the frozen reference policy (the pre-LoRA weights)."""
        if self.peft_model is None:
            yield
            return
        with self.peft_model.disable_adapter():
            yield

    def adapter_parameters(self) -> list[nn.Parameter]:
        return [p for n, p in self.backbone.named_parameters() if "lora_" in n]

    def base_parameters(self) -> list[nn.Parameter]:
        return [p for n, p in self.named_parameters() if "lora_" not in n and not n.startswith("value_head.")]


def enable_lora(policy: VlaPolicy, lora_cfg: LoraConfig) -> VlaPolicy:
    """Wrap the backbone with a fresh zero-init LoRA; freeze everything but adapter + value head."""
    from peft import LoraConfig as PeftLoraConfig
    from peft import get_peft_model

    if policy.has_adapter:
        raise ValueError("the policy already has an adapter; merge_lora(policy) first")
    peft_cfg = PeftLoraConfig(
        r=lora_cfg.r, lora_alpha=lora_cfg.alpha, lora_dropout=lora_cfg.dropout,
        target_modules=list(lora_cfg.target_modules), bias="none", init_lora_weights=True,
    )
    policy.peft_model = get_peft_model(policy.backbone, peft_cfg)  # injects layers into policy.backbone in place
    policy.lora_cfg = lora_cfg
    policy.to(policy.device)
    for name, p in policy.named_parameters():
        p.requires_grad_("lora_" in name or name.startswith("value_head."))
    return policy


def merge_lora(policy: VlaPolicy) -> VlaPolicy:
    """Fold the adapter into the base weights; the merged policy becomes the new reference.

    Parameters keep their requires_grad (base frozen): call `policy.requires_grad_(True)` for
    full fine-tuning. (Torch's CPU conv picks its kernel by requires_grad, so flipping it can
    move outputs by ~1e-6; keeping it makes merged == adapted-then-fresh-LoRA bit-exact.)
    """
    if policy.peft_model is None:
        return policy
    policy.backbone = policy.peft_model.merge_and_unload()
    policy.peft_model = None
    policy.lora_cfg = None
    return policy


def build_policy(cfg: Any, texts: Iterable[str], seed: int | None = None) -> VlaPolicy:
    """A fresh policy for a run: grammar from cfg.sim.actions, tokenizer from the prompt corpus
    (or the tokenizer saved with cfg.policy.backbone.path, when it has one), weights from `seed`."""
    from recoverfly.policy.tokenizer import bind_grammar, build_tokenizer, load_tokenizer

    grammar = ActionGrammar(cfg.sim.actions)
    path = cfg.policy.backbone.path
    if path and any((Path(path) / f).is_file() for f in ("tokenizer.json", "tokenizer_config.json")):
        tokenizer = load_tokenizer(path, grammar)
    else:
        tokenizer = build_tokenizer(texts, grammar, cfg.policy.backbone.vocab_size)
    with torch.random.fork_rng(devices=[]):
        if seed is not None:
            torch.manual_seed(seed)
        return VlaPolicy(cfg.policy, tokenizer, bind_grammar(grammar, tokenizer))
