"""Dynamic failure replay (paper Section 3.3, Appendix B.3).

The pool stores task *initialisations*, never trajectories: a replayed task is re-rolled by
the current policy, so PPO data stays on-policy. Entry ``xi_i = (id, scene, failure, state,
attempts)`` with state in {active, solved, dropped}:

- a failed fresh task is added as active (attempts 0), or reactivated (attempts reset to 0,
  failure type updated) when it is already in the pool;
- a successful replay marks the entry solved; a failed replay increments attempts and drops
  the entry once attempts reach ``max_attempts`` (N_max = 2: dropped after 2 failed replays).

``EpisodeMixer`` decides at each reset whether the episode is a replay or a fresh task with
an exact deterministic schedule: reset i is a replay slot iff floor((i+1) eta) > floor(i eta),
so exactly a share eta of resets are replay slots (eta = 0.2: every fifth reset) and no
randomness is needed. A replay slot with no active entry becomes fresh (the slot is not
carried over, so replays never come in catch-up bursts). With ``replay.scope: scene`` (the
paper: "replay is conditioned on the sampled scene") the curriculum samples the scene first
and a replay slot takes an active entry of that scene, else the fresh task of that scene
(``trainer.TaskSource``); ``pool`` draws from the whole active pool.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, Literal

import numpy as np

from recoverfly.errors import CheckpointError
from recoverfly.io import make_output_dir, write_text

EntryState = Literal["active", "solved", "dropped"]
STATES: tuple[EntryState, ...] = ("active", "solved", "dropped")


@dataclass
class PoolEntry:
    task_id: str
    scene: str
    failure: str | None
    state: EntryState = "active"
    attempts: int = 0


class FailurePool:
    """The failure pool; entries keep insertion order, so sampling is reproducible."""

    def __init__(self, max_attempts: int = 2) -> None:
        if max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1, got {max_attempts}")
        self.max_attempts = max_attempts
        self._entries: dict[str, PoolEntry] = {}

    # -- updates -----------------------------------------------------------------------
    def record_fresh(self, task_id: str, scene: str, success: bool, failure: str | None) -> None:
        """Outcome of a fresh rollout. A success leaves the pool unchanged (only replays
        resolve entries); a failure adds the task or reactivates it with attempts 0."""
        if success:
            return
        entry = self._entries.get(task_id)
        if entry is None:
            self._entries[task_id] = PoolEntry(task_id, scene, failure)
        else:
            entry.state, entry.attempts, entry.failure, entry.scene = "active", 0, failure, scene

    def record_replay(self, task_id: str, success: bool, failure: str | None) -> EntryState:
        """Outcome of a replayed rollout; returns the entry's new state.

        Success -> solved. Failure of an active entry -> attempts += 1, dropped at
        ``max_attempts``. A failure reported for an entry that is no longer active (two
        slots replayed it at once) changes nothing.
        """
        if task_id not in self._entries:
            raise KeyError(f"task {task_id!r} is not in the failure pool")
        entry = self._entries[task_id]
        if success:
            entry.state = "solved"
        elif entry.state == "active":
            entry.attempts += 1
            entry.failure = failure
            if entry.attempts >= self.max_attempts:
                entry.state = "dropped"
        return entry.state

    # -- queries -----------------------------------------------------------------------
    def active_ids(self, scene: str | None = None) -> list[str]:
        """Active task ids in insertion order (of one scene, if given)."""
        return [e.task_id for e in self._entries.values()
                if e.state == "active" and (scene is None or e.scene == scene)]

    def has_active(self, scene: str | None = None) -> bool:
        return any(e.state == "active" and (scene is None or e.scene == scene) for e in self._entries.values())

    def sample(self, k: int, rng: np.random.Generator, scene: str | None = None) -> list[str]:
        """``k`` active task ids (of one scene, if given), uniformly: without replacement when
        ``k <= #active``; otherwise every active entry once (shuffled) and the rest with
        replacement. No active entry -> empty list."""
        if k < 0:
            raise ValueError(f"k must be >= 0, got {k}")
        ids = self.active_ids(scene)
        if not ids or k == 0:
            return []
        if k <= len(ids):
            return [ids[i] for i in rng.choice(len(ids), size=k, replace=False)]
        picks = list(rng.permutation(len(ids))) + list(rng.integers(0, len(ids), size=k - len(ids)))
        return [ids[i] for i in picks]

    def entry(self, task_id: str) -> PoolEntry:
        return self._entries[task_id]

    def counts(self) -> dict[str, int]:
        out = {s: 0 for s in STATES}
        for e in self._entries.values():
            out[e.state] += 1
        return out

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, task_id: object) -> bool:
        return task_id in self._entries

    # -- persistence -------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        """``{"entries": [{"task_id", "scene", "failure", "state", "attempts"}]}`` in order."""
        return {"entries": [asdict(e) for e in self._entries.values()]}

    @classmethod
    def from_json(cls, data: Any, max_attempts: int = 2, source: str = "replay pool") -> "FailurePool":
        """Inverse of ``to_json``; a malformed document raises ``CheckpointError``."""
        pool = cls(max_attempts)
        if not isinstance(data, dict) or set(data) != {"entries"} or not isinstance(data["entries"], list):
            raise CheckpointError(f"{source}: expected an object with one key 'entries' (a list)")
        keys = {"task_id", "scene", "failure", "state", "attempts"}
        for i, raw in enumerate(data["entries"]):
            where = f"{source}: entry {i}"
            if not isinstance(raw, dict) or set(raw) != keys:
                raise CheckpointError(f"{where}: expected keys {sorted(keys)}")
            if not isinstance(raw["task_id"], str) or not isinstance(raw["scene"], str):
                raise CheckpointError(f"{where}: task_id and scene must be strings")
            if raw["failure"] is not None and not isinstance(raw["failure"], str):
                raise CheckpointError(f"{where}: failure must be a string or null")
            if raw["state"] not in STATES:
                raise CheckpointError(f"{where}: state {raw['state']!r} is not one of {list(STATES)}")
            att = raw["attempts"]
            if not isinstance(att, int) or isinstance(att, bool) or att < 0:
                raise CheckpointError(f"{where}: attempts must be a non-negative integer")
            if raw["task_id"] in pool._entries:
                raise CheckpointError(f"{where}: duplicate task_id {raw['task_id']!r}")
            pool._entries[raw["task_id"]] = PoolEntry(**raw)
        return pool

    def save(self, path: str | Path) -> None:
        """Write ``replay_pool.json`` atomically."""
        path = Path(path)
        write_text(make_output_dir(path.parent) / path.name, json.dumps(self.to_json(), indent=1))

    @classmethod
    def load(cls, path: str | Path, max_attempts: int = 2) -> "FailurePool":
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError as exc:
            raise CheckpointError(f"{path}: replay pool file is missing") from exc
        except json.JSONDecodeError as exc:
            raise CheckpointError(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno})") from exc
        return cls.from_json(data, max_attempts, source=str(path))


class EpisodeMixer:
    """Replay-or-fresh decision per reset with an exact share ``eta`` of replay slots."""

    def __init__(self, eta: float) -> None:
        if not 0.0 <= eta < 1.0:
            raise ValueError(f"eta must lie in [0, 1), got {eta}")
        self.eta = eta
        self._eta = Fraction(eta).limit_denominator(10**6)  # 0.2 -> 1/5 exactly
        self.resets = 0
        self.replays = 0

    def is_replay_slot(self, index: int) -> bool:
        """Whether reset number ``index`` (0-based) is a replay slot."""
        return int((index + 1) * self._eta) > int(index * self._eta)

    def replay_slots(self, n: int) -> int:
        """Replay slots among the first ``n`` resets: exactly floor(n eta)."""
        return int(n * self._eta)

    def next(self, pool_has_active: bool) -> Literal["replay", "fresh"]:
        """Decide the next reset: ``"replay"`` on a replay slot with an active pool."""
        replay = self.is_replay_slot(self.resets) and pool_has_active
        self.resets += 1
        self.replays += int(replay)
        return "replay" if replay else "fresh"

    def state_dict(self) -> dict[str, Any]:
        return {"eta": self.eta, "resets": self.resets, "replays": self.replays}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("eta") != self.eta:
            raise CheckpointError(f"replay mixer state has eta {state.get('eta')}, the config says {self.eta}")
        self.resets, self.replays = int(state["resets"]), int(state["replays"])
