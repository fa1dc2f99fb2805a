"""Scene curriculum (paper Section 3.4, Appendix A.1): which fresh training task comes next.

Input: ``scenes``, a mapping scene -> task ids in a fixed order (``group_by_scene`` builds it
from episode records); N_c = len(scenes[c]). Every sampler works in *cycles*: a cycle is a
list of task ids drawn at its start from the caller's numpy Generator, then served in order.

- ``EmpiricalSampler`` (stage I): a cycle is a shuffled pass over all tasks, i.e. uniform over
  tasks without replacement per epoch, so scene c is chosen with P_1(c) = N_c / sum N and
  within a scene every task is equally likely; no task repeats before all were used.
- ``QuotaSampler`` (stage II): q selections per scene per cycle, shuffled. A rare scene
  (N_c < rare_threshold) with N_c <= q contributes all its episodes once, then q - N_c draws
  with replacement; every other scene draws q from its own without-replacement stream (a
  shuffled pass over its episodes, reshuffled when used up, continued across cycles).
- ``UniformSampler``: one selection per scene per cycle (equal scene probability), each from
  the scene's without-replacement stream.

``next(rng)`` is deterministic given the rng; ``state_dict()`` holds the sampler's own state
(JSON-ready) and, with the rng's ``bit_generator.state``, resumes exactly.
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from recoverfly.errors import CheckpointError, ConfigError, DataError
from recoverfly.rl.replay import EpisodeMixer


def group_by_scene(records: Iterable[Any]) -> dict[str, list[str]]:
    """``{scene: [record.id, ...]}`` in first-seen scene order and record order."""
    out: dict[str, list[str]] = {}
    for rec in records:
        out.setdefault(rec.scene, []).append(rec.id)
    return out


class _Stream:
    """Without-replacement draws from one scene, reshuffled when used up."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.order: list[int] = []
        self.pos = 0

    def take(self, k: int, rng: np.random.Generator) -> list[int]:
        out: list[int] = []
        while len(out) < k:
            if self.pos >= len(self.order):
                self.order = [int(i) for i in rng.permutation(self.n)]
                self.pos = 0
            step = min(k - len(out), len(self.order) - self.pos)
            out.extend(self.order[self.pos : self.pos + step])
            self.pos += step
        return out


class SceneSampler:
    """Base: cycle bookkeeping, scene lookup and resumable state."""

    name = "base"

    def __init__(self, scenes: Mapping[str, Sequence[str]]) -> None:
        if not scenes:
            raise DataError("the curriculum needs at least one training scene")
        self.scenes: dict[str, list[str]] = {}
        self._scene_of: dict[str, str] = {}
        for scene, ids in scenes.items():
            ids = list(ids)
            if not ids:
                raise DataError(f"scene {scene!r} has no training episodes")
            for tid in ids:
                if tid in self._scene_of:
                    raise DataError(f"task id {tid!r} appears twice (scenes {self._scene_of[tid]!r}, {scene!r})")
                self._scene_of[tid] = scene
            self.scenes[scene] = ids
        self._streams = {scene: _Stream(len(ids)) for scene, ids in self.scenes.items()}
        self.cycle: list[str] = []
        self.pos = 0
        self.cycles = 0

    def counts(self) -> dict[str, int]:
        return {scene: len(ids) for scene, ids in self.scenes.items()}

    def scene_of(self, task_id: str) -> str:
        return self._scene_of[task_id]

    def cycle_length(self) -> int:
        raise NotImplementedError

    def _new_cycle(self, rng: np.random.Generator) -> list[str]:
        raise NotImplementedError

    def _stream(self, scene: str, k: int, rng: np.random.Generator) -> list[str]:
        ids = self.scenes[scene]
        return [ids[i] for i in self._streams[scene].take(k, rng)]

    def next(self, rng: np.random.Generator) -> str:
        """The next fresh task id."""
        if self.pos >= len(self.cycle):
            self.cycle = self._new_cycle(rng)
            self.pos = 0
            self.cycles += 1
        tid = self.cycle[self.pos]
        self.pos += 1
        return tid

    def state_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "cycle": list(self.cycle),
            "pos": self.pos,
            "cycles": self.cycles,
            "streams": {s: {"order": list(st.order), "pos": st.pos} for s, st in self._streams.items()},
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state.get("name") != self.name:
            raise CheckpointError(f"curriculum state is for sampler {state.get('name')!r}, not {self.name!r}")
        streams = state.get("streams", {})
        if set(streams) != set(self.scenes):
            raise CheckpointError("curriculum state lists other scenes than the training set")
        unknown = [t for t in state["cycle"] if t not in self._scene_of]
        if unknown:
            raise CheckpointError(f"curriculum state names unknown task ids, e.g. {unknown[0]!r}")
        for scene, st in streams.items():
            order = [int(i) for i in st["order"]]
            if sorted(order) != (list(range(len(self.scenes[scene]))) if order else []):
                raise CheckpointError(f"curriculum state of scene {scene!r} does not match its episode count")
            self._streams[scene].order, self._streams[scene].pos = order, int(st["pos"])
        self.cycle, self.pos, self.cycles = list(state["cycle"]), int(state["pos"]), int(state["cycles"])


