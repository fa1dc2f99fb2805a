"""Config of the textual VLA policy and of behaviour cloning."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from recoverfly.config.base import Section


class BackboneConfig(Section):
    """A Llama-family causal LM built from config, or a local causal LM / vision-language model at `path`."""

    path: str | None = Field(None, description="local Hugging Face model directory to load (no hub download)")
    kind: Literal["auto", "causal_lm", "vlm"] = Field(
        "auto", description="what `path` holds: causal_lm (AutoModelForCausalLM, behind the built-in vision encoder), "
                            "vlm (AutoModelForImageTextToText: its own vision tower and processor), auto: from its config")
    hidden_size: int = Field(128, ge=8)
    num_layers: int = Field(2, ge=1)
    num_heads: int = Field(4, ge=1)
    intermediate_size: int = Field(256, ge=8)
    max_position_embeddings: int = Field(256, ge=16)
    vocab_size: int = Field(512, ge=64, description="text vocabulary of the local tokenizer")

    @model_validator(mode="after")
    def _heads_divide_hidden(self) -> "BackboneConfig":
        # Checked here, not deep in transformers: a built backbone needs whole heads.
        if self.path is None and self.hidden_size % self.num_heads:
            raise ValueError(f"policy.backbone.num_heads ({self.num_heads}) must divide "
                             f"policy.backbone.hidden_size ({self.hidden_size})")
        return self


class VisionConfig(Section):
    """Small patch/conv encoder + projector: a few visual tokens per view (built-in encoder only)."""

    channels: int = Field(32, ge=4)
    tokens_per_view: int = Field(4, ge=1)


class LoraConfig(Section):
    r: int = Field(8, ge=1)
    alpha: int = Field(16, ge=1)
    dropout: float = Field(0.0, ge=0, lt=1)
    target_modules: tuple[str, ...] | Literal["all-linear"] = Field(
        ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"),
        description="names of the language model's linear layers to adapt, or all-linear; when the default names "
                    "match none (e.g. GPT-2), peft's defaults for the architecture are used")
    layers: int | None = Field(
        None, ge=1, description="adapt the language model's last N decoder layers only (peft `layers_to_transform`); "
                                "the frozen layers below are then computed once per rollout in a PPO update "
                                "(`ppo.prefix_cache`); None: every layer")


class PolicyConfig(Section):
    """The textual VLA: visual tokens + prompt -> grammar-constrained action tokens, + a value head."""

    backbone: BackboneConfig = BackboneConfig()
    vision: VisionConfig = VisionConfig()
    lora: LoraConfig = LoraConfig()
    value_hidden: int = Field(64, ge=1)
    value_detach: bool = Field(
        True, description="value head reads a detached hidden state, so the value loss never moves the policy"
    )
    attn_implementation: Literal["sdpa", "eager"] = Field("sdpa", description="attention kernel of a built backbone")
    action_tokens: Literal["add", "reuse_tail"] = Field(
        "add", description="add: new tokens, embedding rows initialised to the mean of the existing ones; "
                           "reuse_tail: the tokenizer's last ordinary tokens become the action tokens (OpenVLA)")
    freeze_vision_tower: bool = Field(True, description="a VLM backbone's vision tower stays frozen (its projector trains)")
    gradient_checkpointing: bool = Field(False, description="recompute the LM's activations in backward (big backbones)")
    last_layer_rows: Literal["all", "read", "auto"] = Field(
        "all", description="read: the last decoder layer's queries, attention, o-projection and MLP only at the positions "
                           "the policy reads (-38% FLOPs of a default PPO update; Llama decoders); auto: read where the "
                           "decoder supports it, all elsewhere. The same mathematics in other rounding (in no hash)")


class BCConfig(Section):
    """Behaviour cloning on the expert's per-step commands (`recoverfly pretrain`)."""

    train: Literal["full", "lora"] = "full"
    epochs: int = Field(2, ge=1)
    batch_size: int = Field(32, ge=1)
    lr: float = Field(1e-3, gt=0)
    weight_decay: float = Field(0.01, ge=0)
    warmup_steps: int = Field(10, ge=0)
    schedule_decay: float = Field(0.01, ge=0, le=1, description="final LR as a share of the peak")
    grad_clip: float = Field(1.0, gt=0)
    val_fraction: float = Field(0.05, ge=0, lt=1)
    max_episodes: int | None = Field(None, ge=1, description="cap on training episodes used")
    augment: bool = Field(False, description="add perturbed states with the expert's recovery command")
    augment_fraction: float = Field(0.3, ge=0, le=1)
