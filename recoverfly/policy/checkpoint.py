"""Atomic save / strict load of a policy directory.

Layout:
```
model.safetensors      every tensor of VlaPolicy (backbone incl. a live LoRA adapter, vision, value head)
backbone_config.json   the LM's own config (the architecture is rebuilt from it, not from the path)
tokenizer/             save_pretrained of the tokenizer (action tokens included)
image_processor/       a VLM backbone's own image processor (only when it has one)
grammar.json           action ranges, n_bins, token ids
policy.json            the resolved cfg.policy, the live adapter's LoRA config (or null)
extra.json             caller's metadata (stage, update, ...)
manifest.json          written last: the file list; a directory without it is incomplete
```
Everything is written into a sibling temporary directory that is renamed into place, so a
kill never leaves a half checkpoint under the final name.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from transformers import AutoConfig, AutoModelForCausalLM

from recoverfly.config.policy import LoraConfig
from recoverfly.errors import CheckpointError
from recoverfly.io import temp_dir_beside
from recoverfly.policy.actions import ActionGrammar
from recoverfly.policy.model import VlaPolicy, enable_lora
from recoverfly.policy.device import torch_dtype
from recoverfly.policy.tokenizer import bind_grammar, load_tokenizer
from recoverfly.policy.vlm import is_vlm_config, load_image_processor, vlm_from_config

FORMAT = "recoverfly-policy/1"
FILES = ("model.safetensors", "backbone_config.json", "grammar.json", "policy.json", "extra.json", "tokenizer")
ARCH_KEYS = ("backbone", "vision", "value_hidden", "value_detach", "action_tokens")
IMAGE_PROCESSOR_DIR = "image_processor"  # a VLM backbone's own, when it has one


def _write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")


def save_policy(policy: VlaPolicy, directory: str | Path, extra: dict[str, Any] | None = None) -> Path:
    """Write the policy atomically to `directory` (replacing an older checkpoint there)."""
    final = Path(directory)
    tmp = temp_dir_beside(final)
    try:
        skip = f".{policy.reference_adapter}." if policy.reference_adapter else None  # the frozen copy stays out
        state = {k: v.detach().cpu().clone() for k, v in policy.state_dict().items()  # clone: tied weights
                 if skip is None or skip not in k}
        save_file(state, str(tmp / "model.safetensors"), metadata={"format": FORMAT})
        _write_json(tmp / "backbone_config.json", policy.backbone.config.to_dict())
        policy.tokenizer.save_pretrained(str(tmp / "tokenizer"))
        if policy.image_processor is not None:
            policy.image_processor.save_pretrained(str(tmp / IMAGE_PROCESSOR_DIR))
        _write_json(tmp / "grammar.json", policy.grammar.to_dict())
        _write_json(tmp / "policy.json", {
            "format": FORMAT,
            "policy": policy.cfg.model_dump(mode="json"),
            "lora": policy.lora_cfg.model_dump(mode="json") if policy.has_adapter else None,
        })
        _write_json(tmp / "extra.json", extra or {})
        _write_json(tmp / "manifest.json", {"format": FORMAT, "files": list(FILES)})
        old = None
        if final.exists():
            old = final.parent / f".{final.name}.old-{os.getpid()}"
            os.replace(final, old)
        os.replace(tmp, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def read_extra(directory: str | Path) -> dict[str, Any]:
    _check_complete(Path(directory))
    return json.loads((Path(directory) / "extra.json").read_text())


def is_checkpoint(directory: str | Path) -> bool:
    """Whether `directory` holds a complete checkpoint (its manifest and every file)."""
    d = Path(directory)
    return (d / "manifest.json").is_file() and all((d / f).exists() for f in FILES)


def _check_complete(d: Path) -> None:
    if not d.is_dir():
        raise CheckpointError(f"policy checkpoint {str(d)!r} does not exist")
    if not (d / "manifest.json").is_file():
        raise CheckpointError(f"policy checkpoint {str(d)!r} is incomplete (no manifest.json); re-create it")
    missing = [f for f in FILES if not (d / f).exists()]
    if missing:
        raise CheckpointError(f"policy checkpoint {str(d)!r} is incomplete: missing {', '.join(missing)}")


def load_policy(directory: str | Path, cfg: Any, device: str | torch.device = "cpu") -> VlaPolicy:
    """Load a checkpoint written by `save_policy`; refuse one that does not match `cfg`."""
    d = Path(directory)
    _check_complete(d)
    try:
        meta = json.loads((d / "policy.json").read_text())
        saved_grammar = ActionGrammar.from_dict(json.loads((d / "grammar.json").read_text()))
        backbone_cfg = json.loads((d / "backbone_config.json").read_text())
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"policy checkpoint {str(d)!r}: unreadable metadata ({exc})") from None
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"policy checkpoint {str(d)!r}: format {meta.get('format')!r}, expected {FORMAT!r}")
    wanted = ActionGrammar(cfg.sim.actions)
    if not saved_grammar.same_codec(wanted):
        raise CheckpointError(
            f"policy checkpoint {str(d)!r} was trained with action grammar {saved_grammar.to_dict()['n_bins']} bins "
            f"over forward {list(saved_grammar.ranges.forward)}, vertical {list(saved_grammar.ranges.vertical)}, "
            f"yaw {list(saved_grammar.ranges.yaw)}; this config (sim.actions) differs"
        )
    now = cfg.policy.model_dump(mode="json")
    try:  # keys added since the checkpoint was written take their defaults
        then = type(cfg.policy).model_validate(meta["policy"]).model_dump(mode="json")
    except ValueError:
        then = meta["policy"]
    for side in (now, then):
        side["backbone"] = {k: v for k, v in side.get("backbone", {}).items() if k != "kind"}  # the saved model decides
    diff = [k for k in ARCH_KEYS if then.get(k) != now.get(k)]
    if diff:
        k = diff[0]
        raise CheckpointError(f"policy checkpoint {str(d)!r}: policy.{k} = {then.get(k)} there, {now.get(k)} in this config")
    tokenizer = load_tokenizer(d / "tokenizer")
    grammar = bind_grammar(saved_grammar, tokenizer, cfg.policy.action_tokens)
    if grammar.token_ids != saved_grammar.token_ids:
        raise CheckpointError(f"policy checkpoint {str(d)!r}: tokenizer ids do not match grammar.json")
    model_type = backbone_cfg.pop("model_type", "llama")
    lm_config = AutoConfig.for_model(model_type, **backbone_cfg)
    lm_config._attn_implementation = cfg.policy.attn_implementation
    vlm = is_vlm_config(lm_config)
    backbone = vlm_from_config(lm_config) if vlm else AutoModelForCausalLM.from_config(lm_config)
    processor = load_image_processor(d / IMAGE_PROCESSOR_DIR) if vlm and (d / IMAGE_PROCESSOR_DIR).is_dir() else None
    dtype = cfg.run.dtype
    policy = VlaPolicy(cfg.policy, tokenizer, grammar, backbone=backbone.to(torch_dtype(dtype)), image_processor=processor,
                       dtype=dtype)
    if meta.get("lora") is not None:
        enable_lora(policy, LoraConfig.model_validate(meta["lora"]))
    state = load_file(str(d / "model.safetensors"))
    result = policy.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        names = (result.missing_keys + result.unexpected_keys)[:3]
        raise CheckpointError(f"policy checkpoint {str(d)!r}: weights do not fit the model ({', '.join(names)} ...)")
    return policy.to(device)
