"""Run a list of (episode, seed) jobs closed-loop through the vectorised env with one agent.

Each job is played to its end; a result line is handed to `on_result` as soon as the episode
ends, so the caller can append it to disk and an interrupted evaluation can resume.
"""

from __future__ import annotations

import contextlib
import math
import sys
from collections import deque
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np

from recoverfly.config import RecoverflyConfig
from recoverfly.sim.records import EpisodeRecord, Pose
from recoverfly.eval.agents import Agent
from recoverfly.sim.events import EpisodeRules
from recoverfly.sim.vector import VectorEnv

Job = tuple[EpisodeRecord, int]  # (episode, evaluation seed)
# watch(job, observation, path so far, done): after every reset and step of a slot; `path` is
# the start then one position per step (a new list when the job starts or restarts)
Watch = Callable[[Job, dict, list, bool], None]


def longest_first(jobs: Iterable[Job]) -> list[Job]:
    """The order `evaluate` plays its jobs in: longest reference route first, so the last
    episodes to start are the short ones and the env slots run out of work together instead of
    a few long episodes stepping alone (which episode runs in which slot never changes its
    result)."""
    return sorted(jobs, key=lambda job: -job[0].reference_length)


def next_job(queue: deque[Job], scene: str | None, lookahead: int) -> Job | None:
    """The job a freed slot plays next: the first of the next `lookahead` queued jobs in the
    slot's last scene, else the head of the queue (None when it is empty).

    Each env slot keeps one world (`UavVlnEnv.max_worlds`); a job in another scene takes one
    that a slot of its process left (`sim/world_pool.py`) or builds one, ~60 ms of a worker's
    time, against ~5 ms for a step (issue 12: 108 of the first 120 `seen` resets in queue order,
    47 with this rule). An episode's result does not depend on its
    slot or on what its world played before (`tests/eval/test_runner_scenes.py`), so this
    changes only the speed; the short look-ahead keeps the queue's longest-routes-first order,
    which keeps the tail short."""
    if not queue:
        return None
    if scene is not None:
        for k in range(min(lookahead, len(queue))):
            if queue[k][0].scene == scene:
                job = queue[k]
                del queue[k]
                return job
    return queue.popleft()


@dataclass(frozen=True)
class PlayLayout:
    groups: int  # pipeline stages stepped in alternation
    shared: bool  # every worker steps a share of every stage (`VectorEnv.shared_workers`)
    threads: int | None  # the policy's torch threads while the jobs play (None: as they are)


def play_layout(cfg: RecoverflyConfig, workers: int) -> PlayLayout:
    """How an evaluation steps its slots (`eval.pipeline_stages`, `eval.pipeline_workers`,
    `eval.threads`); no episode's result depends on it. Shared workers without workers is the
    lockstep (in-process stages would only halve the policy's batches), and with them the
    policy acts on one thread by default: the workers fill the other cores while it acts."""
    e = cfg.eval
    shared = e.pipeline_workers == "shared" and e.pipeline_stages > 1
    groups = 1 if shared and workers == 0 else e.pipeline_stages
    threads = e.threads or (1 if shared and workers > 0 else cfg.run.threads)
    return PlayLayout(groups, shared and workers > 0, threads)


def policy_threads(threads: int | None) -> contextlib.AbstractContextManager:
    """`torch_threads(threads)` for the play; nothing where torch was never loaded (a baseline
    agent: no threads to set, and this command stays torch-free)."""
    if threads is None or "torch" not in sys.modules:
        return contextlib.nullcontext()
    from recoverfly.policy.device import torch_threads

    return torch_threads(threads)


def _xyz(position) -> list[float]:
    return [round(float(v), 3) for v in position]


def episode_rules(cfg: RecoverflyConfig) -> EpisodeRules:
    """The episode rules evaluation plays (`eval.far_stop`, `eval.away_rule`, `eval.osr_mode`)."""
    e = cfg.eval
    return EpisodeRules(far_stop=e.far_stop, away_rule=e.away_rule, oracle=e.osr_mode)


def jitter_start(episode: EpisodeRecord, seed: int, radius: float) -> EpisodeRecord:
    """The evaluation seed's only effect on the world: a small rigid shift of the start position.

    A greedy policy in a deterministic simulator would otherwise give identical results for
    every seed; the paper reports mean and std over seeds, so each seed perturbs the start.
    """
    if radius <= 0:
        return episode
    rng = np.random.default_rng([seed, *episode.id.encode()])
    angle = rng.uniform(0, 2 * math.pi)
    r = radius * math.sqrt(rng.uniform())
    s = episode.start
    start = Pose(x=s.x + r * math.cos(angle), y=s.y + r * math.sin(angle), z=s.z, yaw=s.yaw)
    return episode.model_copy(update={"start": start})


