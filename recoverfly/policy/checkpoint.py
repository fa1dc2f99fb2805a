"""Atomic save / strict load of a policy directory, laid out so that Hugging Face tools read it.

Layout (`recoverfly-policy/2`):
```
config.json, model.safetensors   the language model as a standard HF model directory
generation_config.json             (AutoModelForCausalLM.from_pretrained(DIR)); with a live
                                   adapter these are the base weights under it
tokenizer.json, tokenizer_config.json, ...   AutoTokenizer.from_pretrained(DIR), action tokens included
image_processor/         a VLM backbone's own image processor (only when it has one)
adapter/                 a peft LoRA adapter, unmerged (adapter_config.json + adapter_model.safetensors):
                         PeftModel.from_pretrained(base LM, DIR/adapter). Either the live adapter
                         (policy.json "lora" set; its base is DIR itself) or, in a finished RL stage,
                         the stage's adapter before it was merged into DIR's weights (its base is the
                         checkpoint the stage started from, adapter_config.json's base_model_name_or_path)
vision.safetensors       the built-in vision encoder + projector (a VLM's tower is in the model)
value_head.safetensors   value head
grammar.json             action ranges, n_bins, token ids
policy.json              the resolved cfg.policy, the live adapter's LoRA config (or null), the adapter's role
extra.json               caller's metadata (stage, update, ...)
config.yaml              the resolved run config (when the caller gave it): `load_policy(DIR)` needs nothing else
README.md                the model card (recoverfly.policy.card)
manifest.json            written last: the file list; a directory without it is incomplete
```
A merged policy is loaded from its merged weights exactly as it was trained and evaluated (the
unmerged adapter beside it is for other tools), so saving the adapter changes no result.
Everything is written into a sibling temporary directory that is renamed into place, so a kill
never leaves a half checkpoint under the final name. Checkpoints of format 1 (one
`model.safetensors` of every tensor) still load.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from transformers import AutoConfig, AutoModelForCausalLM, GenerationConfig

from recoverfly.config.policy import LoraConfig
from recoverfly.errors import CheckpointError
from recoverfly.io import atomic_dir
from recoverfly.policy.actions import ActionGrammar
from recoverfly.policy.device import torch_dtype
from recoverfly.policy.model import VlaPolicy, enable_lora, merge_lora
from recoverfly.policy.tokenizer import bind_grammar, load_tokenizer
from recoverfly.policy.vlm import is_vlm_config, load_image_processor, vlm_from_config

FORMAT = "recoverfly-policy/2"
LEGACY_FORMAT = "recoverfly-policy/1"
ADAPTER_DIR = "adapter"
CONFIG_FILE = "config.yaml"
PARTS = {"vision": "vision.safetensors", "value_head": "value_head.safetensors"}  # VlaPolicy attribute -> file
ARCH_KEYS = ("backbone", "vision", "value_hidden", "value_detach", "action_tokens")
IMAGE_PROCESSOR_DIR = "image_processor"  # a VLM backbone's own, when it has one


def _write_json(path: Path, data: Any) -> None:
    """A file of the temporary directory (the directory is what is renamed into place)."""
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")


def lm_state(backbone: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The LM's weights under its own HF names: every adapter's LoRA tensors left out (the live
    one and a continued adapter's frozen reference copy), peft's `base_layer` renamed back
    (clones, so tied weights save as two tensors)."""
    return {k.replace(".base_layer.", "."): v.detach().cpu().clone()
            for k, v in backbone.state_dict().items() if "lora_" not in k}


def _save_lm(backbone, directory: Path) -> None:
    save_file(lm_state(backbone), str(directory / "model.safetensors"), metadata={"format": "pt"})
    backbone.config.architectures = [type(backbone).__name__]
    backbone.config.save_pretrained(str(directory))
    GenerationConfig.from_model_config(backbone.config).save_pretrained(str(directory))


def _save_adapter(policy: VlaPolicy, directory: Path, base: Path | str) -> None:
    """peft's adapter directory. peft writes `target_modules` (a set) in the process's string
    hash order; sorted, the same adapter gives the same file in every process."""
    peft_cfg = policy.peft_model.peft_config["default"]
    peft_cfg.base_model_name_or_path = str(base)
    policy.peft_model.save_pretrained(str(directory), selected_adapters=["default"], save_embedding_layers=False)
    path = directory / "adapter_config.json"
    data = json.loads(path.read_text())
    for key in ("target_modules", "exclude_modules"):
        if isinstance(data.get(key), list):
            data[key] = sorted(data[key])
    _write_json(path, data)


