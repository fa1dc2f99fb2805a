"""The resolved configuration: presets (YAML), dotted `--set` overrides, strict validation.

Every section is a strict pydantic model, so a typo is an error that names the key and the
nearest allowed one, never a silently ignored setting.
"""

from __future__ import annotations

import difflib
import hashlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import Field, ValidationError, field_validator, model_validator

from recoverfly.config.base import Section
from recoverfly.config.data import DataConfig, EvalConfig
from recoverfly.config.policy import BCConfig, PolicyConfig
from recoverfly.config.rl import CurriculumConfig, KLConfig, PPOConfig, ReplayConfig
from recoverfly.config.sim import EventsConfig, PromptConfig, RewardConfig, SimConfig
from recoverfly.errors import ConfigError
from recoverfly.io import write_text

PRESETS_DIR = Path(__file__).resolve().parents[1] / "presets"  # package data (pyproject)
DEFAULT_PRESET = "default"
CONFIG_FILE = "config.yaml"  # the resolved config, saved in every output directory
# Keys that change only how a result is computed, not what (section -> keys): like the thread
# count they change floating-point rounding, so no hash holds them and outputs made at another
# value stay fresh (valid, not bit-identical).
ROUNDING_KEYS = {"policy": ("last_layer_rows",), "ppo": ("prefix_cache",)}
# Keys added after results were published, at the value that reproduces what those results were
# made with (section -> dotted key -> value): at that value they stay out of the hashes, so the
# outputs made before the key existed stay fresh; any other value counts.
ADDED_AT = {"policy": {"lora.layers": None}}


_ABSENT = object()


def _pop(section: dict, dotted: str, only_if: Any = _ABSENT) -> None:
    """Remove a (dotted, nested) key from a section's dict, or only while it holds `only_if`."""
    *parents, key = dotted.split(".")
    for parent in parents:
        section = section[parent]
    if only_if is _ABSENT or section.get(key, only_if) == only_if:
        section.pop(key, None)


class RunConfig(Section):
    """Where a run lives and what fixes its randomness."""

    dir: str | None = Field(None, description="run directory; default runs/<preset>")
    seed: int = 0
    train_seeds: list[int] | None = Field(
        None, description="training seeds of every RL variant in `pipeline` and `study` (one run each, from the "
                          "same dataset and initial policy); None = [run.seed]. The run.seed one keeps the "
                          "run's own paths, another S goes to RUN/seedS/")
    device: str = Field("cpu", description="torch device: cpu, cuda, cuda:1, ... (under torchrun: each rank's LOCAL_RANK GPU)")
    dtype: Literal["float32", "bfloat16"] = Field(
        "float32", description="bfloat16: the backbone stored in bf16 and forwards autocast on CUDA; "
                               "log-probs, KL and the value head stay fp32")
    threads: int | None = Field(None, ge=1, description="torch CPU threads; None keeps torch's choice")
    num_workers: int = Field(0, ge=0, description="env worker processes for evaluation and rollouts; 0 = in-process")
    jobs: int = Field(1, ge=1, description="training runs (variant x training seed) of `study` and `pipeline` at "
                                          "once, each in a process of its own with its own env workers; results do "
                                          "not depend on it")
    idle_worlds: int = Field(16, ge=0, description="built scene worlds each env process keeps for its slots when they "
                                                 "leave them (~30 MiB each on default), so a slot moving to a scene "
                                                 "another left builds none; results do not depend on it")
    tensorboard: bool = Field(False, description="also write training scalars for TensorBoard (needs `tensorboard`)")

    @field_validator("train_seeds")
    @classmethod
    def _distinct_train_seeds(cls, seeds: list[int] | None) -> list[int] | None:
        if seeds is not None and (not seeds or len(set(seeds)) != len(seeds)):
            raise ValueError("give distinct seeds, at least one")
        return seeds

    @property
    def training_seeds(self) -> list[int]:
        """The RL training seeds: `train_seeds`, else the one `seed`."""
        return list(self.train_seeds) if self.train_seeds is not None else [self.seed]


