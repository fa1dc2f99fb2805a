"""`recoverfly critic`: how well a policy's value head predicts returns on tasks it never trained on.

The training log's `train/explained_variance` is measured on each epoch's fresh training
rollouts; this plays every task of a split (`val` by default) once, sampling as training does
(`ppo.temperature`, the training events and reward), and compares the value head's predictions
with the lambda-returns the update would regress on and with the discounted returns (lambda = 1).
"""

from __future__ import annotations

from pathlib import Path

import torch

from recoverfly.config import RecoverflyConfig
from recoverfly.sim.records import EVAL_SPLITS
from recoverfly.data.prepare import load_dataset
from recoverfly.errors import UserError
from recoverfly.policy.checkpoint import load_policy
from recoverfly.policy.device import check_device
from recoverfly.rl.gae import compute_gae
from recoverfly.rl.loop import configure_torch
from recoverfly.rl.losses import explained_variance
from recoverfly.rl.rollout import Collector
from recoverfly.rl.run_dir import resolve_checkpoint
from recoverfly.sim.vector import VectorEnv


def critic_fit(cfg: RecoverflyConfig, policy: Path, split: str = "val", max_episodes: int | None = None,
               seed: int = 0, venv_factory=None) -> dict:
    """Explained variance of the value head over one sampled episode per task of `split`."""
    if split not in EVAL_SPLITS:
        raise UserError(f"--split {split!r}: choose one of {', '.join(EVAL_SPLITS)}")
    episodes = load_dataset(cfg).split(EVAL_SPLITS[split])
    if max_episodes:
        episodes = episodes[:max_episodes]
    configure_torch(cfg.run.threads)
    model = load_policy(resolve_checkpoint(Path(policy), "recoverfly critic"), cfg, device=check_device(cfg.run.device))
    tasks = iter(episodes)

    def next_task():
        episode = next(tasks, None)
        return None if episode is None else (episode, False)

    factory = venv_factory or (lambda num_envs, episode_source: VectorEnv(
        cfg, num_envs=num_envs, num_workers=cfg.run.num_workers, episode_source=episode_source,
        groups=cfg.ppo.pipeline_stages))
    collector = Collector(model, factory, max(1, min(cfg.ppo.num_envs, len(episodes))), cfg.ppo.temperature,
                          torch.Generator().manual_seed(seed))
    try:
        rollout = collector.collect(next_task, 1 << 62, cfg.ppo.gamma, cfg.ppo.lam)  # until the tasks run out
    finally:
        collector.close()
    buf = rollout.buffer
    if not len(buf):
        raise UserError(f"the {split} split holds no tasks to play")
    ends = buf.terminated | buf.truncated | buf.cut
    ends[-1] = True
    _, discounted = compute_gae(buf.rewards, buf.values, buf.next_values, buf.terminated, ends, cfg.ppo.gamma, 1.0)
    return {
        "split": split,
        "episodes": len(rollout.outcomes),
        "transitions": len(rollout),
        "success_rate": 100.0 * sum(o.success for o in rollout.outcomes) / max(1, len(rollout.outcomes)),
        "explained_variance": explained_variance(buf.values, buf.returns),
        "explained_variance_discounted": explained_variance(buf.values, discounted),
    }