def result_line(job: Job, summary: dict, final_info: dict) -> dict:
    """One `episodes.jsonl` line in TravelUAV's terms (NE to the reference path's end)."""
    episode, seed = job
    position = np.asarray(final_info["position"], dtype=float)
    ne = float(np.linalg.norm(position - np.asarray(episode.goal, dtype=float)))
    return {
        "episode_id": episode.id,
        "split": episode.split,
        "scene": episode.scene,
        "difficulty": episode.difficulty,
        "seed": int(seed),
        "success": bool(summary["success"]),
        "oracle_success": bool(summary["oracle_success"]),
        "ne": round(ne, 4),
        "path_length": round(float(summary["path_length"]), 4),
        "gt_length": round(float(episode.reference_length), 4),
        "steps": int(summary["steps"]),
        "termination": summary["termination"] or "timeout",
    }


def run_jobs(
    cfg: RecoverflyConfig,
    agent: Agent,
    jobs: Iterable[Job],
    on_result: Callable[[dict], None],
    num_envs: int | None = None,
    num_workers: int | None = None,
    env_factory: Callable | None = None,
    watch: Watch | None = None,
) -> int:
    """Play every job to its end; returns the number of episodes played.

    With `eval.save_trajectories` each result line holds `"trajectory": [[x, y, z], ...]`: the
    (jittered) start position, then the position after every step."""
    queue: deque[Job] = deque(jobs)
    if not queue:
        return 0
    n = min(num_envs or cfg.eval.num_envs, len(queue))
    current: dict[int, Job | None] = {}
    paths: dict[int, list] = {}
    jitter = cfg.eval.start_jitter_m
    save_paths = cfg.eval.save_trajectories

    def start(slot: int, job: Job) -> EpisodeRecord:
        episode = jitter_start(job[0], job[1], jitter)
        agent.begin(slot, episode, job[1])
        s = episode.start
        paths[slot] = [_xyz((s.x, s.y, s.z))]
        return episode

    def source(slot: int) -> EpisodeRecord | None:
        last = current.get(slot)
        job = next_job(queue, last[0].scene if last is not None else None, n)
        current[slot] = job
        return None if job is None else start(slot, job)

    factory = env_factory or VectorEnv
    played = 0
    workers = cfg.run.num_workers if num_workers is None else num_workers
    layout = play_layout(cfg, workers)
    venv = factory(cfg, num_envs=n, num_workers=workers, episode_source=source, rules=episode_rules(cfg),
                   groups=layout.groups, shared_workers=layout.shared)

    def take(token, result) -> None:
        """One group step's results: a result line per ended episode, the path of the others,
        and the first observation of a slot whose reset was left for this step (token None:
        resets only; `VectorEnv.shared_workers`)."""
        nonlocal played
        slots, flying, finished = token if token is not None else ([], {}, {})
        step_obs, _, _, _, infos = result
        for slot, obs in enumerate(step_obs):
            if obs is not None and slot not in flying:
                observations[slot] = obs
                if watch is not None:
                    watch(current[slot], obs, paths[slot], False)
        for slot in slots:  # a worker crash is invisible here: VectorEnv replays its episodes
            observations[slot] = step_obs[slot]
            info = infos[slot]
            if "episode" in info:
                path = flying[slot]
                path.append(_xyz(info["final_info"]["position"]))
                line = result_line(finished[slot], info["episode"], info["final_info"])
                if save_paths:
                    line["trajectory"] = path
                if watch is not None:
                    watch(finished[slot], info["final_observation"], path, True)
                on_result(line)
                played += 1
            else:
                paths[slot].append(_xyz(info["position"]))
            if watch is not None and observations[slot] is not None:
                watch(current[slot], observations[slot], paths[slot], False)

    with venv, policy_threads(layout.threads):
        observations = venv.reset()
        if watch is not None:
            for slot, obs in enumerate(observations):
                if obs is not None:
                    watch(current[slot], obs, paths[slot], False)
        def act(g: int, members: list[int]):
            slots = [i for i in members if observations[i] is not None]
            if not slots:
                return None
            acts = agent.act(slots, [observations[i] for i in slots])
            finished = {slot: current.get(slot) for slot in slots}
            flying = {slot: paths[slot] for slot in slots}  # an auto-reset gives the slot a new list
            return dict(zip(slots, acts)), (slots, flying, finished)

        # group after group (`eval.pipeline_stages`, `VectorEnv.run_groups`)
        venv.run_groups(act, take)
    return played
