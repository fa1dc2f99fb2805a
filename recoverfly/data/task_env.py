"""`gym.make("recoverfly/UavVln-v0", config="tiny", split="train")`: a `TaskEnv` over a split
(registered by `import recoverfly`).

The tasks are the prepared dataset's split or, when no dataset is prepared, a built-in
synthetic city (`sim.testing.city_episodes`, a 10 x 10 grid of buildings).
"""

from __future__ import annotations

from typing import Any

from recoverfly.config import RecoverflyConfig
from recoverfly.data.prepare import load_dataset
from recoverfly.errors import ConfigError, MissingPrerequisite
from recoverfly.sim.gym_env import TaskEnv
from recoverfly.sim.records import EVAL_SPLITS, SPLITS, EpisodeRecord
from recoverfly.sim.testing import city_episodes, fixture_object, fixture_scene

SYNTHETIC_TASKS = 64


def resolve_config(config: str | RecoverflyConfig | None, overrides: dict | list | None = None) -> RecoverflyConfig:
    """A config object as is, or a preset name / YAML path (default: the `default` preset); then overrides."""
    from recoverfly.config import load_config, parse_overrides

    cfg = config if isinstance(config, RecoverflyConfig) else load_config(config)
    if overrides:
        cfg = cfg.with_overrides(overrides if isinstance(overrides, dict) else parse_overrides(list(overrides)))
    return cfg


def dataset_split(split: str) -> str:
    """'train', an evaluation split name ('seen', ...) or a dataset file name ('test-seen', ...)."""
    if split in SPLITS:
        return split
    if split in EVAL_SPLITS:
        return EVAL_SPLITS[split]
    raise ConfigError(f"split {split!r}: allowed are train, {', '.join(EVAL_SPLITS)} (or {', '.join(SPLITS[1:])})")


def task_source(cfg: RecoverflyConfig, split: str) -> tuple[list[EpisodeRecord], dict[str, Any]]:
    """(episodes, UavVlnEnv keyword arguments): the prepared dataset's split, or the synthetic city."""
    name = dataset_split(split)
    try:
        return list(load_dataset(cfg).split(name)), {}
    except MissingPrerequisite:  # nothing prepared (a stale or damaged dataset is still an error)
        return city_episodes(SYNTHETIC_TASKS, seed=cfg.run.seed), {"scene_lookup": fixture_scene,
                                                                   "object_builder": fixture_object}


def make_env(config: str | RecoverflyConfig | None = None, split: str = "train", render_mode: str | None = None,
             overrides: dict | list | None = None, cfg: RecoverflyConfig | None = None,
             tasks: list[EpisodeRecord] | None = None, **env_kwargs: Any) -> TaskEnv:
    """The registered entry point: `config` a preset name, a YAML path or a RecoverflyConfig
    (`cfg=` is the same), `overrides` dotted keys; tasks from `split` unless given."""
    cfg = resolve_config(cfg if cfg is not None else config, overrides)
    if tasks is None:
        if env_kwargs.get("default_episode") is not None:
            tasks = []
        else:
            tasks, source_kwargs = task_source(cfg, split)
            env_kwargs = {**source_kwargs, **env_kwargs}
    return TaskEnv(cfg, tasks, render_mode=render_mode, **env_kwargs)
