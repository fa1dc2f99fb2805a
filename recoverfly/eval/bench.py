"""`bench_evaluate`: what a policy costs a closed-loop evaluation, against the same evaluation
with the policy taken out.

The policy plays the jobs while its actions are recorded; then the same jobs are played again,
in the same order, on the same slots and workers, by an agent that hands back the recorded
actions (no model). Both turns step the same envs through the same states, and the result lines
must come out equal (checked), so the ratio of their env steps/s is what the policy adds to the
evaluation of these episodes, and nothing else. `bench env` measures another workload (train
episodes, random cautious commands, no episode ends), so it bounds the simulator, not this.
Turns alternate (policy, replay, policy, replay, ...) so a slow spell of the machine falls on
both; the ratio is the median of the pairs. The bound of perfect overlap (the envs' time and the
policy's CPU time packed onto the cores) says how far any schedule could close the gap.
"""

from __future__ import annotations

import os
import statistics
import time
from typing import Any

from recoverfly.config import RecoverflyConfig
from recoverfly.errors import UserError
from recoverfly.eval.agents import Agent
from recoverfly.eval.runner import Job, longest_first, play_layout, run_jobs
from recoverfly.sim.vector import VectorEnv

TARGET = 0.85  # issue 12: the policy in the loop within 15% of the env alone


class RecordingAgent:
    """Wraps an agent: its actions per (episode, seed), and the wall and CPU seconds (all of
    this process's threads) it spent acting."""

    def __init__(self, agent: Agent) -> None:
        self.agent = agent
        self.name = agent.name
        self.actions: dict[tuple[str, int], list[dict]] = {}
        self.seconds = self.cpu_seconds = 0.0
        self._job: dict[int, tuple[str, int]] = {}

    def begin(self, slot: int, episode, seed: int) -> None:
        self.agent.begin(slot, episode, seed)
        self._job[slot] = (episode.id, seed)
        self.actions[self._job[slot]] = []

    def act(self, slots: list[int], observations: list[dict]) -> list[dict]:
        t, c = time.perf_counter(), time.process_time()
        acts = self.agent.act(slots, observations)
        self.seconds += time.perf_counter() - t
        self.cpu_seconds += time.process_time() - c
        for slot, action in zip(slots, acts, strict=True):
            self.actions[self._job[slot]].append(action)
        return acts


class ReplayAgent:
    """Hands back recorded actions, episode by episode: the evaluation without its policy."""

    name = "replay"

    def __init__(self, actions: dict[tuple[str, int], list[dict]]) -> None:
        self._actions = actions
        self._plan: dict[int, Any] = {}

    def begin(self, slot: int, episode, seed: int) -> None:
        self._plan[slot] = iter(self._actions[(episode.id, seed)])

    def act(self, slots: list[int], observations: list[dict]) -> list[dict]:
        acts = [next(self._plan[slot], None) for slot in slots]
        if any(a is None for a in acts):  # an episode outlived its recording: not the same episode
            raise RuntimeError("bench evaluate: a replayed episode ran past its recorded actions")
        return acts


class _BusyVectorEnv(VectorEnv):
    """A VectorEnv that keeps its backends' time inside the envs, read just before it closes."""

    busy_at_close: list[float] | None = None

    def close(self) -> None:
        if self.busy_at_close is None:
            self.busy_at_close = self.busy_seconds()
        super().close()


def _turn(cfg: RecoverflyConfig, agent, jobs: list[Job]) -> dict:
    lines: list[dict] = []
    venvs: list[_BusyVectorEnv] = []

    def factory(*args, **kwargs) -> _BusyVectorEnv:
        venvs.append(_BusyVectorEnv(*args, **kwargs))
        return venvs[-1]

    start = time.perf_counter()
    run_jobs(cfg, agent, jobs, lines.append, env_factory=factory)
    seconds = time.perf_counter() - start
    steps = sum(line["steps"] for line in lines)
    return {"lines": sorted(lines, key=lambda line: (line["episode_id"], line["seed"])), "seconds": seconds,
            "env_steps": steps, "steps_per_s": steps / seconds, "env_busy_s": venvs[0].busy_at_close,
            "env_busy_shares": [b / seconds for b in venvs[0].busy_at_close]}