def save_policy(policy: VlaPolicy, directory: str | Path, extra: dict[str, Any] | None = None,
                config: Any = None, merge_over: str | Path | None = None) -> Path:
    """Write the policy atomically to `directory` (replacing an older checkpoint there).

    `config`: the run's RecoverflyConfig, saved as config.yaml and summarised in the model card.
    `merge_over`: the checkpoint the adapter was trained over. The adapter is then saved
    unmerged under adapter/ (a peft adapter over that checkpoint's LM), merged into the policy
    (in memory too, as `merge_lora`) and the merged LM is the directory's model. Without it a
    live adapter stays live: adapter/ over the base weights saved in the directory.
    """
    from recoverfly.policy.card import write_card

    final = Path(directory)
    with atomic_dir(final) as tmp:
        adapter_role = None
        if policy.has_adapter:
            merged = merge_over is not None
            base = Path(merge_over).resolve() if merged else final.resolve()
            _save_adapter(policy, tmp / ADAPTER_DIR, base)
            adapter_role = {"path": ADAPTER_DIR, "merged": merged, "base": str(base)}
            if merged:
                merge_lora(policy)
        _save_lm(policy.backbone, tmp)
        for attr, name in PARTS.items():
            if getattr(policy, attr) is not None:  # a VLM has no built-in vision encoder
                state = {k: v.detach().cpu().clone() for k, v in getattr(policy, attr).state_dict().items()}
                save_file(state, str(tmp / name), metadata={"format": "pt"})
        policy.tokenizer.save_pretrained(str(tmp))
        if policy.image_processor is not None:
            policy.image_processor.save_pretrained(str(tmp / IMAGE_PROCESSOR_DIR))
        _write_json(tmp / "grammar.json", policy.grammar.to_dict())
        _write_json(tmp / "policy.json", {
            "format": FORMAT,
            "policy": policy.cfg.model_dump(mode="json"),
            "lora": policy.lora_cfg.model_dump(mode="json") if policy.has_adapter else None,
            "adapter": adapter_role,
        })
        _write_json(tmp / "extra.json", extra or {})
        if config is not None:
            config.save(tmp)
        write_card(tmp, final.name)
        files = sorted(p.name for p in tmp.iterdir())
        _write_json(tmp / "manifest.json", {"format": FORMAT, "files": files})
    return final


def read_extra(directory: str | Path) -> dict[str, Any]:
    _check_complete(Path(directory))
    return json.loads((Path(directory) / "extra.json").read_text())


