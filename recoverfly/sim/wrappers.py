"""`NumericPromptWrapper`: the env in the form Stable-Baselines3 and most RL libraries take.

Observation: `{"front_rgb", "down_rgb": uint8 HxWx3, "prompt": float32 one-hots}`; the prompt's
text becomes one-hots of its direction phrase (8 sectors, or none) and of the described
target's size, colour and category (read from the text, so exactly what the policy is told).
The privileged pose and the depth image are left out. Action: `Box([-1, 1]^4)`: forward,
vertical and yaw scaled onto the configured ranges, and LAND when the fourth value is > 0.

    import gymnasium as gym, recoverfly
    from recoverfly.sim.wrappers import NumericPromptWrapper
    env = NumericPromptWrapper(gym.make("recoverfly/UavVln-v0", config="tiny", split="train"))
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from recoverfly.sim.objects import COLOURS, SIZES, TRAIN_CATEGORIES, UNSEEN_CATEGORIES
from recoverfly.sim.prompt import DIRECTION_PHRASES

# every phrase a prompt can hold, longest first so that "to your left rear" wins over "to your left"
# (a stable sort of a fixed tuple: the one-hot layout is the same in every process)
DIRECTIONS = tuple(sorted((p for p in DIRECTION_PHRASES if p), key=len, reverse=True))
CATEGORIES = TRAIN_CATEGORIES + UNSEEN_CATEGORIES
VOCABULARIES = (DIRECTIONS, tuple(SIZES), tuple(COLOURS), CATEGORIES)


def prompt_features(prompt: str) -> np.ndarray:
    """float32 one-hots [direction (+ none) | size | colour | category] of a prompt's text."""
    text = prompt.lower()
    parts = []
    direction = next((d for d in DIRECTIONS if d in text), None)
    parts.append([float(direction == d) for d in DIRECTIONS] + [float(direction is None)])
    description = text.rsplit("the target is", 1)[-1] if "the target is" in text else ""
    words = set(description.replace(".", " ").split())
    for vocabulary in VOCABULARIES[1:]:
        parts.append([float(w in words) for w in vocabulary])
    return np.asarray([v for part in parts for v in part], dtype=np.float32)


class NumericPromptWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Images + numeric prompt features in, one Box action out (see the module docstring)."""

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)  # so that gymnasium can re-create the wrapped env
        gym.Wrapper.__init__(self, env)
        base = env.observation_space
        n = len(prompt_features(""))
        self.observation_space = spaces.Dict({
            "front_rgb": base["front_rgb"],
            "down_rgb": base["down_rgb"],
            "prompt": spaces.Box(0.0, 1.0, (n,), np.float32),
        })
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
        command = env.action_space["command"]
        self._low, self._high = command.low.astype(np.float64), command.high.astype(np.float64)

    def _observation(self, obs: dict) -> dict:
        return {"front_rgb": obs["front_rgb"], "down_rgb": obs["down_rgb"], "prompt": prompt_features(obs["prompt"])}

    def action(self, action: np.ndarray) -> dict:
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(4), -1.0, 1.0)
        command = self._low + (a[:3] + 1.0) / 2.0 * (self._high - self._low)
        return {"command": command.astype(np.float32), "land": int(a[3] > 0), "invalid": 0}

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return self._observation(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(self.action(action))
        return self._observation(obs), reward, terminated, truncated, info
