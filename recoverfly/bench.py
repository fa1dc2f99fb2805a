"""`recoverfly bench env|policy|evaluate|train|pretrain`: measured speed figures, printed (never asserted).

Each benchmark measures its baseline in the same run, so the printed ratios compare like
with like on whatever machine runs them.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from rich.console import Console

from recoverfly.config import RecoverflyConfig
from recoverfly.errors import UserError


def _dataset_episodes(cfg: RecoverflyConfig, split: str = "train", limit: int = 64):
    """Episodes of the prepared dataset, or None (benchmarks then use a synthetic city)."""
    from recoverfly.data.prepare import load_dataset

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


def bench_evaluate(cfg: RecoverflyConfig, policy: str | None = None, console: Console | None = None,
                   turns: int = 2) -> dict:
    """`evaluate`'s env steps/s with the policy in the loop against the same episodes replayed
    without it (`eval.bench`), on the configured splits, seeds and `eval.max_episodes`."""
    from recoverfly.data.prepare import load_dataset
    from recoverfly.eval.agents import make_agent
    from recoverfly.eval.bench import bench_evaluate as run, format_bench
    from recoverfly.eval.evaluate import eval_jobs, eval_splits

    console = console or Console()
    jobs = eval_jobs(cfg, load_dataset(cfg))
    result = run(cfg, make_agent(cfg, policy), jobs, turns)
    console.print(format_bench(result, " + ".join(eval_splits(cfg))), soft_wrap=True)
    return result


def _compute_lines(result: dict) -> str:
    """The FLOP/s, share-of-peak, FLOPs-per-item and peak-memory lines of a learner benchmark."""
    return (
        f"{result['step_name']:<14} {result['achieved_flops_per_s'] / 1e9:.1f} GFLOP/s achieved, "
        f"{100 * result['share_of_peak']:.0f}% of the fp32 matmul peak {result['matmul_peak_flops_per_s'] / 1e9:.1f} "
        f"GFLOP/s ({result['threads']} threads, same run)\n"
        f"FLOPs          {result['flops_per_item'] / 1e6:.1f} MFLOP per {result['item']} "
        f"(matmul, conv, attention; forward + backward)\n"
        f"peak RSS       {result['peak_rss_mib']:.0f} MiB main process, {result['peak_rss_children_mib']:.0f} MiB largest worker"
    )


def _peaks(policy) -> dict:
    """The matmul peak at a large square shape and at the model's token x hidden shapes."""
    from recoverfly.perf import matmul_peak

    hidden = policy.backbone.get_input_embeddings().weight.shape[1]
    inter = getattr(policy.backbone.config, "intermediate_size", 4 * hidden)
    return matmul_peak(((1024, 1024, 1024), (1184, hidden, hidden), (1184, hidden, inter)))


def _compute_fields(policy, step_name: str, item: str, flops_per_item: float, items: int, seconds: float) -> dict:
    """The compute and memory figures of a learner benchmark (`bench train` and `bench
    pretrain` alike): FLOPs per item, the FLOP/s its `items` in `seconds` achieved against the
    matmul peak measured in the same run, the threads, the peak RSS."""
    from recoverfly.perf import peak_rss_mib

    peaks = _peaks(policy)
    rss = peak_rss_mib()
    achieved = flops_per_item * items / seconds
    return {
        "step_name": step_name,
        "item": item,
        "flops_per_item": flops_per_item,
        "achieved_flops_per_s": achieved,
        "matmul_peak_flops_per_s": peaks["peak"],
        "matmul_flops_per_s": peaks["flops_per_s"],
        "share_of_peak": achieved / peaks["peak"],
        "threads": peaks["threads"],
        "peak_rss_mib": rss["self"],
        "peak_rss_children_mib": rss["children"],
    }


class _BackwardOnly:
    """A `TrainLoop` stand-in for counting an update's FLOPs: the backward passes, no
    optimizer step (its cost stays out, as the counter's overhead stays out of the timings)."""

    def __init__(self, model) -> None:
        self.model = model

    def accumulate(self, loss) -> None:
        loss.backward()

    def apply(self, frozen=()) -> float:
        self.model.zero_grad(set_to_none=True)
        return 0.0

    def schedule_step(self) -> None:
        pass

    def lrs(self) -> dict:
        return {}


def time_shares(env_s: float, policy_s: float, rollout_s: float, update_s: float) -> dict[str, float]:
    """Shares of the epoch's wall time (rollout + update): the env and the policy's inference
    (both inside the rollout), the update, and the rest of the rollout (the collector itself)."""
    total = rollout_s + update_s
    return {"share_env": env_s / total, "share_policy_inference": policy_s / total, "share_update": update_s / total,
            "share_other": max(0.0, rollout_s - env_s - policy_s) / total}


BENCH_TRAIN_TASKS = ("all", "first")  # `bench_train`'s task draws


