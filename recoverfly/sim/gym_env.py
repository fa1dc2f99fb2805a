"""`gym.make("recoverfly/UavVln-v0", config="tiny", split="train")`: the env as gymnasium users
expect it (registered by `import recoverfly`).

`TaskEnv` is a `UavVlnEnv` that draws its own task at each reset: an episode of the prepared
dataset's split or, when no dataset is prepared, of a built-in synthetic city
(`sim.testing.city_episodes`, a 10 x 10 grid of buildings). The draw uses the env's
`np_random`, so `reset(seed=...)` decides the task; `options={"episode": EpisodeRecord}` still
picks one. It keeps the flown path (`env.unwrapped.trajectory`: the start, then one position
per step) and renders `rgb_array` frames: the
front camera beside a top-down map of the flight (`sim.frames`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from recoverfly.config import RecoverflyConfig
from recoverfly.data.episodes import EVAL_SPLITS, SPLITS, EpisodeRecord
from recoverfly.errors import ConfigError, MissingPrerequisite
from recoverfly.sim.env import UavVlnEnv

SYNTHETIC_TASKS = 64
RENDER_SIZE = 256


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
    from recoverfly.data.prepare import load_dataset

    name = dataset_split(split)
    try:
        return list(load_dataset(cfg).split(name)), {}
    except MissingPrerequisite:  # nothing prepared (a stale or damaged dataset is still an error)
        from recoverfly.sim.testing import city_episodes, fixture_object, fixture_scene

        return city_episodes(SYNTHETIC_TASKS, seed=cfg.run.seed), {"scene_lookup": fixture_scene,
                                                                   "object_builder": fixture_object}


class TaskEnv(UavVlnEnv):
    """A UavVlnEnv over a list of tasks, drawn by `reset(seed=...)`, with `rgb_array` rendering."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, cfg: RecoverflyConfig, tasks: list[EpisodeRecord], render_mode: str | None = None,
                 render_size: int = RENDER_SIZE, **env_kwargs: Any) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ConfigError(f"render_mode {render_mode!r}: allowed are None and 'rgb_array'")
        if not tasks and env_kwargs.get("default_episode") is None:
            raise ConfigError("no tasks: the dataset split is empty")
        super().__init__(cfg, **env_kwargs)
        self.tasks = list(tasks)
        self.render_mode = render_mode
        self.render_size = render_size
        self.trajectory: list[list[float]] = []
        self._front: np.ndarray | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        import gymnasium as gym

        gym.Env.reset(self, seed=seed)  # seeds np_random; the draw below follows it
        options = dict(options or {})
        if options.get("episode") is None and self.tasks:
            options["episode"] = self.tasks[int(self.np_random.integers(len(self.tasks)))]
        obs, info = super().reset(options=options)
        self.trajectory = [list(map(float, self.pose.position))]
        self._front = obs["front_rgb"]
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        self.trajectory.append(list(map(float, self.pose.position)))
        self._front = obs["front_rgb"]
        return obs, reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array" or self._front is None:
            return None
        from recoverfly.sim.frames import episode_frame

        ep = self.episode
        return episode_frame(self._front, self.world.scene, self.trajectory, ep.target.position,
                             [d.position for d in ep.distractors], ep.reference_path, self.pose.yaw,
                             self.cfg.events.success_radius, self.render_size)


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
