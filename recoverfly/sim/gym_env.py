"""`TaskEnv`: the env as gymnasium users expect it, over a list of tasks.

`TaskEnv` is a `UavVlnEnv` that draws its own task at each reset. The draw uses the env's
`np_random`, so `reset(seed=...)` decides the task; `options={"episode": EpisodeRecord}` still
picks one. It keeps the flown path (`env.unwrapped.trajectory`: the start, then one position
per step) and renders `rgb_array` frames: the front camera beside a top-down map of the flight
(`sim.frames`). `gym.make("recoverfly/UavVln-v0", ...)` gives one over a dataset split
(`data/task_env.py`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from recoverfly.config import RecoverflyConfig
from recoverfly.errors import ConfigError
from recoverfly.sim.env import UavVlnEnv
from recoverfly.sim.records import EpisodeRecord

RENDER_SIZE = 256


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
