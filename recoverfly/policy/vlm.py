"""Vision-language backbones: a local Hugging Face image-text-to-text model reads the two views itself.

With `policy.backbone.kind: vlm` (or `auto` and a VLM config at `policy.backbone.path`), the
model's own vision tower and image processor replace the built-in encoder: the front and down
views go through the saved image processor (uint8 RGB, as the model was trained on) and the
model's `get_image_features` (tower + projector, the features its own forward would splice in
at its image tokens). Those features are the visual tokens of the policy's usual layout
`[front][down][BOS prompt Action:][actions]` (Prismatic/OpenVLA: images before the text), so
the decoder, the one log-prob function and `generate()` see a plain language model with
`inputs_embeds` and work unchanged.

Which parts are which (LoRA on the language model only, the tower frozen by default, as
TRL/LeRobot/OpenVLA adapt these models) is found from module names, see `vision_tower`.
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from recoverfly.errors import CheckpointError

# LLaVA/PaliGemma, Idefics3/SmolVLM, Qwen2-VL, other, OpenVLA/Prismatic
TOWER_NAMES = ("vision_tower", "vision_model", "visual", "vision_encoder", "vision_backbone")


def text_decoder(model: nn.Module) -> nn.Module:
    """The base language model (hidden states out, no head): `get_decoder()` down to the model
    that is its own decoder (OpenVLA's `language_model` is a whole causal LM, LLaVA's is not)."""
    decoder = model.get_decoder()
    while hasattr(decoder, "get_decoder") and decoder.get_decoder() is not decoder:
        decoder = decoder.get_decoder()
    return decoder


def is_vlm_config(config: Any) -> bool:
    """Whether a transformers config belongs to an image-text-to-text (vision-to-seq) model."""
    from transformers.models.auto.modeling_auto import MODEL_FOR_IMAGE_TEXT_TO_TEXT_MAPPING_NAMES

    return getattr(config, "model_type", None) in MODEL_FOR_IMAGE_TEXT_TO_TEXT_MAPPING_NAMES


def is_vlm_model(model: nn.Module) -> bool:
    """Whether a loaded backbone carries its own vision tower."""
    try:
        vision_tower(model)
    except CheckpointError:
        return False
    return True


def backbone_kind(path: str | None, kind: str) -> str:
    """`causal_lm` or `vlm`: the configured kind, or (`auto`) what the config saved at `path` is."""
    if kind == "vlm" and not path:
        from recoverfly.errors import ConfigError

        raise ConfigError("policy.backbone.kind = vlm needs policy.backbone.path (a local vision-language model directory)")
    if kind != "auto":
        return kind
    if not path:
        return "causal_lm"
    from transformers import AutoConfig

    if not Path(path).is_dir():
        raise CheckpointError(f"policy.backbone.path {path!r}: cannot load a model: no such local directory")
    try:
        config = AutoConfig.from_pretrained(path, local_files_only=True)
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"policy.backbone.path {path!r}: cannot load a model config ({str(exc).splitlines()[0]})") from None
    return "vlm" if is_vlm_config(config) else "causal_lm"


def load_vlm(path: str, dtype: torch.dtype = torch.float32) -> nn.Module:
    from transformers import AutoModelForImageTextToText

    try:
        return AutoModelForImageTextToText.from_pretrained(path, local_files_only=True, dtype=dtype)
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"policy.backbone.path {path!r}: cannot load an image-text-to-text model "
                              f"({str(exc).splitlines()[0]})") from None


def vlm_from_config(config: Any) -> nn.Module:
    from transformers import AutoModelForImageTextToText

    return AutoModelForImageTextToText.from_config(config)


def load_image_processor(path: str | Path) -> Any | None:
    """The image processor saved in `path` (alone or inside an AutoProcessor), or None."""
    from transformers import AutoImageProcessor, AutoProcessor

    path = Path(path)
    if not any((path / f).is_file() for f in ("preprocessor_config.json", "processor_config.json")):
        return None
    try:
        return AutoImageProcessor.from_pretrained(str(path), local_files_only=True)
    except (OSError, ValueError, KeyError):
        pass
    try:
        processor = AutoProcessor.from_pretrained(str(path), local_files_only=True)
    except (OSError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{str(path)!r}: unreadable image processor ({str(exc).splitlines()[0]})") from None
    return getattr(processor, "image_processor", processor)


def vision_tower(model: nn.Module) -> nn.Module:
    """The VLM's vision encoder (not its projector), by the names transformers uses."""
    for owner in (getattr(model, "model", None), model):
        for name in TOWER_NAMES:
            module = getattr(owner, name, None) if owner is not None else None
            if isinstance(module, nn.Module):
                return module
    raise CheckpointError(f"{type(model).__name__}: no vision tower found (looked for {', '.join(TOWER_NAMES)})")


def language_model_prefix(model: nn.Module) -> str:
    """Dotted name of the language model inside the VLM (where LoRA goes)."""
    decoder = text_decoder(model)
    for name, module in model.named_modules():
        if module is decoder:
            return name
    raise CheckpointError(f"{type(model).__name__}: its language model is not one of its submodules")


def _as_uint8_images(pixels: torch.Tensor) -> list[np.ndarray]:
    """float[B, V, 3, H, W] in [0, 1] -> B * V uint8 [H, W, 3] arrays (exactly the observation's bytes)."""
    x = (pixels.detach().float().cpu() * 255.0).round().clamp(0, 255).to(torch.uint8)
    return [img.permute(1, 2, 0).numpy() for img in x.flatten(0, 1)]


def _resize_normalise(pixels: torch.Tensor, size: int) -> torch.Tensor:
    """Without a saved processor: bilinear resize to the tower's input size, [-1, 1] range."""
    x = torch.nn.functional.interpolate(pixels.flatten(0, 1).float(), size=(size, size), mode="bilinear",
                                        align_corners=False, antialias=True)
    return (x - 0.5) / 0.5


def image_features(model: nn.Module, processor: Any | None, pixels: torch.Tensor) -> torch.Tensor:
    """float[B, V, 3, H, W] in [0, 1] -> the VLM's visual tokens [B, V * T, hidden] in the LM's space."""
    b, v = pixels.shape[:2]
    accepted = inspect.signature(model.get_image_features).parameters
    if processor is not None:
        batch = processor(images=[[img] for img in _as_uint8_images(pixels)], return_tensors="pt")  # one image a sample
        kwargs = {k: val for k, val in batch.items() if k in accepted and isinstance(val, torch.Tensor)}
    else:
        kwargs = {"pixel_values": _resize_normalise(pixels, int(model.config.vision_config.image_size))}
    dtype = next(vision_tower(model).parameters()).dtype
    kwargs = {k: (t.to(pixels.device, dtype) if t.is_floating_point() else t.to(pixels.device)) for k, t in kwargs.items()}
    out = model.get_image_features(**kwargs)
    feats = out.pooler_output if hasattr(out, "pooler_output") else out
    if isinstance(feats, (list, tuple)):
        feats = torch.stack([f.reshape(-1, f.shape[-1]) for f in feats])
    if feats.shape[0] != b * v:
        raise CheckpointError(f"{type(model).__name__}: {feats.shape[0]} image feature rows for {b * v} images; "
                              "this VLM's image processor splits images (turn its image splitting off)")
    return feats.reshape(b, -1, feats.shape[-1])