def bench_train(cfg: RecoverflyConfig, console: Console | None = None, epochs: int = 2, tasks: str = "all",
                policy_dir: str | None = None) -> dict:
    """Rollout env-steps/s with the policy in the loop, PPO update tokens/s, time shares, the
    update's FLOP/s against the matmul peak, FLOPs per transition and peak memory.

    `tasks`: "all" plays the train split's tasks in a seeded shuffle, so the slots move between
    its scenes as a stage's do (building or reusing their worlds); "first" its first 64 tasks,
    which on a prepared dataset lie in one scene (what this bench played before issue 12's
    ninth round). `policy_dir`: a checkpoint to start from, as `train --init` does (a trained
    policy flies episodes as long as a stage's; a fresh one, the default, crashes within a few
    steps, so its slots reset far more often)."""
    import copy

    import torch

    from recoverfly.perf import count_flops
    from recoverfly.policy.checkpoint import load_policy
    from recoverfly.rl.bc import build_initial_policy
    from recoverfly.rl.loop import TrainLoop, configure_torch
    from recoverfly.rl.optim import split_params
    from recoverfly.rl import log_keys
    from recoverfly.rl.ppo import planned_optimizer_steps, ppo_update
    from recoverfly.rl.rollout import Collector
    from recoverfly.rl.reference import Reference
    from recoverfly.rl.trainer import prepare_finetune
    from recoverfly.sim.vector import VectorEnv

    configure_torch(cfg.run.threads)
    console = console or Console()
    episodes = _dataset_episodes(cfg, limit=None if tasks == "all" else 64)
    scene_lookup = object_builder = None
    if not episodes:
        from recoverfly.sim.testing import city_episodes, fixture_object, fixture_scene

        episodes, scene_lookup, object_builder = city_episodes(16), fixture_scene, fixture_object
    elif tasks == "all":
        import numpy as np

        episodes = [episodes[i] for i in np.random.default_rng(0).permutation(len(episodes))]
    policy = load_policy(policy_dir, cfg) if policy_dir else build_initial_policy(cfg, episodes)
    prepare_finetune(policy, cfg)
    console.print(f"tasks          {len(episodes)} train tasks in {len({ep.scene for ep in episodes})} scene(s), in turn; "
                  f"{'the policy of ' + policy_dir if policy_dir else 'a fresh policy'}")
    queue = iter(range(10**9))

    def next_task():
        return episodes[next(queue) % len(episodes)], False

    factory = lambda num_envs, episode_source: VectorEnv(cfg, num_envs=num_envs, num_workers=cfg.run.num_workers,
                                                        episode_source=episode_source, scene_lookup=scene_lookup,
                                                        object_builder=object_builder, groups=cfg.ppo.pipeline_stages)

    reference = Reference(policy, cfg)

    gen = torch.Generator().manual_seed(0)
    collector = Collector(policy, factory, cfg.ppo.num_envs, cfg.ppo.temperature, gen)
    with tempfile.TemporaryDirectory() as tmp:
        loop = TrainLoop(policy, Path(tmp), split_params(policy),
                         {"policy": cfg.ppo.policy_lr, "value": cfg.ppo.value_lr}, 0.0, cfg.ppo.grad_clip, 0,
                         planned_optimizer_steps(cfg), 1.0)
        roll_s = update_s = 0.0
        steps = tokens = 0
        collector.venv().busy_seconds()  # from here on: the envs' own time, per backend
        for _ in range(epochs):
            t0 = time.perf_counter()
            rollout = collector.collect_epoch(next_task, cfg.ppo.rollout_batch, cfg.ppo.rollout, cfg.ppo.gamma,
                                              cfg.ppo.lam)
            t1 = time.perf_counter()
            metrics = ppo_update(policy, rollout.buffer, cfg, loop, gen, reference=reference)
            update_s += time.perf_counter() - t1
            roll_s += t1 - t0
            steps += len(rollout)
            tokens += int(rollout.buffer.mask.sum()) * metrics[log_keys.PASSES]
        busy = collector.venv().busy_seconds()
    collector.close()
    # The FLOPs of one update, counted on a copy over the last rollout (the counter's own
    # overhead stays out of the timed updates); every update has the same work per transition.
    twin = copy.deepcopy(policy)
    flops, _ = count_flops(lambda: ppo_update(twin, rollout.buffer, cfg, _BackwardOnly(twin),
                                              torch.Generator().manual_seed(0), reference=Reference(twin, cfg)))
    result = {
        "rollout_env_steps_per_s": steps / roll_s,
        "update_tokens_per_s": tokens / update_s,
        **time_shares(collector.timings["env_s"], collector.timings["policy_s"], roll_s, update_s),
        # the simulator's own share: each env backend's time inside its envs over the wall time
        # (with pipeline stages the main process waits less than the envs work)
        "env_busy_shares": [b / (roll_s + update_s) for b in busy],
        "pipeline_stages": cfg.ppo.pipeline_stages,
        "transitions": steps,
        **_compute_fields(policy, "PPO update", "transition", flops / max(1, len(rollout)), steps, update_s),
    }
    console.print(
        f"rollout        {result['rollout_env_steps_per_s']:.0f} env steps/s ({cfg.ppo.num_envs} envs, policy in the loop)\n"
        f"PPO update     {result['update_tokens_per_s']:.0f} action tokens/s\n"
        f"time shares    env {100 * result['share_env']:.0f}%  policy inference {100 * result['share_policy_inference']:.0f}%  "
        f"update {100 * result['share_update']:.0f}%  other {100 * result['share_other']:.0f}% (the main process: "
        f"waiting for the envs, sampling, updating, the rest)\n"
        f"env busy       {', '.join(f'{100 * b:.0f}%' for b in result['env_busy_shares'])} of the wall time inside "
        f"the envs, per env backend ({cfg.ppo.pipeline_stages} pipeline stage(s), {cfg.run.num_workers} workers)\n"
        + _compute_lines(result),
        soft_wrap=True,
    )
    return result


