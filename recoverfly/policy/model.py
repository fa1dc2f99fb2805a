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
import copy
import math
import re
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import torch
from torch import nn
from transformers import AutoModelForCausalLM, LlamaConfig, LlamaForCausalLM, PreTrainedModel, PreTrainedTokenizerBase

from recoverfly.config.policy import LoraConfig, PolicyConfig
from recoverfly.policy.actions import ActionGrammar
from recoverfly.policy.vlm import text_decoder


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


def build_backbone(cfg: PolicyConfig, tokenizer: PreTrainedTokenizerBase, dtype: str = "float32") -> PreTrainedModel:
    """LlamaForCausalLM from cfg sizes, or the local causal LM / VLM at `cfg.backbone.path`
    (stored in `dtype`), its embeddings grown to the tokenizer (`resize_embeddings`)."""
    from recoverfly.policy.device import torch_dtype
    from recoverfly.policy.vlm import backbone_kind, load_vlm

    b = cfg.backbone
    if b.path:
        from recoverfly.errors import CheckpointError

        if backbone_kind(b.path, b.kind) == "vlm":
            lm = load_vlm(b.path, torch_dtype(dtype))
        else:
            try:
                lm = AutoModelForCausalLM.from_pretrained(b.path, local_files_only=True, dtype=torch_dtype(dtype))
            except (OSError, ValueError) as exc:
                raise CheckpointError(f"policy.backbone.path {b.path!r}: cannot load a causal LM ({str(exc).splitlines()[0]})") from None
        resize_embeddings(lm, len(tokenizer))
    else:
        config = LlamaConfig(
            vocab_size=len(tokenizer), hidden_size=b.hidden_size, intermediate_size=b.intermediate_size,
            num_hidden_layers=b.num_layers, num_attention_heads=b.num_heads, num_key_value_heads=b.num_heads,
            max_position_embeddings=b.max_position_embeddings, tie_word_embeddings=False,
            attention_dropout=0.0, pad_token_id=tokenizer.pad_token_id, bos_token_id=tokenizer.bos_token_id,
            eos_token_id=tokenizer.eos_token_id,
        )
        config._attn_implementation = cfg.attn_implementation
        lm = LlamaForCausalLM(config).to(torch_dtype(dtype))
    for config in {id(c): c for c in (lm.config, lm.config.get_text_config())}.values():
        config.pad_token_id = tokenizer.pad_token_id
        config.eos_token_id = tokenizer.eos_token_id
        config.bos_token_id = tokenizer.bos_token_id
    return lm


def resize_embeddings(model: PreTrainedModel, size: int) -> None:
    """Grow the input (and an untied output) embedding to `size` rows; every new row is the mean
    of the existing rows (`policy.action_tokens: add`: a new token starts as the average token)."""
    old = model.get_input_embeddings().weight.shape[0]
    if old >= size:
        return
    model.resize_token_embeddings(size, mean_resizing=False)
    with torch.no_grad():
        tables = {id(m.weight): m.weight for m in (model.get_input_embeddings(), model.get_output_embeddings())
                  if m is not None}
        for weight in tables.values():
            weight[old:] = weight[:old].mean(0, keepdim=True)


