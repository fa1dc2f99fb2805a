"""Collect on-policy rollouts: the current policy samples with the grammar in the vectorised env.

Two units of a rollout epoch (`ppo.rollout`):

- ``steps`` (the paper's setting): every env slot takes `rollout_batch / num_envs` steps, so an
  epoch holds exactly `rollout_batch` transitions. Episodes run on across epochs: at the cut the
  last step of each running episode bootstraps from the value of the state it reached (a
  rollout-cut truncation) and the episode continues, under the updated policy, in the next
  epoch. A checkpoint keeps each running episode as its task and the actions taken so far;
  resuming replays them in the (deterministic) sim and goes on exactly.
- ``episodes``: complete episodes are played until at least `rollout_batch` steps are
  gathered, and those in flight are finished; no episode is cut, so each epoch's outcomes are
  complete (the small presets' setting, where 8-16 steps per slot would finish few episodes).

Steps that end by the time limit configured as a truncation bootstrap from the value of the
final observation; terminal steps do not bootstrap. The steps go into a `RolloutBuffer`
(`buffer.py`), which the PPO update reads.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from recoverfly.sim.records import EpisodeRecord
from recoverfly.rl.buffer import RolloutBuffer

POLICY_KEYS = ("front_rgb", "down_rgb", "prompt")
TaskDraw = Callable[[], "tuple[EpisodeRecord, bool] | None"]  # (task, is_replay) or None: no more tasks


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
    buffer: RolloutBuffer = field(default_factory=RolloutBuffer)
    outcomes: list[EpisodeOutcome] = field(default_factory=list)
    invalid_actions: int = 0

    def __len__(self) -> int:
        return len(self.buffer)


@dataclass
class _Flight:
    """A slot's running episode: enough to report its outcome and to restore it on resume."""

    task: EpisodeRecord
    replay: bool
    actions: list = field(default_factory=list)
    ret: float = 0.0
    traj: list[int] = field(default_factory=list)  # buffer rows of this epoch's part of the episode


def policy_obs(obs: dict) -> dict:
    """Only what the policy may see (no privileged pose); images kept as uint8."""
    return {k: obs[k] for k in POLICY_KEYS}