def bench_pretrain(cfg: RecoverflyConfig, console: Console | None = None, episodes: int = 16) -> dict:
    """Behaviour cloning's two costs on `episodes` train episodes: rendering the demonstrations
    (in `run.num_workers` env workers) and one epoch of BC steps, with the BC step's FLOP/s
    against the matmul peak, FLOPs per sample, the time shares and peak memory."""
    import copy

    import numpy as np
    import torch

    from recoverfly.perf import count_flops
    from recoverfly.policy.model import enable_lora
    from recoverfly.rl.bc import _bc_step, bc_epoch, build_initial_policy, demonstration_env, render_demonstrations
    from recoverfly.rl.loop import TrainLoop, configure_torch
    from recoverfly.rl.optim import split_params

    configure_torch(cfg.run.threads)
    console = console or Console()
    eps = _dataset_episodes(cfg, limit=episodes)
    scene_lookup = object_builder = None
    if not eps:
        from recoverfly.sim.testing import city_episodes, fixture_object, fixture_scene

        eps, scene_lookup, object_builder = city_episodes(episodes), fixture_scene, fixture_object
    policy = build_initial_policy(cfg, eps)
    if cfg.bc.train == "lora":
        enable_lora(policy, cfg.policy.lora)
    t0 = time.perf_counter()
    with demonstration_env(cfg, scene_lookup, object_builder) as venv:
        t1 = time.perf_counter()
        samples = render_demonstrations(cfg, eps, policy.grammar, policy.tokenizer.pad_token_id,
                                        np.random.default_rng(cfg.run.seed), venv=venv)
        render_s = time.perf_counter() - t1
    gen = torch.Generator().manual_seed(cfg.run.seed)
    with tempfile.TemporaryDirectory() as tmp:
        steps = -(-len(samples) // cfg.bc.batch_size)
        loop = TrainLoop(policy, Path(tmp), {"policy": split_params(policy)["policy"], "value": []},
                         {"policy": cfg.bc.lr, "value": 0.0}, cfg.bc.weight_decay, cfg.bc.grad_clip, 0, steps, 1.0)
        t3 = time.perf_counter()
        bc_epoch(policy, samples, loop, cfg.bc.batch_size, gen)
        train_s = time.perf_counter() - t3
    total = time.perf_counter() - t0
    # FLOPs of one full batch's forward + backward, counted on a copy
    twin = copy.deepcopy(policy)
    idx = list(range(min(cfg.bc.batch_size, len(samples))))
    flops, _ = count_flops(lambda: _bc_step(twin, samples, idx, grad=True)[0].backward())
    result = {
        "episodes": len(eps),
        "samples": len(samples),
        "render_samples_per_s": len(samples) / render_s,
        "bc_samples_per_s": len(samples) / train_s,
        "share_render": render_s / total,
        "share_bc_step": train_s / total,
        "share_other": max(0.0, 1 - (render_s + train_s) / total),
        "workers": cfg.run.num_workers,
        **_compute_fields(policy, "BC step", "sample", flops / len(idx), len(samples), train_s),
    }
    console.print(
        f"render         {result['render_samples_per_s']:.1f} demonstration samples/s ({len(samples)} samples of "
        f"{len(eps)} episodes, {cfg.run.num_workers} workers)\n"
        f"BC step        {result['bc_samples_per_s']:.1f} samples/s (batch {cfg.bc.batch_size})\n"
        f"time shares    render {100 * result['share_render']:.0f}%  BC step {100 * result['share_bc_step']:.0f}%  "
        f"other {100 * result['share_other']:.0f}%\n"
        + _compute_lines(result),
        soft_wrap=True,
    )
    return result