class RecoverflyConfig(Section):
    """Everything one run needs; `recoverfly config show` prints it resolved."""

    preset: str = DEFAULT_PRESET
    run: RunConfig = RunConfig()
    sim: SimConfig = SimConfig()
    events: EventsConfig = EventsConfig()
    reward: RewardConfig = RewardConfig()
    prompt: PromptConfig = PromptConfig()
    data: DataConfig = DataConfig()
    eval: EvalConfig = EvalConfig()
    policy: PolicyConfig = PolicyConfig()
    bc: BCConfig = BCConfig()
    ppo: PPOConfig = PPOConfig()
    replay: ReplayConfig = ReplayConfig()
    curriculum: CurriculumConfig = CurriculumConfig()
    kl: KLConfig = KLConfig()

    @model_validator(mode="after")
    def _distractors_outside_success(self) -> "RecoverflyConfig":
        # A distractor inside the success radius would make landing by it a success.
        if self.data.distractor_radius_m[0] <= self.events.success_radius:
            raise ValueError(f"data.distractor_radius_m must start beyond events.success_radius "
                             f"({self.events.success_radius} m), got {self.data.distractor_radius_m[0]}")
        return self

    # -- derived locations -------------------------------------------------------------
    @property
    def run_dir(self) -> Path:
        return Path(self.run.dir) if self.run.dir else Path("runs") / self.preset

    @property
    def data_dir(self) -> Path:
        return Path(self.data.dir) if self.data.dir else self.run_dir / "data"

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json")

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    def save(self, directory: str | Path) -> Path:
        """Write the resolved config as `directory/config.yaml`: every output says what made it
        (`recoverfly -c DIR/config.yaml ...` reruns it)."""
        path = Path(directory) / CONFIG_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text(path, self.to_yaml(), if_changed=True)  # a re-run that changes nothing touches nothing
        return path

    def section_hash(self, *sections: str, without: Mapping[str, Sequence[str]] | None = None) -> str:
        """Stable hash of some sections: the key that decides whether an output is stale.

        Where things live and how they run (run.dir, data.dir, threads, workers, device,
        `ROUNDING_KEYS`, `ADDED_AT` at its value) are left out: only `run.seed` counts from `run`. Workers never change
        results; the thread count, the device and `policy.last_layer_rows` change floating-point
        rounding, so results made with another are valid but not bit-identical (README,
        "Determinism and resuming"). `without`: keys of a section that the output does not
        depend on (a section -> its left-out keys, dotted for nested ones: `lora.layers`).
        """
        raw = self.to_dict()
        raw["run"] = {"seed": raw["run"]["seed"]}
        raw["data"].pop("dir", None)
        for name, keys in [*ROUNDING_KEYS.items(), *(without or {}).items()]:
            for key in keys:
                _pop(raw[name], key)
        for name, added in ADDED_AT.items():
            for key, value in added.items():
                _pop(raw[name], key, only_if=value)
        payload = {name: raw[name] for name in sections}
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]

    def with_overrides(self, overrides: dict[str, Any]) -> "RecoverflyConfig":
        """A copy with dotted-key overrides applied and validated."""
        raw = self.to_dict()
        for key, value in overrides.items():
            _set_dotted(raw, key, value)
        return _validate(raw, source="override")


# -- loading ---------------------------------------------------------------------------

def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESETS_DIR.glob("*.yaml"))


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_bytes().decode("utf-8")) or {}
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc.__class__.__name__}: {str(exc).splitlines()[0]})") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a config file must hold a mapping of sections")
    return data