class Collector:
    """Plays episodes from a task source with the policy; one per env slot at a time."""

    def __init__(self, policy, venv_factory: Callable, num_envs: int, temperature: float, generator: torch.Generator):
        self.policy = policy
        self.num_envs = num_envs
        self.temperature = temperature
        self.generator = generator
        self._venv_factory = venv_factory
        self._venv = None
        self._next_task: TaskDraw = lambda: None
        self._slot_task: dict[int, tuple[EpisodeRecord, bool] | None] = {}
        self._obs: list[dict | None] = [None] * num_envs
        self._flights: dict[int, _Flight] = {}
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

    # -- the two rollout units ----------------------------------------------------------
    def collect_epoch(self, next_task: TaskDraw, transitions: int, unit: str, gamma: float, lam: float) -> Rollout:
        """One rollout epoch of `transitions` env steps in the given unit (`ppo.rollout`)."""
        if unit == "steps":
            if transitions % self.num_envs:
                raise ValueError(f"{transitions} transitions do not split evenly over {self.num_envs} env slots")
            return self.collect_steps(next_task, transitions // self.num_envs, gamma, lam)
        return self.collect(next_task, transitions, gamma, lam)

    def collect(self, next_task: TaskDraw, min_transitions: int, gamma: float, lam: float) -> Rollout:
        """Play complete episodes until >= min_transitions steps (then finish those in flight)."""
        if self._flights:
            raise RuntimeError("episodes from collect_steps are in flight: finish the stage in steps mode")
        steps = {"n": 0}

        def gated() -> tuple[EpisodeRecord, bool] | None:
            return next_task() if steps["n"] < min_transitions else None

        self._start(gated)
        return self._gather(lambda rounds: True, steps, gamma, lam, capacity=min(min_transitions, 512))

    def collect_steps(self, next_task: TaskDraw, steps_per_slot: int, gamma: float, lam: float) -> Rollout:
        """Step every slot `steps_per_slot` times (idle slots: none), cutting running episodes."""
        if self._flights:  # episodes in flight from the last epoch go on
            self._next_task = next_task
        else:
            self._start(next_task)
        steps = {"n": 0}
        return self._gather(lambda rounds: rounds < steps_per_slot, steps, gamma, lam,
                            capacity=steps_per_slot * self.num_envs)

    # -- resume ---------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """The running episodes (task, replay flag, actions so far, return so far) by slot."""
        return {"flights": {s: {"task_id": f.task.id, "replay": f.replay, "actions": list(f.actions), "ret": f.ret}
                            for s, f in sorted(self._flights.items())}}

    def load_state_dict(self, state: dict | None, tasks: dict[str, EpisodeRecord]) -> None:
        """Restore the running episodes of `state_dict()` (re-played in the sim)."""
        if not state or not state["flights"]:
            return
        self._flights = {int(s): _Flight(tasks[f["task_id"]], f["replay"], list(f["actions"]), f["ret"])
                         for s, f in state["flights"].items()}
        self._slot_task = {s: (f.task, f.replay) for s, f in self._flights.items()}
        self._obs = self.venv().restore({s: (f.task, f.actions) for s, f in self._flights.items()})

    # -- the loop -------------------------------------------------------------------------
    def _start(self, next_task: TaskDraw) -> None:
        self._next_task = next_task
        t0 = time.perf_counter()
        self._obs = self.venv().reset()
        self.timings["env_s"] += time.perf_counter() - t0  # the first scenes' set-up is env work too
        self._flights = {}
        for slot, o in enumerate(self._obs):
            if o is not None:
                task, replay = self._slot_task[slot]
                self._flights[slot] = _Flight(task, replay)

    @torch.no_grad()
    def _gather(self, more: Callable[[int], bool], steps: dict, gamma: float, lam: float, capacity: int) -> Rollout:
        """Step the running slots while `more(rounds the group has stepped)`, group after group
        (`VectorEnv.run_groups`, the pipeline stages). `steps["n"]`: transitions so far."""
        venv = self.venv()
        rollout = Rollout(RolloutBuffer(capacity))
        segments: list[tuple[list[int], dict | None]] = []  # (buffer rows of a trajectory part, bootstrap obs)
        was_training = self.policy.training
        self.policy.eval()
        rounds = [0] * len(venv.groups)  # steps each group has taken in

        def act(g: int, members: list[int]):
            slots = [i for i in members if self._obs[i] is not None]
            if not slots or not more(rounds[g]):
                return None
            actions = self._decode(rollout.buffer, slots)
            return dict(zip(slots, actions)), (g, slots, actions)

        def take(token, result) -> None:
            g, slots, actions = token
            self._absorb(rollout, segments, slots, actions, result, steps)
            rounds[g] += 1

        self.timings["env_s"] += venv.run_groups(act, take)
        buf = rollout.buffer
        for slot, flight in sorted(self._flights.items()):  # the epoch cuts the running episodes
            if flight.traj:
                buf.cut[flight.traj[-1]] = True
                segments.append((flight.traj, policy_obs(self._obs[slot])))
                flight.traj = []
        self._bootstrap(buf, segments)
        buf.finish([rows for rows, _ in segments], gamma, lam)
        self.policy.train(was_training)
        return rollout

    def _decode(self, buf: RolloutBuffer, slots: list[int]) -> list[dict]:
        """Sample the slots' actions and append their steps to the buffer (rewards come later)."""
        from recoverfly.policy.decode import act_inference
        from recoverfly.policy.inputs import build_inputs

        t0 = time.perf_counter()
        obs_batch = [policy_obs(self._obs[i]) for i in slots]
        out = act_inference(self.policy, build_inputs(self.policy, obs_batch), greedy=False,  # copied into the buffer
                            temperature=self.temperature, generator=self.generator)
        for j, slot in enumerate(slots):
            flight = self._flights[slot]
            flight.traj.append(buf.add(obs_batch[j], out.tokens[j], out.mask[j], out.logprobs[j],
                                       float(out.values[j]), flight.task.id, bool(out.actions[j]["invalid"]),
                                       visual=None if out.visual is None else out.visual[j]))
        self.timings["policy_s"] += time.perf_counter() - t0
        return out.actions

    def _absorb(self, rollout: Rollout, segments: list, slots: list[int], actions: list, result, steps: dict) -> None:
        """Record one group step's rewards and events, and close the episodes it ended."""
        buf = rollout.buffer
        observations, rewards, terminated, truncated, infos = result
        for slot in slots:
            self._obs[slot] = observations[slot]
        steps["n"] += len(slots)
        for slot, action in zip(slots, actions):
            info, flight = infos[slot], self._flights[slot]  # (a worker crash is replayed away)
            row = flight.traj[-1]
            reward = float(rewards[slot])
            buf.rewards[row] = reward
            buf.events[row] = (info.get("final_info") or info).get("event")
            flight.actions.append(action)
            flight.ret += reward
            rollout.invalid_actions += int(buf.invalid[row])
            if "episode" not in info:
                continue
            term, trunc = bool(terminated[slot]), bool(truncated[slot])
            buf.terminated[row], buf.truncated[row] = term, trunc
            summary = info["episode"]
            rollout.outcomes.append(EpisodeOutcome(
                task_id=flight.task.id, scene=flight.task.scene, replay=flight.replay,
                success=bool(summary["success"]), termination=summary["termination"] or "timeout",
                steps=len(flight.actions), ret=flight.ret,
            ))
            final_obs = policy_obs(info["final_observation"]) if trunc and not term else None
            segments.append((flight.traj, final_obs))
            del self._flights[slot]
            if self._obs[slot] is not None:  # auto-reset into the slot's next task
                task, replay = self._slot_task[slot]
                self._flights[slot] = _Flight(task, replay)

    def _bootstrap(self, buf: RolloutBuffer, segments: list[tuple[list[int], dict | None]]) -> None:
        """next_value: V of the next step inside a segment; V(the state reached) where the time
        limit truncated the episode or the epoch cut it; 0 on termination. The value of a state
        reached is a prefill's (`state_values`): the same as `act`'s, without decoding an action."""
        from recoverfly.policy.decode import state_values
        from recoverfly.policy.inputs import build_inputs

        finals = [(rows, obs) for rows, obs in segments if obs is not None]
        if finals:
            values = state_values(self.policy, build_inputs(self.policy, [obs for _, obs in finals]))
            for (rows, _), v in zip(finals, values.tolist()):
                buf.next_values[rows[-1]] = float(v)
        for rows, _ in segments:
            if len(rows) > 1:
                buf.next_values[rows[:-1]] = buf.values[rows[1:]]


def sorted_counts(values) -> dict[str, int]:
    """How often each value occurs, keys sorted (the log's count fields)."""
    return dict(sorted(Counter(values).items()))


def event_counts(outcomes: list[EpisodeOutcome]) -> dict[str, int]:
    """How the epoch's finished episodes ended."""
    return sorted_counts(o.termination for o in outcomes)


def step_event_counts(buffer: RolloutBuffer) -> dict[str, int]:
    """Every event raised on a step of the epoch, including those that did not end the episode."""
    return sorted_counts(e for e in buffer.events if e)


def mean_or_zero(values) -> float:
    values = list(values)
    return float(np.mean(values)) if values else 0.0
