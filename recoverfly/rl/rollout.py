"""Collect on-policy rollouts: the current policy samples with the grammar in the vectorised env.

A rollout epoch plays *complete* episodes until at least `min_transitions` env steps are
gathered: no episode is cut at an epoch boundary, so every episode's outcome feeds the failure
pool and an interrupted run resumes exactly at an epoch boundary. Steps that end by the time
limit configured as a truncation bootstrap from the value of the final observation.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from recoverfly.data.episodes import EpisodeRecord

POLICY_KEYS = ("front_rgb", "down_rgb", "prompt")


@dataclass
class Transition:
    obs: dict
    tokens: torch.Tensor  # [K] action tokens
    mask: torch.Tensor  # [K] valid decision positions
    logprobs: torch.Tensor  # [K] behaviour log-probs
    value: float
    reward: float = 0.0
    terminated: bool = False
    truncated: bool = False
    next_value: float = 0.0
    event: str | None = None
    invalid: bool = False


@dataclass
class EpisodeOutcome:
    task_id: str
    scene: str
    replay: bool
    success: bool
    termination: str
    steps: int
    ret: float


@dataclass
class Rollout:
    transitions: list[Transition] = field(default_factory=list)
    advantages: torch.Tensor | None = None
    returns: torch.Tensor | None = None
    outcomes: list[EpisodeOutcome] = field(default_factory=list)
    invalid_actions: int = 0


def policy_obs(obs: dict) -> dict:
    """Only what the policy may see (no privileged pose); images kept as uint8."""
    return {k: obs[k] for k in POLICY_KEYS}


class Collector:
    """Plays episodes from `next_task()` with the policy; one per env slot at a time."""

    def __init__(self, policy, venv_factory: Callable, num_envs: int, temperature: float, generator: torch.Generator):
        self.policy = policy
        self.num_envs = num_envs
        self.temperature = temperature
        self.generator = generator
        self._venv_factory = venv_factory
        self._venv = None
        self._next_task: Callable[[], tuple[EpisodeRecord, bool] | None] = lambda: None
        self._slot_task: dict[int, tuple[EpisodeRecord, bool] | None] = {}
        self.timings = {"env_s": 0.0, "policy_s": 0.0}  # cumulative wall time, for `bench train`

    def _source(self, slot: int) -> EpisodeRecord | None:
        task = self._next_task()
        self._slot_task[slot] = task
        return None if task is None else task[0]

    def venv(self):
        if self._venv is None:
            self._venv = self._venv_factory(num_envs=self.num_envs, episode_source=self._source)
        return self._venv

    def close(self) -> None:
        if self._venv is not None:
            self._venv.close()
            self._venv = None

    @torch.no_grad()
    def collect(self, next_task: Callable[[], tuple[EpisodeRecord, bool] | None], min_transitions: int,
                gamma: float, lam: float) -> Rollout:
        """Play episodes until >= min_transitions steps (then finish those in flight)."""
        from recoverfly.policy.decode import act
        from recoverfly.policy.inputs import build_inputs
        from recoverfly.rl.gae import compute_gae

        steps = 0

        def gated() -> tuple[EpisodeRecord, bool] | None:
            return next_task() if steps < min_transitions else None

        self._next_task = gated
        venv = self.venv()
        observations = venv.reset()
        rollout = Rollout()
        open_traj: dict[int, list[Transition]] = {}
        episodes: list[tuple[list[Transition], dict | None]] = []  # (trajectory, final obs if truncated)
        was_training = self.policy.training
        self.policy.eval()
        while any(o is not None for o in observations):
            slots = [i for i, o in enumerate(observations) if o is not None]
            obs_batch = [policy_obs(observations[i]) for i in slots]
            t0 = time.perf_counter()
            out = act(self.policy, build_inputs(self.policy, obs_batch), greedy=False,
                      temperature=self.temperature, generator=self.generator)
            actions: list[dict | None] = [None] * len(observations)
            tasks = {s: self._slot_task[s] for s in slots}
            for j, slot in enumerate(slots):
                actions[slot] = out.actions[j]
                open_traj.setdefault(slot, []).append(
                    Transition(obs=obs_batch[j], tokens=out.tokens[j].clone(), mask=out.mask[j].clone(),
                               logprobs=out.logprobs[j].clone(), value=float(out.values[j]),
                               invalid=bool(out.actions[j]["invalid"]))
                )
            t1 = time.perf_counter()
            observations, rewards, terminated, truncated, infos = venv.step(actions)
            self.timings["policy_s"] += t1 - t0
            self.timings["env_s"] += time.perf_counter() - t1
            steps += len(slots)
            for slot in slots:
                info, traj = infos[slot], open_traj[slot]
                if info.get("restarted") and "episode" not in info:
                    open_traj[slot] = []  # the worker died mid-episode: the partial episode is re-run
                    continue
                tr = traj[-1]
                tr.reward = float(rewards[slot])
                tr.event = (info.get("final_info") or info).get("event")
                rollout.invalid_actions += int(tr.invalid)
                if "episode" not in info:
                    continue
                tr.terminated, tr.truncated = bool(terminated[slot]), bool(truncated[slot])
                task, replay = tasks[slot]
                summary = info["episode"]
                rollout.outcomes.append(EpisodeOutcome(
                    task_id=task.id, scene=task.scene, replay=replay, success=bool(summary["success"]),
                    termination=summary["termination"] or "timeout", steps=len(traj),
                    ret=float(sum(t.reward for t in traj)),
                ))
                final_obs = policy_obs(info["final_observation"]) if tr.truncated and not tr.terminated else None
                episodes.append((traj, final_obs))
                open_traj[slot] = []
        self._bootstrap(episodes)
        for traj, _ in episodes:
            rollout.transitions.extend(traj)
        if rollout.transitions:
            rollout.advantages, rollout.returns = self._advantages(episodes, gamma, lam, compute_gae)
        self.policy.train(was_training)
        return rollout

    def _bootstrap(self, episodes: list[tuple[list[Transition], dict | None]]) -> None:
        """next_value: V of the next step inside an episode, V(final obs) on truncation, 0 on termination."""
        from recoverfly.policy.decode import act
        from recoverfly.policy.inputs import build_inputs

        finals = [(traj, obs) for traj, obs in episodes if obs is not None]
        if finals:
            out = act(self.policy, build_inputs(self.policy, [obs for _, obs in finals]), greedy=True,
                      temperature=self.temperature, generator=None)
            for (traj, _), v in zip(finals, out.values.tolist()):
                traj[-1].next_value = float(v)
        for traj, _ in episodes:
            for a, b in zip(traj[:-1], traj[1:]):
                a.next_value = b.value

    @staticmethod
    def _advantages(episodes, gamma: float, lam: float, compute_gae) -> tuple[torch.Tensor, torch.Tensor]:
        advs, rets = [], []
        for traj, _ in episodes:
            f = lambda attr, dtype=torch.float64: torch.tensor([getattr(t, attr) for t in traj], dtype=dtype)
            a, r = compute_gae(f("reward"), f("value"), f("next_value"), f("terminated", torch.bool),
                               f("truncated", torch.bool), gamma, lam)
            advs.append(a)
            rets.append(r)
        return torch.cat(advs).float(), torch.cat(rets).float()


def event_counts(outcomes: list[EpisodeOutcome]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for o in outcomes:
        counts[o.termination] = counts.get(o.termination, 0) + 1
    return dict(sorted(counts.items()))


def mean_or_zero(values) -> float:
    values = list(values)
    return float(np.mean(values)) if values else 0.0