class VlaPolicy(nn.Module):
    """Observation (2 views + prompt) -> grammar-constrained action tokens, and a value.

    The visual tokens come from the built-in `VisionEncoder` or, for a VLM backbone, from that
    model's own tower and processor (`image_processor`); `visual_tokens` is the one way in."""

    def __init__(self, cfg: PolicyConfig, tokenizer: PreTrainedTokenizerBase, grammar: ActionGrammar,
                 backbone: PreTrainedModel | None = None, image_processor: Any | None = None,
                 dtype: str = "float32") -> None:
        from recoverfly.policy.vlm import is_vlm_model, vision_tower

        super().__init__()
        self.cfg = cfg
        self.tokenizer = tokenizer
        self.grammar = grammar  # bound to the tokenizer's ids
        self.dtype_name = dtype  # run.dtype: autocast on CUDA (see policy/device.py)
        self.backbone = backbone if backbone is not None else build_backbone(cfg, tokenizer, dtype)
        self.is_vlm = is_vlm_model(self.backbone)
        self.image_processor = image_processor  # a VLM's own (None: resize + normalise, see vlm.py)
        hidden = self.backbone.get_input_embeddings().weight.shape[1]
        if self.is_vlm:
            self.vision = None  # the backbone's own tower reads the views
            if cfg.freeze_vision_tower:
                vision_tower(self.backbone).requires_grad_(False)
        else:
            self.vision = VisionEncoder(cfg.vision.channels, cfg.vision.tokens_per_view, hidden)
        self.value_head = ValueHead(hidden, cfg.value_hidden)
        self.reads_rows = self._reads_rows(cfg.last_layer_rows)  # decode.final_hidden's choice
        self.register_buffer("action_ids", torch.tensor(grammar.token_ids, dtype=torch.long), persistent=False)
        self.register_buffer("position_masks", grammar.position_masks(), persistent=False)
        self.peft_model = None  # PeftModel wrapper while an adapter is active (not a submodule)
        self.lora_cfg: LoraConfig | None = None
        self._vlm_tokens: int | None = None
        self.reference_adapter: str | None = None  # a frozen copy of a continued adapter (`continue_adapter`)
        if cfg.gradient_checkpointing:
            self.backbone.activation_checkpointing_enable({"use_reentrant": False})
            self.train()

    def _reads_rows(self, rows: str) -> bool:
        """`policy.last_layer_rows` for this backbone: `auto` reads the rows where the decoder
        supports it and runs every row elsewhere; `read` on another decoder is one line."""
        if rows == "all":
            return False
        from recoverfly.errors import ConfigError
        from recoverfly.policy.read_rows import unsupported_reason

        reason = unsupported_reason(text_decoder(self.backbone))
        if reason and rows == "read":
            raise ConfigError(f"policy.last_layer_rows: read needs a Llama decoder; this backbone has {reason} "
                              "(auto runs every row there)")
        return reason is None

    def train(self, mode: bool = True) -> "VlaPolicy":
        """As nn.Module.train. With gradient checkpointing every module stays in eval mode (all
        forwards run in eval mode anyway, see decode.py, and the backward's recompute must too)
        except the LM's layers' own `training` flag, which transformers needs on to checkpoint."""
        if not self.cfg.gradient_checkpointing:
            return super().train(mode)
        super().train(False)
        for module in self.backbone.modules():
            if getattr(module, "gradient_checkpointing", False) is True:
                module.training = True
        return self

    # -- pieces the decoder uses ----------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return self.action_ids.device

    @property
    def num_visual_tokens(self) -> int | None:
        """Visual tokens per observation (a VLM's count is known after its first `visual_tokens`)."""
        return self._vlm_tokens if self.is_vlm else 2 * self.cfg.vision.tokens_per_view

    def precision(self) -> contextlib.AbstractContextManager:
        """The forward's autocast (bf16 on CUDA with `run.dtype: bfloat16`, else none)."""
        from recoverfly.policy.device import precision

        return precision(self.device, self.dtype_name)

    def visual_tokens(self, pixels: torch.Tensor) -> torch.Tensor:
        """THE vision path: float[B, 2, 3, H, W] in [0, 1] (front, down) -> the LM's visual tokens
        [B, V, hidden]: the built-in encoder's, or a VLM's own tower + projector's."""
        if self.vision is not None:
            return self.vision(pixels)
        from recoverfly.policy.vlm import image_features

        tokens = image_features(self.backbone, self.image_processor, pixels)
        self._vlm_tokens = int(tokens.shape[1])
        return tokens

    def vision_parameters(self) -> list[nn.Parameter]:
        """The parameters of the vision path (a VLM's: everything outside its language model and head)."""
        if self.vision is not None:
            return list(self.vision.parameters())
        from recoverfly.policy.vlm import language_model_prefix

        lm = language_model_prefix(self.backbone) + "."
        head = {id(p) for p in self.backbone.get_output_embeddings().parameters()}
        return [p for n, p in self.backbone.named_parameters() if not n.startswith(lm) and id(p) not in head]

    @property
    def vision_frozen(self) -> bool:
        """No vision parameter trains (the LoRA RL setting): an observation's visual tokens then
        stay the same through an update, so they can be computed once and reused."""
        return not any(p.requires_grad for p in self.vision_parameters())

    def decoder(self) -> nn.Module:
        return text_decoder(self.backbone)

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
        """The frozen reference policy: the adapter disabled (the pre-LoRA weights), or, for a
        continued adapter, its frozen copy taken at the start (`continue_adapter`)."""
        if self.peft_model is None:
            yield
            return
        if self.reference_adapter is None:
            with self.peft_model.disable_adapter():
                yield
            return
        trainable = [p for p in self.parameters() if p.requires_grad]
        self.peft_model.base_model.set_adapter(self.reference_adapter)
        try:
            yield
        finally:
            self.peft_model.base_model.set_adapter("default")
            for name, p in self.named_parameters():  # set_adapter flips requires_grad: restore it
                p.requires_grad_(False)
            for p in trainable:
                p.requires_grad_(True)

    def adapter_parameters(self) -> list[nn.Parameter]:
        return [p for n, p in self.backbone.named_parameters() if "lora_" in n]

    def base_parameters(self) -> list[nn.Parameter]:
        return [p for n, p in self.named_parameters() if "lora_" not in n and not n.startswith("value_head.")]

    def set_full_finetune(self) -> None:
        """Every weight trains (ppo.finetune=full), except a VLM's frozen vision tower."""
        from recoverfly.policy.vlm import vision_tower

        self.requires_grad_(True)
        if self.is_vlm and self.cfg.freeze_vision_tower:
            vision_tower(self.backbone).requires_grad_(False)


