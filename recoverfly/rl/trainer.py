"""`recoverfly train --stage 1|2`: RecoverFly RL post-training of one curriculum stage.

Stage 1 starts from the behaviour-cloned policy (`init/`), samples scenes with the stage-1
sampler (empirical by default) and seeds the failure pool with the initial policy's failures
(the paper's cold start). Stage 2 starts from the merged stage-1 policy, which becomes its KL
reference, carries the failure pool over and samples with the stage-2 sampler (quota).

With LoRA (the paper's setting) a fresh zero-initialised adapter is trained over the frozen
start policy, so the adapter-disabled model *is* the reference and the KL is 0 at the start.
A start checkpoint that carries its own unmerged adapter has it continued (`ppo.adapter:
continue`, the paper's App. A.2) with a frozen copy of it as the reference: KL 0 again.
"""

from __future__ import annotations

import shutil
import time
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from recoverfly.config import RecoverflyConfig
from recoverfly.errors import UserError
from recoverfly.progress import Bars
from recoverfly.rl import log_keys as K
from recoverfly.rl.distributed import init_distributed
from recoverfly.io import make_output_dir, output_lock
from recoverfly.rl.guard import check_update
from recoverfly.rl.loop import (TrainLoop, check_not_finished_elsewise, check_resumable, check_state_readable,
                                configure_torch, print_memory_report, seed_everything, state_meta)
from recoverfly.rl.reference import reference_fn
from recoverfly.rl.rollout import Collector, event_counts, mean_or_zero, sorted_counts, step_event_counts
from recoverfly.rl.run_dir import (CHECKPOINT_DIR, META_FILE, POLICY_DIR, POOL_FILE, clear_stage, finish_meta,
                                   fingerprint, is_complete, resolve_checkpoint, stage_dirs, stage_hash)

class TaskSource:
    """Fresh tasks from the scene sampler, replays from the failure pool, mixed at ratio eta.

    `replay.scope: scene` (the paper's reading): at each reset the sampler's next selection
    fixes the scene; a replay slot then replays an active pool entry of that scene (the
    selection is not played) or, with none, plays the selection fresh. So every episode,
    replay or not, follows the curriculum's scene distribution. `pool`: a replay slot draws
    from the whole active pool and does not consume a selection (its scene mix is the pool's).

    Under torchrun the scene sampler is one stream for all ranks: every rank runs the same
    sampler with the same seed (`sampler_rng`) and rank r takes selections r, r + W, r + 2W, ...
    so no two ranks play the same selection and a cycle's counts hold over the ranks together.
    `rng` (per rank) draws the replays; on a single rank the two are one generator.
    """

    def __init__(self, cfg: RecoverflyConfig, episodes: dict, sampler, pool, rng: np.random.Generator,
                 fresh_cap: int | None = None, rank: int = 0, world_size: int = 1,
                 sampler_rng: np.random.Generator | None = None) -> None:
        from recoverfly.rl.replay import EpisodeMixer

        self.episodes, self.sampler, self.pool, self.rng = episodes, sampler, pool, rng
        self.sampler_rng = rng if sampler_rng is None else sampler_rng
        self.rank, self.world_size = rank, world_size
        self.mixer = EpisodeMixer(cfg.replay.eta if cfg.replay.enabled else 0.0)
        self.scope = cfg.replay.scope
        self.fresh_cap = fresh_cap
        self.fresh = 0
        self.replays = 0

    @property
    def exhausted(self) -> bool:
        return self.fresh_cap is not None and self.fresh >= self.fresh_cap

    def _selection(self) -> str:
        """This rank's next selection of the shared sampler stream."""
        dealt = [self.sampler.next(self.sampler_rng) for _ in range(self.world_size)]
        return dealt[self.rank]

    def next_fresh(self):
        self.fresh += 1
        return self.episodes[self._selection()], False

    def _replay(self, scene: str | None):
        self.replays += 1
        return self.episodes[self.pool.sample(1, self.rng, scene=scene)[0]], True

    def __call__(self):
        if self.exhausted:
            return None
        if self.scope == "pool":
            if self.mixer.next(self.pool.has_active()) == "replay":
                return self._replay(None)
            return self.next_fresh()
        task_id = self._selection()
        scene = self.episodes[task_id].scene
        if self.mixer.next(self.pool.has_active(scene)) == "replay":
            return self._replay(scene)
        self.fresh += 1
        return self.episodes[task_id], False

    def state_dict(self) -> dict:
        return {"sampler": self.sampler.state_dict(), "mixer": self.mixer.state_dict(),
                "rng": self.rng.bit_generator.state, "sampler_rng": self.sampler_rng.bit_generator.state,
                "fresh": self.fresh, "replays": self.replays}

    def load_state_dict(self, state: dict) -> None:
        self.sampler.load_state_dict(state["sampler"])
        self.mixer.load_state_dict(state["mixer"])
        self.rng.bit_generator.state = state["rng"]
        if self.sampler_rng is not self.rng:
            self.sampler_rng.bit_generator.state = state["sampler_rng"]
        self.fresh, self.replays = state["fresh"], state["replays"]


