"""Small hand-made scenes, objects and episodes for tests and the env benchmark, and an
analytic simulator backend (`GeometryBackend`) that shows the env runs without PyBullet.

Everything here is a module-level function of plain arguments, so it pickles into vector-env
worker processes. Fixture scenes are named by id (`fixture_scene(scene_id)`):

- `fixture-empty`: a 200 m square with nothing in it.
- `fixture-wall`: a 0.2 m thick, 20 m wide, 30 m tall wall across x = 10.
- `fixture-city`: a 10 x 10 grid of box buildings (20 m blocks, 10 m streets, seeded heights).
"""

from __future__ import annotations

import math
import time

import numpy as np

from recoverfly.config.sim import SimConfig
from recoverfly.sim.records import EpisodeRecord, ObjectRecord, Pose
from recoverfly.sim.occupancy import Geometry
from recoverfly.sim.backend import outside_limits
from recoverfly.sim.kinematics import DronePose
from recoverfly.sim.objects import world_parts
from recoverfly.sim.scene_spec import Box, ObjectSpec, SceneSpec, Vec3

GROUND = (0.45, 0.5, 0.4, 1.0)
GREY = (0.6, 0.6, 0.62, 1.0)
COLOURS = {"red": (0.85, 0.1, 0.1, 1.0), "blue": (0.1, 0.2, 0.85, 1.0), "white": (0.95, 0.95, 0.95, 1.0)}
CITY_BLOCK_M = 20.0
CITY_STREET_M = 10.0
CITY_N = 10


def _city_buildings(seed: int) -> tuple[Box, ...]:
    rng = np.random.default_rng(seed)
    pitch = CITY_BLOCK_M + CITY_STREET_M
    out = []
    for i in range(CITY_N):
        for j in range(CITY_N):
            h = float(rng.uniform(10.0, 60.0))
            cx, cy = CITY_STREET_M + i * pitch + CITY_BLOCK_M / 2, CITY_STREET_M + j * pitch + CITY_BLOCK_M / 2
            shade = float(rng.uniform(0.4, 0.8))
            out.append(Box((cx, cy, h / 2), (CITY_BLOCK_M / 2, CITY_BLOCK_M / 2, h / 2), (shade, shade, shade, 1.0)))
    return tuple(out)


def fixture_scene(scene_id: str, data_cfg=None) -> SceneSpec:
    """A fixture scene by id (signature-compatible with `scene.get_scene`)."""
    if scene_id == "fixture-empty":
        return SceneSpec(scene_id, "fixture", 0, (-100.0, -100.0, 100.0, 100.0), 60.0, GROUND, ())
    if scene_id == "fixture-wall":
        wall = Box((10.0, 0.0, 15.0), (0.1, 10.0, 15.0), GREY)
        return SceneSpec(scene_id, "fixture", 0, (-100.0, -100.0, 100.0, 100.0), 60.0, GROUND, (wall,))
    if scene_id == "fixture-city":
        size = CITY_STREET_M + CITY_N * (CITY_BLOCK_M + CITY_STREET_M)
        return SceneSpec(scene_id, "fixture", 7, (0.0, 0.0, size, size), 80.0, GROUND, _city_buildings(7))
    raise KeyError(f"unknown fixture scene {scene_id!r}")


def fixture_object(rec: ObjectRecord) -> ObjectSpec:
    """A car-like 4 x 2 x 1.5 m box (any category), coloured by name (signature of `build_object`)."""
    body = Box((0.0, 0.0, 0.75), (2.0, 1.0, 0.75), COLOURS.get(rec.colour, COLOURS["red"]))
    return ObjectSpec(rec.category, rec.colour, rec.size, rec.position, rec.yaw, (body,))