def _linear_layers(model: nn.Module, vlm: bool) -> dict[str, str]:
    """{full name: leaf name} of the linear layers LoRA may adapt: the language model's only
    (a VLM's vision tower and projector stay out), the output head excluded."""
    from transformers.pytorch_utils import Conv1D

    from recoverfly.policy.vlm import language_model_prefix

    base = language_model_prefix(model) if vlm else ""
    root = model.get_submodule(base) if vlm else model
    out = {}
    for name, module in root.named_modules():
        if name and isinstance(module, (nn.Linear, Conv1D)) and module is not model.get_output_embeddings():
            out[f"{base}.{name}" if base else name] = name.rsplit(".", 1)[-1]
    return out


def lora_targets(model: nn.Module, lora_cfg: LoraConfig, vlm: bool) -> list[str] | str:
    """peft `target_modules` for `policy.lora.target_modules` on this backbone.

    Names of the language model's linear layers; `all-linear` is all of them. When the
    default (Llama) names match none, peft's defaults for the architecture are used (GPT-2:
    c_attn); other names that match none are a one-line ConfigError. A causal LM gets the
    names themselves; a VLM the full names of its language model's layers (never its tower's), in
    the blocks of `policy.lora.layers` only."""
    from peft.utils.constants import TRANSFORMERS_MODELS_TO_LORA_TARGET_MODULES_MAPPING as PEFT_DEFAULTS

    from recoverfly.errors import ConfigError

    layers = _linear_layers(model, vlm)
    leaves = sorted(set(layers.values()))
    model_type = model.config.get_text_config().model_type
    if lora_cfg.target_modules == "all-linear":
        names = leaves
    else:
        names = [n for n in lora_cfg.target_modules if n in leaves]
        default = tuple(lora_cfg.target_modules) == LoraConfig.model_fields["target_modules"].default
        unknown = [n for n in lora_cfg.target_modules if n not in leaves]
        if unknown and names and not default:  # a typo among real names would silently train less
            raise ConfigError(f"policy.lora.target_modules: {', '.join(unknown)} match no linear layer of the "
                              f"{model_type} language model; its linear layers: {', '.join(leaves)}")
        if not names and default:
            names = [n for n in PEFT_DEFAULTS.get(model_type, ()) if n in leaves]
        if not names:
            raise ConfigError(f"policy.lora.target_modules {list(lora_cfg.target_modules)} match no linear layer of the "
                              f"{model_type} language model; its linear layers: {', '.join(leaves)}")
        if not vlm and names == [n for n in lora_cfg.target_modules]:
            return list(lora_cfg.target_modules)
    if not vlm:
        return names
    full = [n for n, leaf in layers.items() if leaf in names]
    adapted = adapted_layers(model, lora_cfg)
    if adapted is None:
        return full
    # full names match directly, and peft applies layers_to_transform to suffix matches only
    full = [n for n in full if (m := re.search(r"\.layers\.(\d+)\.", f".{n}")) and int(m[1]) in adapted]
    if not full:
        raise ConfigError("policy.lora.layers: no adapted linear layer of this VLM's language model sits in a "
                          "numbered `layers.N` block; leave it unset (every layer)")
    return full


def adapted_layers(model: nn.Module, lora_cfg: LoraConfig) -> list[int] | None:
    """peft `layers_to_transform` for `policy.lora.layers`: the indices of the language model's
    last N decoder layers (None: every layer). More layers than the model has is one line."""
    if lora_cfg.layers is None:
        return None
    from recoverfly.errors import ConfigError

    count = model.config.get_text_config().num_hidden_layers
    if lora_cfg.layers > count:
        raise ConfigError(f"policy.lora.layers is {lora_cfg.layers}, but the language model has {count} decoder layers")
    return list(range(count - lora_cfg.layers, count))


