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

import hashlib
import json
import shutil
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from recoverfly.config import RecoverflyConfig
from recoverfly.data.prepare import load_dataset
from recoverfly.errors import UserError
from recoverfly.io import make_output_dir, output_lock
from recoverfly.policy.checkpoint import load_policy, save_policy
from recoverfly.policy.model import continue_adapter, enable_lora, merge_lora
from recoverfly.progress import Bars
from recoverfly.rl import log_keys as K
from recoverfly.rl.curriculum import fresh_task_budget, group_by_scene, make_sampler
from recoverfly.rl.distributed import init_distributed
from recoverfly.rl.guard import check_update
from recoverfly.rl.loop import (TrainLoop, check_not_finished_elsewise, check_resumable, check_state_readable,
                                configure_torch, print_memory_report, seed_everything, state_meta)
from recoverfly.rl.optim import split_params
from recoverfly.rl.ppo import planned_optimizer_steps, ppo_update, rank_batches
from recoverfly.rl.reference import Reference
from recoverfly.rl.replay import EpisodeMixer, FailurePool
from recoverfly.rl.rollout import (Collector, EpisodeOutcome, Rollout, event_counts, mean_or_zero, sorted_counts,
                                   step_event_counts)
from recoverfly.rl.run_dir import (CHECKPOINT_DIR, META_FILE, POLICY_DIR, POOL_FILE, clear_stage, finish_meta,
                                   fingerprint, is_complete, resolve_checkpoint, stage_dirs, stage_hash)
from recoverfly.sim.vector import VectorEnv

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
    return make_sampler(name, group_by_scene(train_episodes), quota=cfg.curriculum.quota,
                        rare_threshold=cfg.curriculum.rare_threshold)


def prepare_finetune(policy, cfg: RecoverflyConfig) -> None:
    """What RL trains: the start policy's own adapter (`ppo.adapter: continue`, when it has one),
    a fresh zero-init adapter over the merged start policy, or every weight (`ppo.finetune: full`)."""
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
    """One curriculum stage as the paper trains it (its output directory locked): set up or
    resume, seed the failure pool, then per rollout epoch collect, update, record, save."""
    start, meta = _stage_start(cfg, stage, init, out, restart_stale, must_resume)
    if start is None:  # finished before, with this config and start policy
        return out
    run = StageRun(cfg, stage, start, meta, out, venv_factory, report_memory=progress)
    try:  # the envs (and their worker processes) close however the stage ends
        resumed_at = run.resume(resume)  # the next epoch of an interrupted run; None: a fresh start
        if resumed_at is None:
            run.seed_pool()
        first = resumed_at or 0
        with Bars(progress and run.dist.is_main) as bars:
            bar = bars.add(f"stage {stage}", cfg.ppo.rollout_epochs, first)
            for epoch in range(first, cfg.ppo.rollout_epochs):
                t0 = time.perf_counter()
                played = run.collect()
                t_collect = time.perf_counter() - t0
                if played is None:  # a rank had no task left to play
                    break
                metrics = run.update(epoch, played.rollout)
                record = run.record(epoch, played, metrics, t_collect, time.perf_counter() - t0 - t_collect)
                run.save(epoch)
                bars.advance(bar, info=f"SR {100 * record[K.SUCCESS_RATE]:.0f}%  return {record[K.MEAN_RETURN]:+.2f}  "
                                       f"kl_ref {record[K.KL_REF]:.4f}  pool {run.pool.counts()}")
                if stop_after is not None and epoch + 1 >= stop_after and epoch + 1 < cfg.ppo.rollout_epochs:
                    return out
                if run.budget_used():
                    break
    finally:
        run.collector.close()
    run.finish()
    return out


