"""`recoverfly bench env|policy|train`: measured speed figures, printed (never asserted).

Each benchmark measures its baseline in the same run, so the printed ratios compare like
with like on whatever machine runs them.
"""

from __future__ import annotations

import time

from rich.console import Console

from recoverfly.config import RecoverflyConfig


def _dataset_episodes(cfg: RecoverflyConfig, split: str = "train", limit: int = 64):
    """Episodes of the prepared dataset, or None (benchmarks then use a synthetic city)."""
    from recoverfly.data.prepare import load_dataset
    from recoverfly.errors import UserError

    try:
        return load_dataset(cfg).split(split)[:limit]
    except UserError:
        return None


def bench_env(cfg: RecoverflyConfig, console: Console | None = None) -> dict:
    from recoverfly.sim.bench import bench_env as run, format_bench

    console = console or Console()
    episodes = _dataset_episodes(cfg)
    console.print("dataset episodes" if episodes else "synthetic 100-building city (no dataset prepared)")
    result = run(cfg, episodes)
    console.print(format_bench(result))
    return result


def bench_policy(cfg: RecoverflyConfig, console: Console | None = None) -> dict:
    from recoverfly.policy.bench import bench_policy as run, format_bench
    from recoverfly.rl.loop import configure_torch

    configure_torch(cfg.run.threads)
    console = console or Console()
    result = run(cfg)
    console.print(format_bench(result))
    return result


def bench_train(cfg: RecoverflyConfig, console: Console | None = None, epochs: int = 2) -> dict:
    """Rollout env-steps/s with the policy in the loop, PPO update tokens/s, time shares."""
    import tempfile
    from pathlib import Path

    import torch

    from recoverfly.policy.model import enable_lora
    from recoverfly.rl.bc import build_initial_policy
    from recoverfly.rl.loop import TrainLoop, configure_torch
    from recoverfly.rl.optim import split_params
    from recoverfly.rl.ppo import ppo_update
    from recoverfly.rl.rollout import Collector
    from recoverfly.rl.trainer import reference_fn
    from recoverfly.sim.vector import VectorEnv

    configure_torch(cfg.run.threads)
    console = console or Console()
    episodes = _dataset_episodes(cfg)
    scene_lookup = object_builder = None
    if not episodes:
        from recoverfly.sim.testing import city_episodes, fixture_object, fixture_scene

        episodes, scene_lookup, object_builder = city_episodes(16), fixture_scene, fixture_object
    policy = build_initial_policy(cfg, episodes)
    if cfg.ppo.finetune == "lora":
        enable_lora(policy, cfg.policy.lora)
    queue = iter(range(10**9))

    def next_task():
        return episodes[next(queue) % len(episodes)], False

    factory = lambda num_envs, episode_source: VectorEnv(cfg, num_envs=num_envs, num_workers=cfg.run.num_workers,
                                                        episode_source=episode_source, scene_lookup=scene_lookup,
                                                        object_builder=object_builder)
    reference = reference_fn(policy, cfg)
    gen = torch.Generator().manual_seed(0)
    collector = Collector(policy, factory, cfg.ppo.num_envs, cfg.ppo.temperature, gen)
    with tempfile.TemporaryDirectory() as tmp:
        loop = TrainLoop(policy, Path(tmp), split_params(policy),
                         {"policy": cfg.ppo.policy_lr, "value": cfg.ppo.value_lr}, 0.0, cfg.ppo.grad_clip, 0, epochs, 1.0)
        roll_s = update_s = 0.0
        steps = tokens = 0
        for _ in range(epochs):
            t0 = time.perf_counter()
            rollout = collector.collect_epoch(next_task, cfg.ppo.global_batch, cfg.ppo.rollout, cfg.ppo.gamma,
                                              cfg.ppo.lam)
            t1 = time.perf_counter()
            metrics = ppo_update(policy, rollout, cfg, loop.step, gen, reference=reference)
            update_s += time.perf_counter() - t1
            roll_s += t1 - t0
            steps += len(rollout.transitions)
            tokens += int(sum(int(t.mask.sum()) for t in rollout.transitions)) * metrics["passes"]
    collector.close()
    total = roll_s + update_s
    result = {
        "rollout_env_steps_per_s": steps / roll_s,
        "update_tokens_per_s": tokens / update_s,
        "share_env": collector.timings["env_s"] / total,
        "share_policy_inference": collector.timings["policy_s"] / total,
        "share_update": update_s / total,
        "share_other": max(0.0, 1 - (collector.timings["env_s"] + collector.timings["policy_s"] + update_s) / total),
        "transitions": steps,
    }
    console.print(
        f"rollout        {result['rollout_env_steps_per_s']:.0f} env steps/s ({cfg.ppo.num_envs} envs, policy in the loop)\n"
        f"PPO update     {result['update_tokens_per_s']:.0f} action tokens/s\n"
        f"time shares    env {100 * result['share_env']:.0f}%  policy inference {100 * result['share_policy_inference']:.0f}%  "
        f"update {100 * result['share_update']:.0f}%  other {100 * result['share_other']:.0f}%"
    )
    return result
