"""`UavVlnEnv`: the gymnasium environment of one drone in one simulated scene.

A step rotates, then translates the kinematic drone (blocked moves leave it in place), renders
front RGB + depth and down RGB, runs the event tracker and computes the eq. 2 reward. The
simulator is a backend (`sim/backend.py`; PyBullet's `World` unless `backend_factory` says
otherwise), one per scene, cached per scene id (LRU, `max_worlds`, default 1 = only the current
scene's): an episode in the same scene only re-places the objects. A world the env leaves goes to
its `WorldPool` (`sim/world_pool.py`: the env slots of one process share one, `run.idle_worlds`),
so a slot that moves to a scene another slot left takes that world instead of building one.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Any, Callable

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from recoverfly.config import RecoverflyConfig
from recoverfly.sim.records import EpisodeRecord, ObjectRecord
from recoverfly.sim.backend import BackendFactory, SimBackend
from recoverfly.sim.events import PAPER_RULES, EpisodeRules, EventTracker, depth_too_close
from recoverfly.sim.kinematics import DronePose, kinematic_step
from recoverfly.sim.objects import build_object
from recoverfly.sim.prompt import PROMPT_CHARSET, PromptBuilder
from recoverfly.sim.reward import reward_terms
from recoverfly.sim.scene import get_scene
from recoverfly.sim.scene_spec import ObjectSpec, SceneSpec
from recoverfly.sim.world import World
from recoverfly.sim.world_pool import WorldPool

ENV_ID = "recoverfly/UavVln-v0"  # registered by `import recoverfly` (recoverfly/__init__.py, data/task_env.py)

SceneLookup = Callable[[str, Any], SceneSpec]
ObjectBuilder = Callable[[ObjectRecord], ObjectSpec]


def _default_scene_lookup(scene_id: str, data_cfg: Any) -> SceneSpec:
    return get_scene(scene_id, data_cfg)


def _default_object_builder(rec: ObjectRecord) -> ObjectSpec:
    return build_object(rec)


def parse_action(action: Any, cfg: RecoverflyConfig) -> tuple[np.ndarray, bool, bool]:
    """(command clipped to the configured ranges, land, invalid); invalid -> (0, 0, 0), no LAND."""
    invalid = bool(int(action.get("invalid", 0)))
    if invalid:
        return np.zeros(3), False, True
    a = cfg.sim.actions
    cmd = np.asarray(action["command"], dtype=np.float64).reshape(3)
    lo = np.array([a.forward[0], a.vertical[0], a.yaw[0]])
    hi = np.array([a.forward[1], a.vertical[1], a.yaw[1]])
    return np.clip(cmd, lo, hi), bool(int(action.get("land", 0))), False


class UavVlnEnv(gym.Env):
    """Target-object search flight; see the module docstring and docs/ARCHITECTURE.md for the API."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        cfg: RecoverflyConfig,
        scene_lookup: SceneLookup | None = None,
        object_builder: ObjectBuilder | None = None,
        default_episode: EpisodeRecord | None = None,
        max_worlds: int = 1,
        rules: EpisodeRules = PAPER_RULES,
        backend_factory: BackendFactory | None = None,
    ):
        self.cfg = cfg
        self.scene_lookup = scene_lookup or _default_scene_lookup
        self.object_builder = object_builder or _default_object_builder
        self.backend_factory = backend_factory or World
        self.default_episode = default_episode
        self.max_worlds = max(1, int(max_worlds))
        self._worlds: OrderedDict[str, SimBackend] = OrderedDict()  # in use by this env
        self.pool = WorldPool(0)  # its own, keeping nothing, until `share_worlds`
        n = cfg.sim.image_size
        a = cfg.sim.actions
        self.observation_space = spaces.Dict({
            "front_rgb": spaces.Box(0, 255, (n, n, 3), np.uint8),
            "down_rgb": spaces.Box(0, 255, (n, n, 3), np.uint8),
            "front_depth": spaces.Box(0.0, float(cfg.sim.far), (n, n), np.float32),
            "prompt": spaces.Text(max_length=cfg.prompt.max_chars, min_length=0, charset=PROMPT_CHARSET),
            "pose": spaces.Box(-np.inf, np.inf, (4,), np.float32),
        })
        self.action_space = spaces.Dict({
            "command": spaces.Box(np.array([a.forward[0], a.vertical[0], a.yaw[0]], np.float32),
                                  np.array([a.forward[1], a.vertical[1], a.yaw[1]], np.float32), dtype=np.float32),
            "land": spaces.Discrete(2),
            "invalid": spaces.Discrete(2),
        })
        self.tracker = EventTracker(cfg.events, rules)  # training: the paper's rules; evaluation: eval.*
        self.world: SimBackend | None = None  # the current scene's backend
        self.episode: EpisodeRecord | None = None
        self.pose: DronePose | None = None
        self._done = True

    # -- worlds --------------------------------------------------------------------------
    def share_worlds(self, pool: WorldPool) -> None:
        """Leave worlds to `pool`, and take them from it, from now on (`sim/vector.py` gives the
        slots of one process one pool)."""
        self.pool = pool

    def _world_for(self, scene_id: str) -> SimBackend:
        if scene_id in self._worlds:
            self._worlds.move_to_end(scene_id)
            return self._worlds[scene_id]
        while len(self._worlds) >= self.max_worlds:
            self.pool.give(*self._worlds.popitem(last=False))
        world = self.pool.take(scene_id)
        if world is None:
            world = self.backend_factory(self.scene_lookup(scene_id, self.cfg.data), self.cfg.sim)
        self._worlds[scene_id] = world
        return world

    # -- gymnasium API -------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        episode = (options or {}).get("episode") or self.default_episode
        if episode is None:
            raise ValueError("UavVlnEnv.reset needs options={'episode': EpisodeRecord} "
                             "(or a default_episode given to the constructor)")
        self.episode = episode
        self.world = self._world_for(episode.scene)
        objects = [self.object_builder(episode.target)] + [self.object_builder(d) for d in episode.distractors]
        self.world.place_objects(objects, target_index=0)
        s = episode.start
        self.pose = DronePose(s.x, s.y, s.z, s.yaw)
        self.target = tuple(float(v) for v in episode.target.position)
        self.distance = self._distance()
        self.tracker.reset(self.distance)
        self.prompt = PromptBuilder(self.cfg.prompt, episode.instruction, self.target)
        self.path_length = 0.0
        self.steps = 0
        self._done = False
        obs = self._observe()
        return obs, self._info(None, False, {"progress": 0.0, "event": 0.0, "invalid": 0.0})

    def step(self, action):
        if self._done:
            raise RuntimeError("episode is over: call reset() first")
        cmd, land, invalid = parse_action(action, self.cfg)
        prev = self.distance
        moved = 0.0
        collided = False
        commanded = None  # distance of the point the command aims at (oracle success by command)
        if not land:
            new = kinematic_step(self.pose, float(cmd[0]), float(cmd[1]), float(cmd[2]))
            commanded = math.dist(new.position, self.target)
            if self.world.sweep(self.pose.position, new.position):
                collided = True  # blocked: the drone stays where it was
            else:
                moved = math.dist(self.pose.position, new.position)
                self.pose = new
        obs = self._observe()
        if not collided and not land and depth_too_close(obs["front_depth"], self.cfg.sim):
            collided = True
        self.path_length += moved
        self.steps += 1
        self.distance = self._distance()
        out = self.tracker.update(moved, self.distance, land=land, collided=collided, commanded_distance=commanded)
        terms = reward_terms(prev, self.distance, out.event, invalid, self.cfg.reward)
        self._done = out.terminated or out.truncated
        return obs, float(sum(terms.values())), out.terminated, out.truncated, self._info(out.event, invalid, terms)

    def close(self):
        for w in self._worlds.values():
            w.close()
        self._worlds.clear()
        self.world = None

    # -- helpers -------------------------------------------------------------------------
    def _distance(self) -> float:
        return math.dist(self.pose.position, self.target)

    def _observe(self) -> dict[str, Any]:
        img = self.world.render(self.pose)
        p = self.pose
        img["prompt"] = self.prompt((p.x, p.y, p.z, p.yaw))
        img["pose"] = np.array([p.x, p.y, p.z, p.yaw], dtype=np.float32)
        return img

    def _info(self, event: str | None, invalid: bool, terms: dict[str, float]) -> dict[str, Any]:
        return {
            "position": self.pose.position,
            "distance": self.distance,
            "event": event,
            "path_length": self.path_length,
            "step": self.steps,
            "success": self.tracker.succeeded,
            "oracle_success": self.tracker.oracle_success,
            "invalid": invalid,
            "reward_terms": terms,
        }

