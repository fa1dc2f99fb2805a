"""Config of RL post-training: PPO, failure replay, scene curriculum, reference KL."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from recoverfly.config.base import Section


class PPOConfig(Section):
    rollout_epochs: int = Field(100, ge=1, description="rollout epochs per stage")
    global_batch: int = Field(320, ge=1, description="transitions per rollout epoch (episodes unit: at least)")
    rollout: Literal["steps", "episodes"] = Field(
        "steps", description="steps: each env slot takes global_batch/num_envs steps and running episodes "
                             "go on in the next epoch; episodes: whole episodes until >= global_batch steps")
    minibatch: int = Field(8, ge=1)
    update_epochs: int = Field(1, ge=1)
    num_envs: int = Field(8, ge=1)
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
    warmup_steps: int = Field(10, ge=0)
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
        if self.minibatch > self.global_batch:
            raise ValueError("minibatch must not exceed global_batch")
        if self.rollout == "steps" and self.global_batch % self.num_envs:
            raise ValueError(f"with rollout=steps, global_batch ({self.global_batch}) must be a multiple of "
                             f"num_envs ({self.num_envs})")
        return self


class ReplayConfig(Section):
    enabled: bool = True
    eta: float = Field(0.2, ge=0, lt=1, description="share of episodes drawn from the failure pool")
    max_attempts: int = Field(2, ge=1, description="N_max unsuccessful replays before dropping")
    seed_episodes: int = Field(64, ge=0, description="training tasks run by the initial policy to seed the pool")


SamplerName = Literal["empirical", "quota", "uniform"]


class CurriculumConfig(Section):
    stage1: SamplerName = "empirical"
    stage2: SamplerName | None = Field("quota", description="None: a single-stage run")
    quota: int = Field(100, ge=1, description="selections per scene per quota cycle")
    rare_threshold: int = Field(100, ge=1, description="scenes with fewer training episodes are rare")


class KLConfig(Section):
    enabled: bool = True
    beta: float = Field(0.03, ge=0)