def fixture_episode(
    scene: str = "fixture-empty",
    start: tuple[float, float, float, float] = (0.0, 0.0, 10.0, 0.0),
    target: tuple[float, float, float] = (50.0, 0.0, 0.0),
    distractors: tuple[tuple[float, float, float], ...] = (),
    episode_id: str = "fixture-0",
    instruction: str = "The target is a small red car.",
) -> EpisodeRecord:
    """An episode whose reference path is the straight line from start to target."""
    sx, sy, sz, syaw = start
    length = math.dist((sx, sy, sz), target)
    return EpisodeRecord(
        id=episode_id,
        split="train",
        scene=scene,
        target=ObjectRecord(category="car", colour="red", size="small", position=target),
        distractors=tuple(ObjectRecord(category="car", colour="blue", size="small", position=d) for d in distractors),
        start=Pose(x=sx, y=sy, z=sz, yaw=syaw),
        instruction=instruction,
        reference_path=((sx, sy, sz), target),
        reference_length=length,
        difficulty="easy" if length <= 250 else "hard",
        expert_actions=((min(5.0, length), 0.0, 0.0, 0),),
    )


def city_episodes(n: int, seed: int = 0) -> list[EpisodeRecord]:
    """`n` episodes in `fixture-city`: start and target in the streets, 40 to 150 m apart."""
    rng = np.random.default_rng(seed)
    pitch = CITY_BLOCK_M + CITY_STREET_M
    streets = [CITY_STREET_M / 2 + k * pitch for k in range(CITY_N + 1)]
    out = []
    while len(out) < n:
        sx, sy = float(rng.choice(streets)), float(rng.uniform(5.0, 300.0))
        tx, ty = float(rng.uniform(5.0, 300.0)), float(rng.choice(streets))
        if not 40.0 <= math.hypot(tx - sx, ty - sy) <= 150.0:
            continue
        yaw = float(rng.uniform(-math.pi, math.pi))
        out.append(fixture_episode("fixture-city", (sx, sy, 8.0, yaw), (tx, ty, 0.0), episode_id=f"city-{len(out)}"))
    return out


class GeometryBackend:
    """A simulator backend (`sim/backend.py`) without PyBullet: collisions from the expert's
    conservative numpy geometry (`sim/occupancy.py`), flat images (ground colour, sky above
    the horizon) and a depth image at the far plane. For tests: it flies the same kinematics,
    events and reward as the PyBullet world, and counts its calls. `render_s` makes each render
    (and each `bare_render`, the benchmark's reference) busy-wait that long: a known cost."""

    SKY = (150, 190, 235)

    def __init__(self, scene: SceneSpec, sim_cfg: SimConfig, render_s: float = 0.0):
        self.scene, self.cfg, self.render_s = scene, sim_cfg, render_s
        self.static = Geometry.from_scene(scene)
        self.geometry = self.static
        self.calls = {"place_objects": 0, "sweep": 0, "render": 0}

    def place_objects(self, objects: list[ObjectSpec], target_index: int = 0) -> None:
        self.calls["place_objects"] += 1
        parts = [part for obj in objects for part in world_parts(obj)]
        self.geometry = self.static.merged(Geometry.from_primitives(parts))

    def sweep(self, p0: Vec3, p1: Vec3) -> bool:
        self.calls["sweep"] += 1
        if outside_limits(p0, self.scene, self.cfg) or outside_limits(p1, self.scene, self.cfg):
            return True
        return self.geometry.segment_hits(p0, p1, self.cfg.drone_radius)

    def bare_render(self, pose: DronePose) -> None:
        end = time.perf_counter() + self.render_s
        while time.perf_counter() < end:
            pass

    def render(self, pose: DronePose) -> dict[str, np.ndarray]:
        self.calls["render"] += 1
        self.bare_render(pose)
        n = self.cfg.image_size
        ground = np.asarray([round(255 * c) for c in self.scene.ground_rgba[:3]], np.uint8)
        front = np.empty((n, n, 3), np.uint8)
        front[: n // 2], front[n // 2:] = self.SKY, ground
        down = np.broadcast_to(ground, (n, n, 3)).copy()
        return {"front_rgb": front, "down_rgb": down, "front_depth": np.full((n, n), self.cfg.far, np.float32)}

    def close(self) -> None:
        pass
