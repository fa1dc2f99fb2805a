"""gymnasium and Stable-Baselines3: `import recoverfly` registers the env, which draws its own
tasks (dataset or synthetic city) by seed, renders rgb_array frames, and, wrapped, passes both
env checkers and trains SB3 PPO."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env

import recoverfly  # noqa: F401  (registers the env)
from recoverfly.config.sim import EventsConfig
from recoverfly.errors import ConfigError
from recoverfly.sim.env import ENV_ID
from recoverfly.sim.wrappers import NumericPromptWrapper, prompt_features


@pytest.fixture
def no_data(tmp_path):
    return {"data.dir": str(tmp_path / "no-dataset")}  # nothing prepared: the synthetic city


def test_make_without_options_draws_tasks_by_seed(no_data):
    env = gym.make(ENV_ID, config="tiny", split="train", overrides=no_data)
    assert env.spec.max_episode_steps == EventsConfig().max_steps == 200
    obs, _ = env.reset(seed=0)
    first = env.unwrapped.episode.id
    again, _ = env.reset(seed=0)
    assert env.unwrapped.episode.id == first and np.array_equal(obs["front_rgb"], again["front_rgb"])
    drawn = set()
    for seed in range(1, 6):
        env.reset(seed=seed)
        drawn.add(env.unwrapped.episode.id)
    assert len(drawn - {first}) >= 2  # the seed changes what reset gives
    assert obs["front_rgb"].shape == (64, 64, 3) and obs["prompt"].startswith("Fly")
    env.close()


def test_tasks_come_from_the_prepared_dataset(tiny_run):
    from recoverfly.data.prepare import load_dataset

    _, cfg = tiny_run
    env = gym.make(ENV_ID, config=cfg, split="seen")
    env.reset(seed=3)
    assert env.unwrapped.episode.id in {e.id for e in load_dataset(cfg).split("test-seen")}
    env.close()
    with pytest.raises(ConfigError, match="split 'sideways'"):
        gym.make(ENV_ID, config=cfg, split="sideways")


def test_rgb_array_shows_the_front_view_and_the_flown_path(no_data):
    env = gym.make(ENV_ID, config="tiny", overrides=no_data, render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    start = env.render()
    assert start.shape == (256, 512, 3) and start.dtype == np.uint8
    for _ in range(3):
        env.step({"command": np.array([5.0, 0.0, 0.0], np.float32), "land": 0, "invalid": 0})
    later = env.render()
    trajectory = env.unwrapped.trajectory
    assert len(trajectory) == 4 and trajectory[0] != trajectory[-1]  # start, then one entry per step
    assert not np.array_equal(start[:, 256:], later[:, 256:])  # the map draws the path
    env.close()


def test_checkers_pass_raw_and_wrapped(no_data):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    raw = gym.make(ENV_ID, config="tiny", overrides=no_data, render_mode="rgb_array")
    gym_check_env(raw.unwrapped)
    wrapped = NumericPromptWrapper(gym.make(ENV_ID, config="tiny", overrides=no_data))
    gym_check_env(wrapped)
    sb3_check_env(wrapped, warn=True)
    raw.close()
    wrapped.close()


def test_prompt_features_read_the_text():
    f = prompt_features("Fly to your left rear and find the target. The target is a large red bus.")
    g = prompt_features("Fly to your left and find the target. The target is a small blue boat.")
    h = prompt_features("Fly and find the target. The target is a large red bus.")
    assert f.sum() == g.sum() == h.sum() == 4  # one of each: direction (or none), size, colour, category
    assert not np.array_equal(f, g) and not np.array_equal(f, h)


def test_sb3_ppo_trains_a_few_hundred_steps(no_data):
    from stable_baselines3 import PPO

    env = NumericPromptWrapper(gym.make(ENV_ID, config="tiny", overrides=no_data))
    model = PPO("MultiInputPolicy", env, n_steps=128, batch_size=64, n_epochs=1, seed=0, device="cpu", verbose=0)
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=256)
    assert model.num_timesteps >= 256
    assert any(not np.array_equal(a.numpy(), b.detach().numpy()) for a, b in zip(before, model.policy.parameters()))
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action)
    env.close()
