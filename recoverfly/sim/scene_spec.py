"""Plain-data description of a city scene, shared by the generator, the world and the expert.

Coordinates: metres, right-handed, z up; yaw 0 looks along +x, positive yaw turns left
(counter-clockwise seen from above). Nothing here imports PyBullet, so the expert planner and
the dataset generator can use a scene without a physics client.
"""

from __future__ import annotations

from dataclasses import dataclass, field

Vec3 = tuple[float, float, float]
RGBA = tuple[float, float, float, float]


@dataclass(frozen=True)
class Box:
    """An axis-aligned box (building, wall, object part); `center` is its geometric centre."""

    center: Vec3
    half_extents: Vec3
    rgba: RGBA


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder (pole, tree trunk, object part); `center` is its geometric centre."""

    center: Vec3
    radius: float
    height: float
    rgba: RGBA


@dataclass(frozen=True)
class Sphere:
    """A sphere (tree crown, object part)."""

    center: Vec3
    radius: float
    rgba: RGBA


Primitive = Box | Cylinder | Sphere


@dataclass(frozen=True)
class ObjectSpec:
    """A target or distractor object: primitives relative to `position` (base centre on the ground)."""

    category: str
    colour: str
    size: str
    position: Vec3
    yaw: float
    parts: tuple[Primitive, ...]

    @property
    def description(self) -> str:
        return f"The target is a {self.size} {self.colour} {self.category}."


@dataclass(frozen=True)
class SceneSpec:
    """One procedurally generated city ("map")."""

    scene_id: str
    style: str
    seed: int
    bounds: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax
    ceiling: float
    ground_rgba: RGBA
    buildings: tuple[Box, ...]
    obstacles: tuple[Primitive, ...] = field(default=())  # thin poles, trees
