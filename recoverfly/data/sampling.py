"""Sampling one episode: target, distractors, landing point, start pose, instruction, expert.

Each episode draws from its own seeded generator, so an episode does not depend on how many
tries its predecessors needed, and the same config always yields the same records.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from recoverfly.config.data import DataConfig
from recoverfly.config.sim import EventsConfig, SimConfig
from recoverfly.sim.records import EpisodeRecord, ObjectRecord, Pose, Split
from recoverfly.data.expert import Expert, ExpertPlan
from recoverfly.sim.occupancy import Geometry
from recoverfly.errors import ConfigError
from recoverfly.sim.kinematics import wrap_angle
from recoverfly.sim.objects import COLOURS, SIZES, build_object, world_parts
from recoverfly.sim.scene_spec import Box, Cylinder, ObjectSpec, SceneSpec

Difficulty = Literal["easy", "hard"]
EDGE_M = 12.0  # keep objects and starts this far inside the city square
_TEMPLATES = (
    "The target is a {size} {colour} {category}.",
    "The target is a {colour} {category} of {size} size.",
    "The target is the {size} {colour} {category} on the ground.",
    "The target is a {size} {category}, coloured {colour}.",
)
_MAX_TRIES = 400


def describe(rec: ObjectRecord, variant: int) -> str:
    """The instruction: a description of the target (one of a few deterministic phrasings)."""
    return _TEMPLATES[variant % len(_TEMPLATES)].format(size=rec.size, colour=rec.colour, category=rec.category)


@dataclass
class SceneSampler:
    """Samples episodes in one scene; holds the scene's expert and its free ground cells."""

    scene: SceneSpec
    data: DataConfig
    sim: SimConfig
    events: EventsConfig

    def __post_init__(self) -> None:
        self.expert = Expert(self.scene, self.sim, self.events, self.data.expert_grid_m, self.data.expert_margin_m)
        hm = self.expert.hmap
        xmin, ymin, xmax, ymax = self.scene.bounds
        cells = np.argwhere(hm.top == 0.0)
        centres = np.stack([hm.x0 + (cells[:, 0] + 0.5) * hm.cell, hm.y0 + (cells[:, 1] + 0.5) * hm.cell], axis=1)
        inside = ((centres[:, 0] > xmin + EDGE_M) & (centres[:, 0] < xmax - EDGE_M)
                  & (centres[:, 1] > ymin + EDGE_M) & (centres[:, 1] < ymax - EDGE_M))
        self.ground = centres[inside]
        if len(self.ground) == 0:
            raise ConfigError(f"scene {self.scene.scene_id} has no free ground for objects; enlarge data.city_size_m")

    # -- objects ---------------------------------------------------------------------------
    def _object(self, rng: np.random.Generator, category: str, colour: str, xy: np.ndarray,
                placed: list[ObjectSpec]) -> ObjectSpec | None:
        size = str(rng.choice(list(SIZES)))
        yaw = float(rng.integers(4)) * math.pi / 2
        rec = ObjectRecord(category=category, colour=colour, size=size,
                           position=(round(float(xy[0]), 3), round(float(xy[1]), 3), 0.0), yaw=round(yaw, 6))
        spec = build_object(rec)
        lo, hi = _aabb(spec)
        if self.expert.geometry.box_overlaps(lo, hi, 1.0):
            return None
        for other in placed:
            olo, ohi = _aabb(other)
            if np.all(olo - 1.5 <= hi) and np.all(ohi + 1.5 >= lo):
                return None
        return spec

    def _distractor_kinds(self, rng: np.random.Generator, target: ObjectRecord, n: int,
                          categories: Sequence[str]) -> list[tuple[str, str]]:
        """Same category in another colour, another category in the same colour, then any other."""
        colours = [c for c in COLOURS if c != target.colour]
        others = [c for c in categories if c != target.category] or list(categories)
        kinds = [(target.category, str(rng.choice(colours))), (str(rng.choice(others)), target.colour)]
        while len(kinds) < n:
            cat, col = str(rng.choice(list(categories))), str(rng.choice(list(COLOURS)))
            if (cat, col) != (target.category, target.colour):
                kinds.append((cat, col))
        return kinds[:n]

    # -- one episode -----------------------------------------------------------------------
    def sample(self, rng: np.random.Generator, episode_id: str, split: Split, categories: Sequence[str],
               want: Difficulty) -> EpisodeRecord:
        d = self.data
        thr = d.easy_threshold_m
        lo_len, hi_len = (d.route_min_m, thr) if want == "easy" else (thr, d.route_max_m)
        for _ in range(_MAX_TRIES):
            objs = self._objects(rng, categories)
            if objs is None:
                continue
            target, distractors, land = objs
            for _ in range(6):
                start = self._start(rng, land, lo_len, hi_len)
                if start is None:
                    continue
                plan = self.expert.plan(start, land, target.position, [target, *distractors])
                if plan is None or _difficulty(plan.length, d) != want or not lo_len <= plan.length <= hi_len:
                    continue
                return self._record(rng, episode_id, split, target, distractors, start, plan)
        raise ConfigError(f"could not sample a {want} episode in scene {self.scene.scene_id} "
                           f"(route {lo_len:.0f}-{hi_len:.0f} m); enlarge data.city_size_m or the route range")

    def _objects(self, rng: np.random.Generator, categories: Sequence[str]):
        d = self.data
        xy = self.ground[int(rng.integers(len(self.ground)))] + rng.uniform(-0.5, 0.5, 2) * self.expert.hmap.cell
        target = self._object(rng, str(rng.choice(list(categories))), str(rng.choice(list(COLOURS))), xy, [])
        if target is None:
            return None
        trec = _record_of(target)
        n = int(rng.integers(d.distractors[0], d.distractors[1] + 1))
        placed = [target]
        for cat, col in self._distractor_kinds(rng, trec, n, categories):
            for _ in range(25):
                r = rng.uniform(*d.distractor_radius_m)
                a = rng.uniform(-math.pi, math.pi)
                p = np.asarray(target.position[:2]) + r * np.array([math.cos(a), math.sin(a)])
                i, j = self.expert.hmap.index(*p)
                if self.expert.hmap.top[i, j] > 0.0 or not self._inside(p):
                    continue
                spec = self._object(rng, cat, col, p, placed)
                if spec is not None:
                    placed.append(spec)
                    break
        if len(placed) - 1 < d.distractors[0]:
            return None
        land = self._landing(rng, target, placed)
        if land is None:
            return None
        return target, placed[1:], land

    def _landing(self, rng: np.random.Generator, target: ObjectSpec, placed: list[ObjectSpec]):
        """A hover point a few metres beside the target, free down to the ground."""
        d = self.data
        z = round(float(rng.uniform(*d.land_altitude_m)), 3)
        geom = self.expert.geometry.merged(_geometry(placed))
        r = self.sim.drone_radius + self.expert.verify_margin
        for _ in range(12):
            off = rng.uniform(*d.land_offset_m)
            a = rng.uniform(-math.pi, math.pi)
            x = target.position[0] + off * math.cos(a)
            y = target.position[1] + off * math.sin(a)
            if not self.expert.free_at(x, y, z) or not self._inside((x, y)):
                continue
            if geom.segment_hits((x, y, z), (x, y, self.sim.min_altitude), r + 0.5):
                continue
            return (round(x, 3), round(y, 3), z)
        return None

    def _start(self, rng: np.random.Generator, land: tuple[float, float, float], lo_len: float, hi_len: float):
        d = self.data
        z = round(float(rng.uniform(*d.cruise_altitude_m)), 3)
        z = max(z, land[2])
        want = rng.uniform(lo_len, hi_len)
        dist = max(want - (z - land[2]), 1.0) / float(rng.uniform(1.0, 1.25))
        for _ in range(10):
            a = rng.uniform(-math.pi, math.pi)
            x, y = land[0] + dist * math.cos(a), land[1] + dist * math.sin(a)
            if self._inside((x, y)) and self.expert.free_at(x, y, z):
                return (round(x, 3), round(y, 3), z, self._start_yaw(rng, (x, y), land))
        return None

    def _start_yaw(self, rng: np.random.Generator, xy, land) -> float:
        """Any heading at a spread of 180 deg; else the bearing to the target area +- the spread."""
        u = float(rng.uniform(-math.pi, math.pi))
        spread = self.data.start_yaw_spread_deg
        if spread >= 180.0:
            return round(u, 6)
        bearing = math.atan2(land[1] - xy[1], land[0] - xy[0])
        return round(wrap_angle(bearing + u * spread / 180.0), 6)

    def _inside(self, p) -> bool:
        xmin, ymin, xmax, ymax = self.scene.bounds
        return xmin + EDGE_M < p[0] < xmax - EDGE_M and ymin + EDGE_M < p[1] < ymax - EDGE_M

    def _record(self, rng: np.random.Generator, episode_id: str, split: Split, target: ObjectSpec,
                distractors: Sequence[ObjectSpec], start, plan: ExpertPlan) -> EpisodeRecord:
        trec = _record_of(target)
        length = round(plan.length, 3)
        return EpisodeRecord(
            id=episode_id,
            split=split,
            scene=self.scene.scene_id,
            target=trec,
            distractors=tuple(_record_of(o) for o in distractors),
            start=Pose(x=start[0], y=start[1], z=start[2], yaw=start[3]),
            instruction=describe(trec, int(rng.integers(len(_TEMPLATES)))),
            reference_path=tuple(tuple(round(v, 3) for v in p) for p in plan.path),
            reference_length=length,
            difficulty=_difficulty(length, self.data),
            expert_actions=plan.actions,
        )


def _difficulty(length: float, data: DataConfig) -> Difficulty:
    return "easy" if round(length, 3) <= data.easy_threshold_m else "hard"


def _record_of(spec: ObjectSpec) -> ObjectRecord:
    return ObjectRecord(category=spec.category, colour=spec.colour, size=spec.size,
                        position=spec.position, yaw=round(spec.yaw, 6))


def _aabb(spec: ObjectSpec) -> tuple[np.ndarray, np.ndarray]:
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for p in world_parts(spec):
        c = np.asarray(p.center)
        if isinstance(p, Box):
            e = np.asarray(p.half_extents)
        elif isinstance(p, Cylinder):
            e = np.array([p.radius, p.radius, p.height / 2])
        else:
            e = np.full(3, p.radius)
        lo = np.minimum(lo, c - e)
        hi = np.maximum(hi, c + e)
    return lo, hi


def _geometry(objects: Sequence[ObjectSpec]) -> Geometry:
    return Geometry.from_primitives([p for o in objects for p in world_parts(o)])