def _resolve_preset(name_or_path: str, chain: tuple[Path, ...] = ()) -> tuple[str, dict[str, Any]]:
    """Preset name or YAML path -> (preset name, raw dict with `base:` inheritance applied)."""
    if not str(name_or_path).strip():
        raise ConfigError("-c '': give a preset name or a YAML path")
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml") or path.exists():
        if not path.is_file():
            raise ConfigError(f"config file {name_or_path!r} does not exist")
        name = path.stem
    else:
        path = PRESETS_DIR / f"{name_or_path}.yaml"
        if not path.is_file():
            names = preset_names()
            near = difflib.get_close_matches(name_or_path, names, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise ConfigError(f"unknown preset {name_or_path!r}{hint}; presets: {', '.join(names)}")
        name = name_or_path
    if path.resolve() in chain:
        cycle = " -> ".join(str(p) for p in (*chain, path.resolve()))
        raise ConfigError(f"{path}: `base:` refers back to itself ({cycle})")
    raw = _read_yaml(path)
    base = raw.pop("base", None)
    if base is not None:
        base_path = Path(base) if str(base).endswith((".yaml", ".yml")) else PRESETS_DIR / f"{base}.yaml"
        if not base_path.is_absolute() and not base_path.is_file():
            base_path = path.parent / str(base)
        _, base_raw = _resolve_preset(str(base_path if base_path.is_file() else base), (*chain, path.resolve()))
        base_raw.pop("preset", None)
        raw = _deep_merge(base_raw, raw)
    raw.setdefault("preset", name)
    return name, raw


def _deep_merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    """`section.key=value` strings -> {dotted key: YAML-parsed value}."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r}: expected section.key=value")
        try:
            out[key.strip()] = yaml.safe_load(value) if value.strip() else None
        except yaml.YAMLError:
            out[key.strip()] = value
    return out


def _set_dotted(raw: dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    node: Any = raw
    model: type[Section] | None = RecoverflyConfig
    for i, part in enumerate(parts):
        fields = model.model_fields if model is not None else {}
        if model is not None and part not in fields:
            where = ".".join(parts[:i]) or "top level"
            if part in model.renamed:
                raise ConfigError(f"--set {key}: {key!r} was removed; use {model.renamed[part]}")
            near = difflib.get_close_matches(part, list(fields), n=1)
            hint = f" (did you mean {'.'.join(parts[:i] + [near[0]])!r}?)" if near else ""
            raise ConfigError(f"--set {key}: unknown key {part!r} in {where}{hint}")
        annotation = fields[part].annotation if model is not None else None
        model = annotation if isinstance(annotation, type) and issubclass(annotation, Section) else None
        if i == len(parts) - 1:
            node[part] = value
        else:
            if not isinstance(node.get(part), dict):
                if model is None:
                    raise ConfigError(f"--set {key}: {'.'.join(parts[: i + 1])!r} is not a section")
                node[part] = {}
            node = node[part]


def _format_error(exc: ValidationError, raw: dict[str, Any], source: str) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"])
    if err["type"] == "extra_forbidden":
        parent_model: Any = RecoverflyConfig
        for part in err["loc"][:-1]:
            ann = parent_model.model_fields.get(str(part)).annotation if parent_model else None
            parent_model = ann if isinstance(ann, type) and issubclass(ann, Section) else None
        allowed = list(parent_model.model_fields) if parent_model else []
        if parent_model and str(err["loc"][-1]) in parent_model.renamed:
            return f"{source}: {loc!r} was removed; use {parent_model.renamed[str(err['loc'][-1])]}"
        near = difflib.get_close_matches(str(err["loc"][-1]), allowed, n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        return f"{source}: unknown key {loc!r}{hint}; allowed: {', '.join(allowed)}"
    msg = err["msg"].removeprefix("Value error, ")
    value = err.get("input")
    if not loc:  # a rule across sections: the message names the keys
        return f"{source}: {msg}"
    if err["type"] == "value_error" and isinstance(value, dict):  # a rule across a section's keys
        return f"{source}: {loc}: {msg}"
    if isinstance(value, dict):  # a rule across keys: the message names them
        return f"{source}: {msg}"
    return f"{source}: {loc} = {value!r} is not allowed: {msg}"


def _validate(raw: dict[str, Any], source: str) -> RecoverflyConfig:
    try:
        return RecoverflyConfig.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(_format_error(exc, raw, source)) from None


def load_config(name_or_path: str | None = None, overrides: list[str] | dict[str, Any] | None = None) -> RecoverflyConfig:
    """Preset (or YAML file) + overrides -> a validated config. Raises ConfigError."""
    name, raw = _resolve_preset(DEFAULT_PRESET if name_or_path is None else name_or_path)
    cfg = _validate(raw, source=f"config {name!r}")
    if overrides:
        pairs = overrides if isinstance(overrides, dict) else parse_overrides(overrides)
        cfg = cfg.with_overrides(pairs)
    return cfg


__all__ = [
    "RecoverflyConfig",
    "RunConfig",
    "SimConfig",
    "EventsConfig",
    "RewardConfig",
    "PromptConfig",
    "DataConfig",
    "EvalConfig",
    "PolicyConfig",
    "BCConfig",
    "PPOConfig",
    "ReplayConfig",
    "CurriculumConfig",
    "KLConfig",
    "load_config",
    "parse_overrides",
    "preset_names",
]