def bench_evaluate(cfg: RecoverflyConfig, agent: Agent, jobs: list[Job], turns: int = 2) -> dict:
    """Alternate `turns` policy turns and `turns` replay turns over `jobs` (played as `evaluate`
    plays them: longest reference first); the rates, their ratio and where the time went."""
    import torch

    if not jobs:
        raise UserError("bench evaluate: no episodes to play")
    jobs = longest_first(jobs)
    policy_turns, replay_turns = [], []
    actions = None
    for _ in range(turns):
        recorder = RecordingAgent(agent)
        turn = _turn(cfg, recorder, jobs)
        policy_turns.append({**turn, "agent_share": recorder.seconds / turn["seconds"],
                             "agent_cpu_s": recorder.cpu_seconds})
        actions = actions or recorder.actions
        replay_turns.append(_turn(cfg, ReplayAgent(actions), jobs))
    for turn in (*policy_turns[1:], *replay_turns):
        if turn["lines"] != policy_turns[0]["lines"]:  # then the turns did not play the same episodes
            raise RuntimeError("bench evaluate: a turn's episode results differ from the first policy turn's")
    ratios = [p["steps_per_s"] / r["steps_per_s"] for p, r in zip(policy_turns, replay_turns, strict=True)]
    # The bound of perfect overlap: the envs' time and the policy's CPU time packed onto the
    # machine's cores with no wait at all. The envs' busy time stands for their CPU time, which
    # holds while no more processes run than there are cores (lockstep, workers <= cores);
    # oversubscribed, both times swell with waiting for a core and the bound means nothing.
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    bounds = [t["env_steps"] * cores / (sum(t["env_busy_s"]) + t["agent_cpu_s"]) for t in policy_turns]
    median_of = lambda turns_, key: statistics.median(t[key] for t in turns_)
    layout = play_layout(cfg, cfg.run.num_workers)
    return {
        "episodes": len(jobs),
        "env_steps": policy_turns[0]["env_steps"],
        "num_envs": min(cfg.eval.num_envs, len(jobs)),
        "workers": cfg.run.num_workers,
        "pipeline_stages": layout.groups,
        "shared_workers": layout.shared,
        "policy_threads": layout.threads or torch.get_num_threads(),
        "policy_steps_per_s": median_of(policy_turns, "steps_per_s"),
        "replay_steps_per_s": median_of(replay_turns, "steps_per_s"),
        "ratio": statistics.median(ratios),
        "ratios": ratios,
        "policy_share": median_of(policy_turns, "agent_share"),
        "policy_cpu_per_step_ms": 1e3 * statistics.median(t["agent_cpu_s"] / t["env_steps"] for t in policy_turns),
        "overlap_bound_steps_per_s": statistics.median(bounds),
        "cores": cores,
        "policy_env_busy": policy_turns[-1]["env_busy_shares"],
        "replay_env_busy": replay_turns[-1]["env_busy_shares"],
        "target": TARGET,
    }


def format_bench(r: dict, what: str) -> str:
    busy = lambda shares: ", ".join(f"{100 * b:.0f}%" for b in shares)
    return (
        f"policy in loop {r['policy_steps_per_s']:.0f} env steps/s ({r['episodes']} episodes of {what}, "
        f"{r['env_steps']} env steps; {r['num_envs']} env slots, {r['workers']} workers, "
        f"{r['pipeline_stages']} pipeline stage(s){', shared workers' if r['shared_workers'] else ''}; the policy on "
        f"{r['policy_threads']} thread(s))\n"
        f"replayed       {r['replay_steps_per_s']:.0f} env steps/s (the same envs, states and slots; the recorded "
        f"actions, no policy)\n"
        f"policy/replay  {r['ratio']:.2f}x (pairs: {', '.join(f'{x:.2f}' for x in r['ratios'])}; target >= "
        f"{r['target']:.2f}x)\n"
        f"policy acting  {100 * r['policy_share']:.0f}% of the wall time, {r['policy_cpu_per_step_ms']:.2f} ms of CPU "
        f"per env step (all threads)\n"
        f"overlap bound  {r['overlap_bound_steps_per_s']:.0f} env steps/s = "
        f"{r['overlap_bound_steps_per_s'] / r['replay_steps_per_s']:.2f}x replayed (the envs' and the policy's "
        f"time packed onto {r['cores']} cores, no wait"
        + ("; no bound with shared workers: the policy and the workers share the cores, and their times swell"
           if r["shared_workers"] else "") + ")\n"
        f"env busy       {busy(r['policy_env_busy'])} with the policy, {busy(r['replay_env_busy'])} replayed "
        f"(per env backend, the wall time inside its envs)"
    )
