"""Agents that `evaluate` can run: the baselines (expert, random, fixed) and a trained policy.

An agent acts for a batch of env slots at once. `begin(slot, episode, seed)` tells it that a slot
starts (or restarts) an episode, so per-episode state (the expert's step index, a random
stream) is keyed by slot.
"""

from __future__ import annotations

import zlib
from pathlib import Path
from typing import Protocol

import numpy as np

from recoverfly.config import RecoverflyConfig
from recoverfly.sim.records import EpisodeRecord
from recoverfly.errors import UserError
from recoverfly.rl.run_dir import fingerprint, newest_checkpoint, policy_name, resolve_checkpoint

BASELINES = ("expert", "random", "fixed")


def make_action(command, land: bool = False, invalid: bool = False) -> dict:
    return {
        "command": np.asarray(command, dtype=np.float32),
        "land": int(land),
        "invalid": int(invalid),
    }


class Agent(Protocol):
    name: str

    def begin(self, slot: int, episode: EpisodeRecord, seed: int) -> None: ...

    def act(self, slots: list[int], observations: list[dict]) -> list[dict]: ...


class ExpertAgent:
    """Replays the privileged planner's commands: the analogue of the paper's Human row."""

    name = "expert"

    def __init__(self) -> None:
        self._plans: dict[int, tuple] = {}
        self._step: dict[int, int] = {}

    def begin(self, slot: int, episode: EpisodeRecord, seed: int) -> None:
        self._plans[slot] = episode.expert_actions
        self._step[slot] = 0

    def act(self, slots: list[int], observations: list[dict]) -> list[dict]:
        actions = []
        for slot in slots:
            plan, k = self._plans[slot], self._step[slot]
            self._step[slot] = k + 1
            if k >= len(plan):  # past the plan: land where we are
                actions.append(make_action((0.0, 0.0, 0.0), land=True))
                continue
            dx, dz, dpsi, land = plan[k]
            actions.append(make_action((dx, dz, dpsi), land=bool(land)))
        return actions


class RandomAgent:
    """Uniform commands over the configured ranges, never LAND (the paper's Random Action)."""

    name = "random"

    def __init__(self, cfg: RecoverflyConfig) -> None:
        a = cfg.sim.actions
        self._lo = np.array([a.forward[0], a.vertical[0], a.yaw[0]])
        self._hi = np.array([a.forward[1], a.vertical[1], a.yaw[1]])
        self._rng: dict[int, np.random.Generator] = {}

    def begin(self, slot: int, episode: EpisodeRecord, seed: int) -> None:
        self._rng[slot] = np.random.default_rng([seed, zlib.crc32(episode.id.encode())])

    def act(self, slots: list[int], observations: list[dict]) -> list[dict]:
        return [make_action(self._rng[s].uniform(self._lo, self._hi)) for s in slots]


class FixedAgent:
    """The same predefined command every step (the paper's Fixed Action)."""

    name = "fixed"

    def __init__(self, cfg: RecoverflyConfig) -> None:
        self._command = cfg.eval.fixed_command

    def begin(self, slot: int, episode: EpisodeRecord, seed: int) -> None:
        pass

    def act(self, slots: list[int], observations: list[dict]) -> list[dict]:
        return [make_action(self._command) for _ in slots]


class PolicyAgent:
    """A trained VLA checkpoint, decoded greedily by default (as AerialVLA evaluates)."""

    def __init__(self, cfg: RecoverflyConfig, checkpoint: Path, name: str | None = None) -> None:
        import torch

        from recoverfly.policy.checkpoint import load_policy
        from recoverfly.policy.device import check_device
        from recoverfly.rl.loop import configure_torch

        self.name = name or checkpoint.name
        self.fingerprint = fingerprint(checkpoint)  # which training produced it: stale results are refused
        configure_torch(cfg.run.threads)
        self._policy = load_policy(checkpoint, cfg, device=check_device(cfg.run.device))
        self._policy.eval()
        self._greedy = cfg.eval.greedy
        self._temperature = cfg.eval.temperature
        self._generators: dict[int, torch.Generator] = {}

    def begin(self, slot: int, episode: EpisodeRecord, seed: int) -> None:
        """Sampled decoding draws from a generator of its own per (episode, seed), so the result
        does not depend on the batch size, the slot, or an interrupted-and-resumed evaluation."""
        import torch

        if not self._greedy:
            key = np.random.SeedSequence([seed, zlib.crc32(episode.id.encode())]).generate_state(1)[0]
            self._generators[slot] = torch.Generator().manual_seed(int(key))

    def act(self, slots: list[int], observations: list[dict]) -> list[dict]:
        from recoverfly.policy.decode import act_inference
        from recoverfly.policy.inputs import build_inputs

        inputs = build_inputs(self._policy, observations)
        generators = None if self._greedy else [self._generators[s] for s in slots]
        out = act_inference(self._policy, inputs, greedy=self._greedy, temperature=self._temperature,
                            generator=generators)
        return out.actions


def make_agent(cfg: RecoverflyConfig, policy: str | None) -> Agent:
    """`expert | random | fixed | CHECKPOINT_DIR`, or the newest checkpoint of the run."""
    if policy == "expert":
        return ExpertAgent()
    if policy == "random":
        return RandomAgent(cfg)
    if policy == "fixed":
        return FixedAgent(cfg)
    if policy is None:
        checkpoint = newest_checkpoint(cfg)
        return PolicyAgent(cfg, checkpoint, name=policy_name(checkpoint))
    path = Path(policy)
    if not path.exists():
        raise UserError(f"--policy {policy!r}: not a baseline ({', '.join(BASELINES)}) nor an existing checkpoint directory")
    return PolicyAgent(cfg, resolve_checkpoint(path, "recoverfly pretrain"), name=policy_name(path))