def update_pool(pool, outcomes) -> None:
    """Failed fresh tasks enter (or re-enter) the pool; replays are solved or count an attempt."""
    for o in outcomes:
        failure = None if o.success else o.termination
        if o.replay:
            if o.task_id in pool:
                pool.record_replay(o.task_id, o.success, failure)
        else:
            pool.record_fresh(o.task_id, o.scene, o.success, failure)


def make_sampler_for(cfg: RecoverflyConfig, name: str, train_episodes):
    from recoverfly.rl.curriculum import group_by_scene, make_sampler

    return make_sampler(name, group_by_scene(train_episodes), quota=cfg.curriculum.quota,
                        rare_threshold=cfg.curriculum.rare_threshold)


def prepare_finetune(policy, cfg: RecoverflyConfig) -> None:
    """What RL trains: the start policy's own adapter (`ppo.adapter: continue`, when it has one),
    a fresh zero-init adapter over the merged start policy, or every weight (`ppo.finetune: full`)."""
    from recoverfly.policy.model import continue_adapter, enable_lora, merge_lora

    if cfg.ppo.finetune == "lora":
        if policy.has_adapter and cfg.ppo.adapter == "continue":
            continue_adapter(policy)
        else:
            enable_lora(merge_lora(policy), cfg.policy.lora)
    else:
        merge_lora(policy)
        policy.set_full_finetune()


def train_stage(cfg: RecoverflyConfig, stage: int, init: Path | None = None, out: Path | None = None,
                resume: bool = False, stop_after: int | None = None, progress: bool = True, venv_factory=None,
                restart_stale: bool = False, must_resume: bool = False) -> Path:
    """Train one stage; returns the stage directory (holding `policy/`, log.jsonl, replay_pool.json).

    `must_resume` (the CLI's --resume) refuses to start afresh where there is nothing to resume."""
    out_dir = make_output_dir(stage_dirs(cfg, stage, init, out)[1])
    with output_lock(out_dir, f"train --stage {stage}"):
        return _train_stage(cfg, stage, init, out_dir, resume or must_resume, stop_after, progress, venv_factory,
                            restart_stale, must_resume)