class EmpiricalSampler(SceneSampler):
    """Stage I: P_1(c) = N_c / sum N (a shuffled pass over all tasks per cycle)."""

    name = "empirical"

    def __init__(self, scenes: Mapping[str, Sequence[str]]) -> None:
        super().__init__(scenes)
        self._all = [tid for ids in self.scenes.values() for tid in ids]

    def cycle_length(self) -> int:
        return len(self._all)

    def _new_cycle(self, rng: np.random.Generator) -> list[str]:
        return [self._all[i] for i in rng.permutation(len(self._all))]


class QuotaSampler(SceneSampler):
    """Stage II: an equal quota of q selections per scene per cycle."""

    name = "quota"

    def __init__(self, scenes: Mapping[str, Sequence[str]], quota: int = 100, rare_threshold: int = 100) -> None:
        if quota < 1 or rare_threshold < 1:
            raise ConfigError(f"quota and rare_threshold must be >= 1, got {quota}, {rare_threshold}")
        super().__init__(scenes)
        self.quota = quota
        self.rare_threshold = rare_threshold

    def rare_scenes(self) -> list[str]:
        return [s for s, ids in self.scenes.items() if len(ids) < self.rare_threshold]

    def cycle_length(self) -> int:
        return self.quota * len(self.scenes)

    def _new_cycle(self, rng: np.random.Generator) -> list[str]:
        cycle: list[str] = []
        rare = set(self.rare_scenes())
        for scene, ids in self.scenes.items():
            if scene in rare and len(ids) <= self.quota:
                extra = rng.integers(0, len(ids), size=self.quota - len(ids))
                cycle.extend(ids)
                cycle.extend(ids[int(i)] for i in extra)
            else:
                cycle.extend(self._stream(scene, self.quota, rng))
        return [cycle[i] for i in rng.permutation(len(cycle))]


class UniformSampler(SceneSampler):
    """Equal probability per scene: one selection per scene per cycle, shuffled."""

    name = "uniform"

    def cycle_length(self) -> int:
        return len(self.scenes)

    def _new_cycle(self, rng: np.random.Generator) -> list[str]:
        cycle = [self._stream(scene, 1, rng)[0] for scene in self.scenes]
        return [cycle[i] for i in rng.permutation(len(cycle))]


SAMPLERS = {"empirical": EmpiricalSampler, "quota": QuotaSampler, "uniform": UniformSampler}


def make_sampler(
    name: str, scenes: Mapping[str, Sequence[str]], quota: int = 100, rare_threshold: int = 100
) -> SceneSampler:
    """The sampler of ``cfg.curriculum.stage1`` / ``stage2`` by name."""
    if name == "quota":
        return QuotaSampler(scenes, quota, rare_threshold)
    if name in SAMPLERS:
        return SAMPLERS[name](scenes)
    raise ConfigError(f"unknown curriculum sampler {name!r}; choose one of {sorted(SAMPLERS)}")


# -- budget arithmetic (Appendix A.2) ----------------------------------------------------
def fresh_task_budget(n_train: int, fresh_fraction: float) -> int:
    """Fresh tasks per stage: ``fresh_fraction * n_train`` rounded half up, at least 1."""
    if n_train < 1 or fresh_fraction <= 0:
        raise ConfigError(f"need n_train >= 1 and fresh_fraction > 0, got {n_train}, {fresh_fraction}")
    return max(1, math.floor(n_train * fresh_fraction + 0.5))


def rollout_budget_fraction(fresh_fraction: float, eta: float) -> float:
    """Rollouts per stage as a share of the training set: replays are a share eta of all
    episodes, so ``fresh / (1 - eta)`` (paper: 0.25 / 0.8 = 31.25%)."""
    if not 0 <= eta < 1:
        raise ConfigError(f"eta must lie in [0, 1), got {eta}")
    return fresh_fraction / (1.0 - eta)


def total_episode_budget(n_fresh: int, eta: float) -> int:
    """Smallest episode count E whose ``EpisodeMixer(eta)`` schedule holds ``n_fresh`` fresh
    slots (E - floor(E eta) >= n_fresh), i.e. about ``n_fresh / (1 - eta)``."""
    mixer = EpisodeMixer(eta)
    e = max(n_fresh, math.floor((n_fresh - 1) / (1.0 - eta)) - 1)  # a lower bound of E
    while e - mixer.replay_slots(e) < n_fresh:
        e += 1
    return e