def enable_lora(policy: VlaPolicy, lora_cfg: LoraConfig) -> VlaPolicy:
    """Wrap the backbone with a fresh zero-init LoRA; freeze everything but adapter + value head."""
    from peft import LoraConfig as PeftLoraConfig
    from peft import get_peft_model

    if policy.has_adapter:
        raise ValueError("the policy already has an adapter; merge_lora(policy) first")
    peft_cfg = PeftLoraConfig(
        r=lora_cfg.r, lora_alpha=lora_cfg.alpha, lora_dropout=lora_cfg.dropout,
        target_modules=lora_targets(policy.backbone, lora_cfg, policy.is_vlm), bias="none", init_lora_weights=True,
        layers_to_transform=adapted_layers(policy.backbone, lora_cfg),
    )
    policy.peft_model = get_peft_model(policy.backbone, peft_cfg)  # injects layers into policy.backbone in place
    policy.lora_cfg = lora_cfg
    policy.to(policy.device)
    for name, p in policy.named_parameters():
        p.requires_grad_("lora_" in name or name.startswith("value_head."))
    return policy


def continue_adapter(policy: VlaPolicy) -> VlaPolicy:
    """`ppo.adapter: continue`: keep training the policy's own adapter (the paper, App. A.2), with
    a frozen copy of it, taken now, as the reference (`reference_mode`): the KL starts at 0."""
    if not policy.has_adapter:
        raise ValueError("continue_adapter needs a policy with an adapter")
    name = "reference"
    if policy.reference_adapter is None:
        policy.peft_model.add_adapter(name, copy.deepcopy(policy.peft_model.peft_config["default"]))
        policy.peft_model.base_model.set_adapter("default")
        policy.reference_adapter = name
    with torch.no_grad():
        weights = dict(policy.backbone.named_parameters())
        for key, p in weights.items():
            if ".reference." in key or key.endswith(".reference"):
                p.copy_(weights[key.replace(".reference", ".default")])
    policy.to(policy.device)
    for key, p in policy.named_parameters():
        p.requires_grad_(("lora_" in key and ".reference" not in key) or key.startswith("value_head."))
    return policy


def merge_lora(policy: VlaPolicy) -> VlaPolicy:
    """Fold the adapter into the base weights; the merged policy becomes the new reference.

    Parameters keep their requires_grad (base frozen): call `policy.requires_grad_(True)` for
    full fine-tuning. (Torch's CPU conv picks its kernel by requires_grad, so flipping it can
    move outputs by ~1e-6; keeping it makes merged == adapted-then-fresh-LoRA bit-exact.)
    """
    if policy.peft_model is None:
        return policy
    if policy.reference_adapter is not None:
        policy.peft_model.delete_adapter(policy.reference_adapter)
        policy.reference_adapter = None
    policy.backbone = policy.peft_model.merge_and_unload()
    policy.peft_model = None
    policy.lora_cfg = None
    return policy


def build_policy(cfg: Any, texts: Iterable[str], seed: int | None = None) -> VlaPolicy:
    """A fresh policy for a run: grammar from cfg.sim.actions, tokenizer from the prompt corpus
    (or the tokenizer saved with cfg.policy.backbone.path, when it has one), weights from `seed`.

    `policy.action_tokens: add` gives the tokenizer the grammar's tokens (the embedding grows,
    `resize_embeddings`); `reuse_tail` leaves it as it is and binds the grammar to its tail."""
    from recoverfly.policy.tokenizer import bind_grammar, build_tokenizer, load_tokenizer
    from recoverfly.policy.vlm import backbone_kind, load_image_processor

    grammar = ActionGrammar(cfg.sim.actions)
    mode = cfg.policy.action_tokens
    path = cfg.policy.backbone.path
    kind = backbone_kind(path, cfg.policy.backbone.kind)
    adding = grammar if mode == "add" else None
    if path and any((Path(path) / f).is_file() for f in ("tokenizer.json", "tokenizer_config.json")):
        tokenizer = load_tokenizer(path, adding)
    else:
        tokenizer = build_tokenizer(texts, adding, cfg.policy.backbone.vocab_size)
    bound = bind_grammar(grammar, tokenizer, mode)
    processor = load_image_processor(path) if kind == "vlm" else None
    dtype = getattr(getattr(cfg, "run", None), "dtype", "float32")
    with torch.random.fork_rng(devices=[]):
        if seed is not None:
            torch.manual_seed(seed)
        return VlaPolicy(cfg.policy, tokenizer, bound, image_processor=processor, dtype=dtype)