def _train_stage(cfg: RecoverflyConfig, stage: int, init: Path | None, out: Path, resume: bool,
                 stop_after: int | None, progress: bool, venv_factory, restart_stale: bool,
                 must_resume: bool) -> Path:
    """`train_stage` with its output directory locked."""
    from recoverfly.data.prepare import load_dataset
    from recoverfly.policy.checkpoint import load_policy, save_policy
    from recoverfly.rl.optim import split_params
    from recoverfly.rl.ppo import planned_optimizer_steps, ppo_update, rank_batches
    from recoverfly.rl.replay import FailurePool
    from recoverfly.sim.vector import VectorEnv

    sampler_name = cfg.curriculum.stage1 if stage == 1 else cfg.curriculum.stage2
    if sampler_name is None:
        raise UserError("curriculum.stage2 is null: this config trains a single stage (run `train --stage 1` only)")
    init_dir, out = stage_dirs(cfg, stage, init, out)
    start = resolve_checkpoint(init_dir, "recoverfly pretrain" if stage == 1 else "recoverfly train --stage 1")
    meta = {"stage": stage, "init": str(start.resolve()), "init_config": fingerprint(start), "config": stage_hash(cfg)}
    if is_complete(out, meta):
        return out
    if restart_stale and state_meta(out) not in (None, meta):
        clear_stage(out)
    if not restart_stale:
        check_not_finished_elsewise(out, meta, f"stage-{stage} run", META_FILE)
        check_state_readable(out)
    if must_resume:
        check_resumable(out, f"stage-{stage} run")
    dist = init_distributed(cfg.run.device)
    configure_torch(cfg.run.threads)
    out.mkdir(parents=True, exist_ok=True)
    if dist.is_main:
        cfg.save(out)
    base_seed = cfg.run.seed + 1000 * stage
    seed_everything(base_seed)  # the same on every rank: identical weights, incl. the LoRA init
    dataset = load_dataset(cfg)
    train_eps = dataset.split("train")
    episodes = {ep.id: ep for ep in train_eps}

    policy = load_policy(start, cfg, device=dist.device)
    prepare_finetune(policy, cfg)
    if dist.is_main:
        print_memory_report(policy, dist.device)
    seed = base_seed + dist.rank  # each rank collects its own rollouts
    reference = reference_fn(policy, cfg)
    schedule_steps = cfg.ppo.rollout_epochs if cfg.ppo.lr_schedule_unit == "epoch" else planned_optimizer_steps(cfg)
    loop = TrainLoop(policy, out, split_params(policy),
                     {"policy": cfg.ppo.policy_lr, "value": cfg.ppo.value_lr}, cfg.ppo.weight_decay,
                     cfg.ppo.grad_clip, cfg.ppo.warmup_steps, schedule_steps, cfg.ppo.schedule_decay, dist,
                     tensorboard=cfg.run.tensorboard)

    pool = FailurePool(max_attempts=cfg.replay.max_attempts)
    carried = [d / POOL_FILE for d in (start, start.parent) if (d / POOL_FILE).is_file()]
    if stage == 2 and carried:
        pool = FailurePool.load(carried[0], max_attempts=cfg.replay.max_attempts)
    rng = np.random.default_rng(seed)
    source = TaskSource(cfg, episodes, make_sampler_for(cfg, sampler_name, train_eps), pool, rng,
                        fresh_cap=_fresh_cap(cfg, len(train_eps), dist.world_size), rank=dist.rank,
                        world_size=dist.world_size, sampler_rng=np.random.default_rng(base_seed) if dist.enabled else None)
    torch_gen = torch.Generator().manual_seed(seed)
    factory = venv_factory or (lambda num_envs, episode_source: VectorEnv(
        cfg, num_envs=num_envs, num_workers=cfg.run.num_workers, episode_source=episode_source))
    collector = Collector(policy, factory, cfg.ppo.num_envs, cfg.ppo.temperature, torch_gen)

    rank_batch, _, _ = rank_batches(cfg, dist.world_size)
    if cfg.ppo.rollout == "steps" and rank_batch % cfg.ppo.num_envs:
        raise UserError(f"ppo.rollout_batch {cfg.ppo.rollout_batch} over {dist.world_size} ranks gives {rank_batch} "
                        f"transitions per rank, not a multiple of ppo.num_envs {cfg.ppo.num_envs} (rollout=steps)")
    if cfg.ppo.global_batch % dist.world_size:
        raise UserError(f"ppo.global_batch {cfg.ppo.global_batch} does not split evenly over {dist.world_size} ranks")
    try:  # the envs (and their worker processes) close however the stage ends
        start_epoch = 0
        extra = loop.resume_or_start(resume, meta, f"stage-{stage} run")
        if extra is not None:
            if len(extra["ranks"]) != dist.world_size:
                raise UserError(f"{out}: the interrupted stage-{stage} run used {len(extra['ranks'])} ranks; "
                                f"resume it with the same number (now {dist.world_size})")
            start_epoch = extra["epoch"]  # a run its budget ended plays an empty epoch, then finishes
            mine = extra["ranks"][dist.rank]  # each rank continues its own streams
            source.load_state_dict(mine["source"])
            pool = FailurePool.from_json(extra["pool"], max_attempts=cfg.replay.max_attempts)
            source.pool = pool
            torch_gen.set_state(mine["torch_gen"])
            collector.load_state_dict(mine.get("collector"), episodes)
        elif stage == 1 and cfg.replay.enabled and cfg.replay.seed_episodes > 0:
            _seed_pool(cfg, collector, source, pool, dist)
        with Bars(progress and dist.is_main) as bars:
            bar = bars.add(f"stage {stage}", cfg.ppo.rollout_epochs, start_epoch)
            for epoch in range(start_epoch, cfg.ppo.rollout_epochs):
                t0 = time.perf_counter()
                rollout = collector.collect_epoch(source, rank_batch, cfg.ppo.rollout, cfg.ppo.gamma, cfg.ppo.lam)
                t_roll = time.perf_counter() - t0
                if min(dist.gather(len(rollout))) == 0:  # a rank had no task left to play
                    break
                outcomes = [o for part in dist.gather(rollout.outcomes) for o in part]
                step_events = _sum_counts(dist.gather(step_event_counts(rollout.buffer)))
                update_pool(pool, outcomes)
                _even_out(rollout, dist)
                metrics = ppo_update(policy, rollout.buffer, cfg, loop, torch_gen, reference,
                                     world_size=dist.world_size, value_only=epoch < cfg.ppo.critic_warmup_epochs)
                check_update(policy, rollout.buffer, cfg.ppo.temperature, f"in update {epoch + 1}")  # before saving
                record = {
                    K.UPDATE: epoch + 1, K.STAGE: stage, K.ENV_STEPS: len(rollout) * dist.world_size,
                    K.EPISODES: len(outcomes), K.MEAN_RETURN: mean_or_zero(o.ret for o in outcomes),
                    K.SUCCESS_RATE: mean_or_zero(o.success for o in outcomes),
                    K.REPLAY_SUCCESS_RATE: mean_or_zero(o.success for o in outcomes if o.replay),
                    K.REPLAY_SHARE: mean_or_zero(o.replay for o in outcomes),
                    K.EVENTS: event_counts(outcomes), K.STEP_EVENTS: step_events,
                    K.INVALID_ACTIONS: rollout.invalid_actions,
                    **{K.POOL_STATES[state]: n for state, n in pool.counts().items()},
                    K.SCENE_MIX: sorted_counts(o.scene for o in outcomes),
                    K.FRESH_TASKS: source.fresh, K.REPLAYED_TASKS: source.replays,
                    K.BUDGET_SHARE: (source.fresh + source.replays) * dist.world_size / max(1, len(train_eps)),
                    K.ROLLOUT_S: round(t_roll, 3), K.UPDATE_S: round(time.perf_counter() - t0 - t_roll, 3),
                    **metrics,
                }
                loop.log(record)
                ranks = dist.gather({"source": source.state_dict(), "torch_gen": torch_gen.get_state(),
                                     "collector": collector.state_dict()})
                if dist.is_main:  # evaluable while the stage runs or after a kill; the state below resumes
                    save_policy(policy, out / CHECKPOINT_DIR, extra={"stage": stage, "epoch": epoch + 1,
                                                                     "init": str(start)}, config=cfg)
                loop.save_state({"epoch": epoch + 1, "meta": meta, "pool": pool.to_json(), "ranks": ranks})
                bars.advance(bar, info=f"SR {100 * record[K.SUCCESS_RATE]:.0f}%  return {record[K.MEAN_RETURN]:+.2f}  "
                                       f"kl_ref {record[K.KL_REF]:.4f}  pool {pool.counts()}")
                if stop_after is not None and epoch + 1 >= stop_after and epoch + 1 < cfg.ppo.rollout_epochs:
                    return out
                if all(dist.gather(source.exhausted)):  # the fresh-task budget of this stage is used
                    break
    finally:
        collector.close()
    _check_ranks_agree(dist, policy, pool)
    if dist.is_main:
        pool.save(out / POOL_FILE)
        # The adapter is kept unmerged (a peft adapter over `start`) and merged into the saved policy:
        # stage 2 starts from, and is anchored to, this merged policy, as evaluation reads it.
        save_policy(policy, out / POLICY_DIR, extra={"stage": stage, "init": str(start)}, config=cfg, merge_over=start)
        finish_meta(out, meta)
        shutil.rmtree(out / CHECKPOINT_DIR, ignore_errors=True)  # superseded by policy/
    dist.barrier()
    return out