def _stage_start(cfg: RecoverflyConfig, stage: int, init: Path | None, out: Path, restart_stale: bool,
                 must_resume: bool) -> tuple[Path | None, dict]:
    """The start checkpoint and the stage's meta, or (None, meta) when the stage is already done;
    every refusal (another config's finished stage, a damaged state, nothing to resume) comes
    here, before any work."""
    if _sampler_name(cfg, stage) is None:
        raise UserError("curriculum.stage2 is null: this config trains a single stage (run `train --stage 1` only)")
    init_dir, out = stage_dirs(cfg, stage, init, out)
    start = resolve_checkpoint(init_dir, "recoverfly pretrain" if stage == 1 else "recoverfly train --stage 1")
    meta = {"stage": stage, "init": str(start.resolve()), "init_config": fingerprint(start), "config": stage_hash(cfg)}
    if is_complete(out, meta):
        return None, meta
    if restart_stale and state_meta(out) not in (None, meta):
        clear_stage(out)
    if not restart_stale:
        check_not_finished_elsewise(out, meta, f"stage-{stage} run", META_FILE)
        check_state_readable(out)
    if must_resume:
        check_resumable(out, f"stage-{stage} run")
    return start, meta


class StageRun:
    """What one stage's epochs share (policy, optimiser loop, failure pool, task source,
    collector, generators) and the steps of an epoch, each its own method."""

    def __init__(self, cfg: RecoverflyConfig, stage: int, start: Path, meta: dict, out: Path, venv_factory,
                 report_memory: bool = True) -> None:
        """Set up in the order that fixes the random streams (weights, LoRA init, each rank's
        rollouts), so that a seed gives the same stage in-process, in workers and resumed.
        `report_memory`: the memory line on stderr (off with the progress bars: a `run.jobs` run)."""
        self.cfg, self.stage, self.start, self.meta, self.out = cfg, stage, start, meta, out
        self.report_memory = report_memory
        self.dist = init_distributed(cfg.run.device)
        configure_torch(cfg.run.threads)
        out.mkdir(parents=True, exist_ok=True)
        if self.dist.is_main:
            cfg.save(out)
        base_seed = cfg.run.seed + 1000 * stage
        seed_everything(base_seed)  # the same on every rank: identical weights, incl. the LoRA init
        train_eps = load_dataset(cfg).split("train")
        self._set_up_learner()
        self._set_up_tasks(train_eps, base_seed, venv_factory)
        self._check_batches()

    def _set_up_learner(self) -> None:
        """The start policy with what RL trains on it, its frozen KL reference, the optimiser loop."""
        cfg, dist = self.cfg, self.dist
        self.policy = policy = load_policy(self.start, cfg, device=dist.device)
        prepare_finetune(policy, cfg)
        if dist.is_main and self.report_memory:
            print_memory_report(policy, dist.device)
        self.reference = Reference(policy, cfg)
        schedule_steps = cfg.ppo.rollout_epochs if cfg.ppo.lr_schedule_unit == "epoch" else planned_optimizer_steps(cfg)
        self.loop = TrainLoop(policy, self.out, split_params(policy),
                              {"policy": cfg.ppo.policy_lr, "value": cfg.ppo.value_lr}, cfg.ppo.weight_decay,
                              cfg.ppo.grad_clip, cfg.ppo.warmup_steps, schedule_steps, cfg.ppo.schedule_decay, dist,
                              tensorboard=cfg.run.tensorboard)

    def _set_up_tasks(self, train_eps, base_seed: int, venv_factory) -> None:
        """The failure pool (stage 2 carries stage 1's over), the curriculum's task source, the
        collector over the envs; each rank draws and samples with its own seed."""
        cfg, dist = self.cfg, self.dist
        seed = base_seed + dist.rank  # each rank collects its own rollouts
        self.n_train = len(train_eps)
        self.episodes = {ep.id: ep for ep in train_eps}
        self.pool = FailurePool(max_attempts=cfg.replay.max_attempts)
        carried = [d / POOL_FILE for d in (self.start, self.start.parent) if (d / POOL_FILE).is_file()]
        if self.stage == 2 and carried:
            self.pool = FailurePool.load(carried[0], max_attempts=cfg.replay.max_attempts)
        sampler = make_sampler_for(cfg, _sampler_name(cfg, self.stage), train_eps)
        self.source = TaskSource(cfg, self.episodes, sampler, self.pool, np.random.default_rng(seed),
                                 fresh_cap=_fresh_cap(cfg, self.n_train, dist.world_size), rank=dist.rank,
                                 world_size=dist.world_size,
                                 sampler_rng=np.random.default_rng(base_seed) if dist.enabled else None)
        self.torch_gen = torch.Generator().manual_seed(seed)
        factory = venv_factory or (lambda num_envs, episode_source: VectorEnv(
            cfg, num_envs=num_envs, num_workers=cfg.run.num_workers, episode_source=episode_source,
            groups=cfg.ppo.pipeline_stages))
        self.collector = Collector(self.policy, factory, cfg.ppo.num_envs, cfg.ppo.temperature, self.torch_gen)

    def _check_batches(self) -> None:
        """The rollout and global batches must split evenly over the ranks (and env slots)."""
        cfg, world = self.cfg, self.dist.world_size
        self.rank_batch, _, _ = rank_batches(cfg, world)
        if cfg.ppo.rollout == "steps" and self.rank_batch % cfg.ppo.num_envs:
            raise UserError(f"ppo.rollout_batch {cfg.ppo.rollout_batch} over {world} ranks gives {self.rank_batch} "
                            f"transitions per rank, not a multiple of ppo.num_envs {cfg.ppo.num_envs} (rollout=steps)")
        if cfg.ppo.global_batch % world:
            raise UserError(f"ppo.global_batch {cfg.ppo.global_batch} does not split evenly over {world} ranks")

    def resume(self, resume: bool) -> int | None:
        """An interrupted run's next epoch, with every stream where it stopped (None: a fresh
        start, the log cleared)."""
        extra = self.loop.resume_or_start(resume, self.meta, f"stage-{self.stage} run")
        if extra is None:
            return None
        if len(extra["ranks"]) != self.dist.world_size:
            raise UserError(f"{self.out}: the interrupted stage-{self.stage} run used {len(extra['ranks'])} ranks; "
                            f"resume it with the same number (now {self.dist.world_size})")
        mine = extra["ranks"][self.dist.rank]  # each rank continues its own streams
        self.source.load_state_dict(mine["source"])
        self.pool = self.source.pool = FailurePool.from_json(extra["pool"], max_attempts=self.cfg.replay.max_attempts)
        self.torch_gen.set_state(mine["torch_gen"])
        self.collector.load_state_dict(mine.get("collector"), self.episodes)
        return extra["epoch"]  # a run its budget ended plays an empty epoch, then finishes

    def seed_pool(self) -> None:
        """Stage 1's cold start: the initial policy's failures on fresh tasks seed the pool."""
        if self.stage == 1 and self.cfg.replay.enabled and self.cfg.replay.seed_episodes > 0:
            _seed_pool(self.cfg, self.collector, self.source, self.pool, self.dist)

    def collect(self) -> "Played | None":
        """Play this epoch's tasks (fresh from the curriculum, replays from the pool) with the
        current policy; the rollout closes with its GAE advantages and returns (the collector
        bootstraps cut episodes with the policy that played them). None: a rank ran out of tasks."""
        p = self.cfg.ppo
        rollout = self.collector.collect_epoch(self.source, self.rank_batch, p.rollout, p.gamma, p.lam)
        if min(self.dist.gather(len(rollout))) == 0:
            return None
        outcomes = [o for part in self.dist.gather(rollout.outcomes) for o in part]
        return Played(rollout, outcomes, _sum_counts(self.dist.gather(step_event_counts(rollout.buffer))))

    def update(self, epoch: int, rollout: Rollout) -> dict:
        """PPO on the rollout (clipped surrogate, value loss, KL to the reference; the critic
        alone in the warm-up epochs); a diverged update stops the stage here, before any save."""
        _even_out(rollout, self.dist)
        metrics = ppo_update(self.policy, rollout.buffer, self.cfg, self.loop, self.torch_gen, self.reference,
                             world_size=self.dist.world_size, value_only=epoch < self.cfg.ppo.critic_warmup_epochs)
        check_update(self.policy, rollout.buffer, self.cfg.ppo.temperature, f"in update {epoch + 1}")
        return metrics

    def record(self, epoch: int, played: "Played", metrics: dict, collect_s: float, update_s: float) -> dict:
        """The epoch's failures enter the pool (solved replays leave it), then one log line:
        outcomes, pool states, the curriculum's scene mix and budget, the update's metrics."""
        outcomes, source, world = played.outcomes, self.source, self.dist.world_size
        update_pool(self.pool, outcomes)
        record = {
            K.UPDATE: epoch + 1, K.STAGE: self.stage, K.ENV_STEPS: len(played.rollout) * world,
            K.EPISODES: len(outcomes), K.MEAN_RETURN: mean_or_zero(o.ret for o in outcomes),
            K.SUCCESS_RATE: mean_or_zero(o.success for o in outcomes),
            K.REPLAY_SUCCESS_RATE: mean_or_zero(o.success for o in outcomes if o.replay),
            K.REPLAY_SHARE: mean_or_zero(o.replay for o in outcomes),
            K.EVENTS: event_counts(outcomes), K.STEP_EVENTS: played.step_events,
            K.INVALID_ACTIONS: played.rollout.invalid_actions,
            **{K.POOL_STATES[state]: n for state, n in self.pool.counts().items()},
            K.SCENE_MIX: sorted_counts(o.scene for o in outcomes),
            K.FRESH_TASKS: source.fresh, K.REPLAYED_TASKS: source.replays,
            K.BUDGET_SHARE: (source.fresh + source.replays) * world / max(1, self.n_train),
            K.ROLLOUT_S: round(collect_s, 3), K.UPDATE_S: round(update_s, 3),
            **metrics,
        }
        self.loop.log(record)
        return record

    def save(self, epoch: int) -> None:
        """The policy after this epoch (evaluable while the stage runs or after a kill) and the
        state that resumes exactly here: weights, optimiser, every rank's streams, the pool."""
        ranks = self.dist.gather({"source": self.source.state_dict(), "torch_gen": self.torch_gen.get_state(),
                                  "collector": self.collector.state_dict()})
        if self.dist.is_main:
            save_policy(self.policy, self.out / CHECKPOINT_DIR, config=self.cfg,
                        extra={"stage": self.stage, "epoch": epoch + 1, "init": str(self.start)})
        self.loop.save_state({"epoch": epoch + 1, "meta": self.meta, "pool": self.pool.to_json(), "ranks": ranks})

    def budget_used(self) -> bool:
        """Every rank has played the stage's fresh-task budget."""
        return all(self.dist.gather(self.source.exhausted))

    def finish(self) -> None:
        """The stage's outputs: the final pool (stage 2 carries it over) and the merged policy,
        then the meta that marks the directory complete; the epoch checkpoint goes."""
        _check_ranks_agree(self.dist, self.policy, self.pool)
        if self.dist.is_main:
            self.pool.save(self.out / POOL_FILE)
            # The adapter is kept unmerged (a peft adapter over `start`) and merged into the saved policy:
            # stage 2 starts from, and is anchored to, this merged policy, as evaluation reads it.
            save_policy(self.policy, self.out / POLICY_DIR, extra={"stage": self.stage, "init": str(self.start)},
                        config=self.cfg, merge_over=self.start)
            finish_meta(self.out, self.meta)
            shutil.rmtree(self.out / CHECKPOINT_DIR, ignore_errors=True)  # superseded by policy/
        self.dist.barrier()


@dataclass
class Played:
    """An epoch's rollout on this rank, with what every rank played: the episode outcomes
    and the per-step event counts (counted before the ranks even out their buffers)."""

    rollout: Rollout
    outcomes: list[EpisodeOutcome]
    step_events: dict[str, int]


def _check_ranks_agree(dist, policy, pool) -> None:
    """Under torchrun every rank must end with the same weights and the same failure pool."""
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


def _sampler_name(cfg: RecoverflyConfig, stage: int) -> str | None:
    """The stage's scene sampler (curriculum.stage1 / stage2; None: no stage 2)."""
    return cfg.curriculum.stage1 if stage == 1 else cfg.curriculum.stage2


def _fresh_cap(cfg: RecoverflyConfig, n_train: int, world_size: int) -> int | None:
    """This rank's fresh tasks for one stage: the paper's budget split over stages and ranks."""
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