def _manifest_files(d: Path) -> list[str] | None:
    try:
        return list(json.loads((d / "manifest.json").read_text())["files"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def is_checkpoint(directory: str | Path) -> bool:
    """Whether `directory` holds a complete checkpoint (its manifest and every file)."""
    d = Path(directory)
    files = _manifest_files(d)
    return files is not None and all((d / f).exists() for f in files)


def _check_complete(d: Path) -> None:
    if not d.is_dir():
        raise CheckpointError(f"policy checkpoint {str(d)!r} does not exist")
    if not (d / "manifest.json").is_file():
        raise CheckpointError(f"policy checkpoint {str(d)!r} is incomplete (no manifest.json); re-create it")
    files = _manifest_files(d)
    if files is None:
        raise CheckpointError(f"policy checkpoint {str(d)!r}: unreadable manifest.json; re-create it")
    missing = [f for f in files if not (d / f).exists()]
    if missing:
        raise CheckpointError(f"policy checkpoint {str(d)!r} is incomplete: missing {', '.join(missing)}")


def _first_line(exc: BaseException, skip_header: bool = False) -> str:
    """A library error's gist on one line (torch's size-mismatch report starts with a header)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()] or [exc.__class__.__name__]
    return lines[1 if skip_header and len(lines) > 1 else 0][:200]


def _load_into(module: torch.nn.Module, state: dict[str, torch.Tensor], path: Path, what: str) -> None:
    try:
        result = module.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # size mismatch: weights of another architecture
        raise CheckpointError(f"{path}: {what} weights do not fit the model "
                              f"({_first_line(exc, skip_header=True)})") from None
    d = path.parent
    if result.missing_keys or result.unexpected_keys:
        names = (result.missing_keys + result.unexpected_keys)[:3]
        raise CheckpointError(f"policy checkpoint {str(d)!r}: {what} weights do not fit the model ({', '.join(names)} ...)")


def _read_safetensors(path: Path, d: Path) -> dict[str, torch.Tensor]:
    try:
        return load_file(str(path))
    except Exception as exc:  # safetensors raises its own error types for a damaged file
        raise CheckpointError(f"{path}: damaged or not a safetensors file ({_first_line(exc)}); "
                              "re-create the checkpoint") from None


def load_policy(directory: str | Path, cfg: Any = None, device: str | torch.device = "cpu") -> VlaPolicy:
    """Load a checkpoint written by `save_policy`; refuse one that does not match `cfg`.

    Without `cfg`, the config.yaml saved in the checkpoint is used (`recoverfly.load_policy`).
    """
    d = Path(directory)
    _check_complete(d)
    if cfg is None:
        from recoverfly.config import load_config

        if not (d / CONFIG_FILE).is_file():
            raise CheckpointError(f"policy checkpoint {str(d)!r} has no {CONFIG_FILE}: pass the run's config")
        cfg = load_config(str(d / CONFIG_FILE))
    try:
        meta = json.loads((d / "policy.json").read_text())
        saved_grammar = ActionGrammar.from_dict(json.loads((d / "grammar.json").read_text()))
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"policy checkpoint {str(d)!r}: unreadable metadata ({exc})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("policy"), dict) or "lora" not in meta:
        missing = [k for k in ("format", "policy", "lora") if not isinstance(meta, dict) or k not in meta]
        raise CheckpointError(f"{d / 'policy.json'}: damaged (missing {', '.join(missing) or 'policy'}); re-create the checkpoint")
    fmt = meta.get("format")
    if fmt not in (FORMAT, LEGACY_FORMAT):
        raise CheckpointError(f"policy checkpoint {str(d)!r}: format {fmt!r}, expected {FORMAT!r}")
    legacy = fmt == LEGACY_FORMAT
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
    try:
        tokenizer = load_tokenizer(d / "tokenizer" if legacy else d)
    except Exception as exc:  # tokenizers/transformers raise many kinds on a damaged directory
        raise CheckpointError(f"{d / 'tokenizer' if legacy else d}: cannot load the tokenizer ({_first_line(exc)}); "
                              "re-create the checkpoint") from None
    grammar = bind_grammar(saved_grammar, tokenizer, cfg.policy.action_tokens)
    if grammar.token_ids != saved_grammar.token_ids:
        raise CheckpointError(f"policy checkpoint {str(d)!r}: tokenizer ids do not match grammar.json")
    # Built from config (random init, then overwritten) as in training, so the global RNG moves
    # the same way whatever the layout: a LoRA enabled after loading starts from the same draw.
    config_file = d / ("backbone_config.json" if legacy else "config.json")
    try:
        if legacy:
            backbone_cfg = json.loads((d / "backbone_config.json").read_text())
            lm_config = AutoConfig.for_model(backbone_cfg.pop("model_type", "llama"), **backbone_cfg)
        else:
            lm_config = AutoConfig.from_pretrained(str(d), local_files_only=True)
        lm_config._attn_implementation = cfg.policy.attn_implementation
        vlm = is_vlm_config(lm_config)
        backbone = vlm_from_config(lm_config) if vlm else AutoModelForCausalLM.from_config(lm_config)
    except Exception as exc:  # an edited model config: transformers' own errors
        raise CheckpointError(f"{config_file}: cannot build the model ({_first_line(exc)})") from None
    processor = load_image_processor(d / IMAGE_PROCESSOR_DIR) if vlm and (d / IMAGE_PROCESSOR_DIR).is_dir() else None
    dtype = cfg.run.dtype
    policy = VlaPolicy(cfg.policy, tokenizer, grammar, backbone=backbone.to(torch_dtype(dtype)), image_processor=processor,
                       dtype=dtype)
    if legacy:
        if meta.get("lora") is not None:
            enable_lora(policy, LoraConfig.model_validate(meta["lora"]))
        _load_into(policy, _read_safetensors(d / "model.safetensors", d), d / "model.safetensors", "policy")
        return policy.to(device)
    _load_into(policy.backbone, _read_safetensors(d / "model.safetensors", d), d / "model.safetensors", "language-model")
    for attr, name in PARTS.items():
        if getattr(policy, attr) is not None:
            _load_into(getattr(policy, attr), _read_safetensors(d / name, d), d / name, attr)
    if meta.get("lora") is not None:  # a live adapter: the policy computes base + adapter, unmerged
        from peft import set_peft_model_state_dict

        enable_lora(policy, LoraConfig.model_validate(meta["lora"]))
        adapter = _read_safetensors(d / ADAPTER_DIR / "adapter_model.safetensors", d)
        result = set_peft_model_state_dict(policy.peft_model, adapter)
        if result.unexpected_keys or len(adapter) != len(policy.adapter_parameters()):
            raise CheckpointError(f"policy checkpoint {str(d)!r}: adapter weights do not fit the model "
                                  f"({len(adapter)} tensors for {len(policy.adapter_parameters())} LoRA parameters)")
    return policy.to(device)