def _check_ranks_agree(dist, policy, pool) -> None:
    """Under torchrun every rank must end with the same weights and the same failure pool."""
    import hashlib
    import json

    if not dist.enabled:
        return
    digest = hashlib.sha256()
    for name, p in sorted(policy.named_parameters()):
        digest.update(name.encode())
        digest.update(p.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
    mine = (digest.hexdigest(), json.dumps(pool.to_json(), sort_keys=True))
    every = dist.gather(mine)
    if any(other != every[0] for other in every):
        raise RuntimeError("torchrun ranks disagree on the weights or the failure pool at the end of the stage")


def _seed_pool(cfg: RecoverflyConfig, collector: Collector, source: TaskSource, pool, dist) -> None:
    """Cold start: the initial policy's failures on fresh training tasks seed the pool."""
    remaining = cfg.replay.seed_episodes // dist.world_size
    count = {"n": 0}

    def seed_task():
        if count["n"] >= remaining:
            return None
        count["n"] += 1
        return source.next_fresh()

    rollout = collector.collect(seed_task, min_transitions=10**9, gamma=cfg.ppo.gamma, lam=cfg.ppo.lam)
    outcomes = [o for part in dist.gather(rollout.outcomes) for o in part]
    update_pool(pool, outcomes)
    source.fresh = 0  # seeding is not part of the training budget


def _fresh_cap(cfg: RecoverflyConfig, n_train: int, world_size: int) -> int | None:
    """This rank's fresh tasks for one stage: the paper's budget split over stages and ranks."""
    from recoverfly.rl.curriculum import fresh_task_budget

    if cfg.ppo.fresh_fraction is None:
        return None
    stages = 1 if cfg.curriculum.stage2 is None else 2
    return max(1, fresh_task_budget(n_train, cfg.ppo.fresh_fraction) // (stages * world_size))


def _even_out(rollout, dist) -> None:
    """Under torchrun every rank must take the same number of optimiser steps."""
    if not dist.enabled:
        return
    rollout.buffer.truncate(min(dist.gather(len(rollout))))


def _sum_counts(parts: list[dict[str, int]]) -> dict[str, int]:
    return dict(sorted(sum(map(Counter, parts), Counter()).items()))

