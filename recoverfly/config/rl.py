"""Config of RL post-training: PPO, failure replay, scene curriculum, reference KL."""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, model_validator

from recoverfly.config.base import Section


class PPOConfig(Section):
    """Batch sizes as RLinf defines them: `rollout_batch` transitions per rollout epoch,
    split into `global_batch` transitions per optimizer step (over all ranks), each
    accumulated from `micro_batch`-sized forward chunks (memory only)."""

    # Keys a config may still name from before the RLinf batch semantics: the one-line error
    # says what replaces them (recoverfly.config._format_error reads this).
    renamed: ClassVar[dict[str, str]] = {
        "minibatch": "ppo.global_batch (transitions per optimizer step) with ppo.micro_batch (gradient-accumulation "
                     "chunk); the old ppo.global_batch (transitions per rollout epoch) is now ppo.rollout_batch",
    }

    rollout_epochs: int = Field(100, ge=1, description="rollout epochs per stage")
    rollout_batch: int = Field(320, ge=1, description="transitions per rollout epoch over all ranks (episodes unit: "
                                                      "at least); RLinf: envs x steps per rollout epoch")
    rollout: Literal["steps", "episodes"] = Field(
        "steps", description="steps: each env slot takes rollout_batch/num_envs steps and running episodes "
                             "go on in the next epoch; episodes: whole episodes until >= rollout_batch steps")
    global_batch: int = Field(320, ge=1, description="transitions per optimizer step over all ranks "
                                                     "(RLinf actor.global_batch_size)")
    micro_batch: int = Field(8, ge=1, description="transitions per forward/backward chunk, accumulated into one "
                                                  "optimizer step; memory only (RLinf micro_batch_size)")
    lr_schedule_unit: Literal["optimizer_step", "epoch"] = Field(
        "optimizer_step", description="what one LR-schedule step is: an optimizer step (RLinf, paper) or a "
                                      "rollout epoch (the published tiny/default results)")
    update_epochs: int = Field(1, ge=1, description="passes over each rollout epoch's data (RLinf update_epoch)")
    reference_pass: Literal["rollout", "micro_batch"] = Field(
        "rollout", description="the frozen reference's distributions: computed once per rollout epoch, or again "
        "for every micro-batch of every pass (tiny/default: the published results; other batches round differently)")
    visual_cache: bool = Field(
        True, description="the update reuses the rollout's visual tokens while the vision encoder is frozen "
        "(LoRA); bit-identical to encoding the images again")
    prefix_cache: bool = Field(
        True, description="with `policy.lora.layers`, the hidden states entering the first adapted layer are computed "
        "once per rollout epoch and every micro-batch of every pass starts there; the same mathematics in "
        "other rounding (in no hash)")
    critic_warmup_epochs: int = Field(0, ge=0, description="first rollout epochs of a stage that train the value "
                                                          "head only (the policy is not updated); 0: none")
    num_envs: int = Field(8, ge=1)
    pipeline_stages: int = Field(
        2, ge=1, description="env slot groups stepped in alternation (RLinf rollout.pipeline_stage_num): one "
        "group's env step runs in its workers while the policy samples the next group's actions; 1: all slots in "
        "lockstep (tiny/default: the published results). Results depend on it, never on the worker count")
    temperature: float = Field(0.6, gt=0)
    gamma: float = Field(0.995, gt=0, le=1)
    lam: float = Field(0.97, ge=0, le=1)
    clip: float = Field(0.2, gt=0, lt=1)
    value_clip: float = Field(0.2, gt=0)
    value_coef: float = Field(0.1, ge=0)
    policy_lr: float = Field(5e-5, ge=0)
    value_lr: float = Field(1e-4, ge=0)
    weight_decay: float = Field(0.03, ge=0)
    grad_clip: float = Field(1.0, gt=0)
    warmup_steps: int = Field(10, ge=0, description="LR warm-up, in lr_schedule_unit steps")
    schedule_decay: float = Field(0.01, ge=0, le=1)
    level: Literal["token", "sequence"] = "token"
    finetune: Literal["lora", "full"] = "lora"
    adapter: Literal["continue", "fresh"] = Field(
        "continue", description="with finetune=lora and a start checkpoint that carries an unmerged adapter: continue "
                                "it (the paper, App. A.2; the reference is its frozen copy) or merge it and add a fresh one")
    fresh_fraction: float | None = Field(
        None, gt=0, le=10,
        description="cap on fresh tasks over both stages as a share of the training set (paper 0.25); "
                    "a stage ends early when its half is used; None: rollout_epochs decide")
    normalize_advantages: bool = True

    @model_validator(mode="after")
    def _batches(self) -> "PPOConfig":
        if self.global_batch > self.rollout_batch:
            raise ValueError(f"ppo.global_batch ({self.global_batch}) must not exceed ppo.rollout_batch "
                             f"({self.rollout_batch}): an optimizer step cannot take more than an epoch holds")
        if self.micro_batch > self.global_batch:
            raise ValueError(f"ppo.micro_batch ({self.micro_batch}) must not exceed ppo.global_batch ({self.global_batch})")
        if self.rollout == "steps" and self.rollout_batch % self.num_envs:
            raise ValueError(f"with rollout=steps, ppo.rollout_batch ({self.rollout_batch}) must be a multiple of "
                             f"ppo.num_envs ({self.num_envs})")
        return self


class ReplayConfig(Section):
    enabled: bool = True
    eta: float = Field(0.2, ge=0, lt=1, description="share of episodes drawn from the failure pool")
    max_attempts: int = Field(2, ge=1, description="N_max unsuccessful replays before dropping")
    seed_episodes: int = Field(64, ge=0, description="training tasks run by the initial policy to seed the pool")
    scope: Literal["scene", "pool"] = Field(
        "scene", description="scene: the curriculum samples the scene first and a replay slot takes an active entry "
                             "of that scene, else a fresh task of it (the paper: 'replay is conditioned on the sampled "
                             "scene'); pool: a replay slot draws from the whole active pool (the published tiny/default)")


SamplerName = Literal["empirical", "quota", "uniform"]


class CurriculumConfig(Section):
    stage1: SamplerName = "empirical"
    stage2: SamplerName | None = Field("quota", description="None: a single-stage run")
    quota: int = Field(100, ge=1, description="selections per scene per quota cycle")
    rare_threshold: int = Field(100, ge=1, description="scenes with fewer training episodes are rare")


class KLConfig(Section):
    enabled: bool = True
    beta: float = Field(0.03, ge=0)
