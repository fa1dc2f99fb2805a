"""`WorldPool`: built worlds that no env slot is using, kept for the next slot that needs their scene.

Building a scene's world costs ~0.1 s and ~30 MiB on `default` (a PyBullet client and its
bodies), against ~6 ms for an env step. Each slot keeps the world of its current scene; the
slots of one process share one pool (`run.idle_worlds` worlds at most), so a slot that moves to
a scene another slot left takes that world instead of building one (issue 12: three rollout
epochs of a `default` stage over the train split's 19 scenes built 78 worlds with one world
per slot, 35 with the pool). A world's history never changes an episode's result (the objects
are placed afresh at every reset; `tests/sim/test_world_pool.py`,
`tests/eval/test_runner_scenes.py`), so neither does which world a slot gets.
"""

from __future__ import annotations

from recoverfly.sim.backend import SimBackend


class WorldPool:
    """Idle worlds by scene, the least recently left closed first beyond `capacity` (0: every
    world left is closed at once)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = max(0, int(capacity))
        self._idle: list[tuple[str, SimBackend]] = []  # least recently left first

    def __len__(self) -> int:
        return len(self._idle)

    def take(self, scene_id: str) -> SimBackend | None:
        """The most recently left idle world of this scene, now the caller's; None if there is none."""
        for k in range(len(self._idle) - 1, -1, -1):
            if self._idle[k][0] == scene_id:
                return self._idle.pop(k)[1]
        return None

    def give(self, scene_id: str, world: SimBackend) -> None:
        """A world its slot leaves: kept for `take`, or closed when the pool is full."""
        self._idle.append((scene_id, world))
        while len(self._idle) > self.capacity:
            self._idle.pop(0)[1].close()

    def close(self) -> None:
        while self._idle:
            self._idle.pop()[1].close()
