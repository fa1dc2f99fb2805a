"""The object catalogue: categories, colours and sizes of targets and distractors.

`build_object` turns an `ObjectRecord` into primitives in the OBJECT frame, as `ObjectSpec`
defines them: relative to `position` (the base centre on the ground) at yaw 0; the world turns
each part by `spec.yaw` about the base and offsets it by `position`. `world_parts` applies the
same transform for the expert's numpy checker. The yaw is rounded to a quarter turn, so a
turned box is still axis-aligned in the world. Categories are built at a scale where a target covers at least 16 pixels
of a 64x64, 90-degree camera from 20 m (a side or top silhouette of at least 6.25 m^2, one pixel
being 0.625 m there); people (about 2.9x life size), bicycles, benches and tents are therefore
scaled up, keeping their proportions so they stay recognisable.
"""

from __future__ import annotations

import math
from typing import Callable

from recoverfly.sim.records import ObjectRecord
from recoverfly.sim.scene_spec import RGBA, Box, Cylinder, ObjectSpec, Primitive, Sphere

TRAIN_CATEGORIES: tuple[str, ...] = ("car", "truck", "bus", "van", "person", "bench", "tent", "bicycle")
# Held out for test-unseen-object: never in train, test-seen or test-unseen-map.
UNSEEN_CATEGORIES: tuple[str, ...] = ("boat", "excavator", "parasol", "forklift")

COLOURS: dict[str, RGBA] = {
    "red": (0.85, 0.1, 0.1, 1.0),
    "blue": (0.1, 0.25, 0.85, 1.0),
    "green": (0.1, 0.65, 0.2, 1.0),
    "yellow": (0.95, 0.85, 0.1, 1.0),
    "white": (0.95, 0.95, 0.95, 1.0),
    "black": (0.08, 0.08, 0.08, 1.0),
    "orange": (0.95, 0.5, 0.05, 1.0),
    "purple": (0.55, 0.15, 0.7, 1.0),
}
# Linear scale applied to a category's base dimensions.
SIZES: dict[str, float] = {"small": 0.9, "medium": 1.0, "large": 1.2}
# Extra scale of small categories so that even a small one is visible from 20 m.
_CATEGORY_SCALE: dict[str, float] = {"person": 1.45, "bicycle": 1.2, "bench": 1.1, "tent": 1.05}

_DARK: RGBA = (0.12, 0.12, 0.12, 1.0)
_LIGHT: RGBA = (0.75, 0.75, 0.75, 1.0)
_GLASS: RGBA = (0.35, 0.55, 0.7, 1.0)

# A part in the object frame: ("box", (cx, cy, cz), (hx, hy, hz), role) | ("cyl", (cx, cy, cz), r, h, role)
# | ("sph", (cx, cy, cz), r, role); role "body" takes the object's colour, others a fixed one.
_Part = tuple


def _wheels(length: float, width: float, radius: float) -> list[_Part]:
    x = 0.32 * length
    y = width / 2 - radius  # inside the body footprint
    # Wheels as short vertical cylinders at the corners (seen from above and the side).
    return [("cyl", (sx * x, sy * y, radius), radius, 2 * radius, "dark") for sx in (-1, 1) for sy in (-1, 1)]


def _car() -> list[_Part]:
    return [
        ("box", (0.0, 0.0, 0.75), (2.25, 0.9, 0.4), "body"),
        ("box", (-0.2, 0.0, 1.3), (1.2, 0.8, 0.25), "glass"),
        *_wheels(4.5, 1.8, 0.35),
    ]


def _van() -> list[_Part]:
    return [
        ("box", (0.0, 0.0, 1.25), (2.5, 1.0, 0.9), "body"),
        ("box", (2.3, 0.0, 1.6), (0.2, 0.85, 0.35), "glass"),
        *_wheels(5.0, 2.0, 0.4),
    ]


def _truck() -> list[_Part]:
    return [
        ("box", (2.6, 0.0, 1.5), (0.9, 1.2, 1.1), "body"),
        ("box", (-1.0, 0.0, 1.9), (2.6, 1.25, 1.5), "light"),
        ("box", (-1.0, 0.0, 3.45), (2.6, 1.25, 0.05), "body"),
        *_wheels(7.0, 2.5, 0.5),
    ]


def _bus() -> list[_Part]:
    return [
        ("box", (0.0, 0.0, 1.7), (6.0, 1.25, 1.3), "body"),
        ("box", (0.0, 0.0, 2.3), (5.6, 1.27, 0.35), "glass"),
        *_wheels(12.0, 2.5, 0.5),
    ]


def _person() -> list[_Part]:
    # Modelled at twice life size (1.8 m -> 3.6 m); _CATEGORY_SCALE enlarges it further.
    return [
        ("cyl", (0.0, -0.25, 0.85), 0.22, 1.7, "dark"),
        ("cyl", (0.0, 0.25, 0.85), 0.22, 1.7, "dark"),
        ("box", (0.0, 0.0, 2.45), (0.35, 0.6, 0.75), "body"),
        ("sph", (0.0, 0.0, 3.5), 0.38, "light"),
    ]


def _bench() -> list[_Part]:
    return [
        ("box", (0.0, 0.0, 0.5), (1.5, 0.45, 0.08), "body"),
        ("box", (-0.4, 0.0, 1.0), (0.08, 1.5, 0.45), "body"),
        ("box", (0.0, -1.3, 0.25), (0.4, 0.08, 0.25), "dark"),
        ("box", (0.0, 1.3, 0.25), (0.4, 0.08, 0.25), "dark"),
    ]


def _tent() -> list[_Part]:
    return [
        ("box", (0.0, 0.0, 0.8), (1.5, 1.5, 0.8), "body"),
        ("box", (0.0, 0.0, 1.8), (1.1, 1.1, 0.2), "body"),
        ("box", (0.0, 0.0, 2.15), (0.6, 0.6, 0.15), "light"),
    ]


def _bicycle() -> list[_Part]:
    # Modelled at twice life size (3.6 m long, 2.2 m tall).
    return [
        ("cyl", (-1.1, 0.0, 0.7), 0.7, 0.12, "dark"),
        ("cyl", (1.1, 0.0, 0.7), 0.7, 0.12, "dark"),
        ("box", (0.0, 0.0, 1.3), (1.1, 0.08, 0.08), "body"),
        ("box", (-0.5, 0.0, 1.0), (0.08, 0.08, 0.45), "body"),
        ("box", (-0.5, 0.0, 1.55), (0.25, 0.15, 0.06), "dark"),
        ("box", (1.0, 0.0, 1.8), (0.06, 0.5, 0.06), "light"),
    ]


def _boat() -> list[_Part]:
    return [
        ("box", (0.0, 0.0, 0.6), (3.0, 1.2, 0.6), "body"),
        ("box", (3.3, 0.0, 0.7), (0.3, 0.7, 0.5), "body"),
        ("box", (-0.8, 0.0, 1.6), (1.0, 0.8, 0.4), "light"),
        ("cyl", (0.5, 0.0, 3.0), 0.08, 3.6, "light"),
    ]


def _excavator() -> list[_Part]:
    return [
        ("box", (0.0, 0.0, 0.45), (2.2, 1.5, 0.45), "dark"),
        ("box", (0.0, 0.0, 1.5), (1.5, 1.2, 0.6), "body"),
        ("box", (-0.6, 0.6, 2.6), (0.6, 0.5, 0.5), "glass"),
        ("box", (2.4, 0.0, 2.6), (1.2, 0.2, 0.2), "body"),
        ("box", (3.5, 0.0, 1.5), (0.2, 0.2, 1.0), "body"),
        ("box", (3.6, 0.0, 0.35), (0.4, 0.6, 0.3), "dark"),
    ]


def _parasol() -> list[_Part]:
    return [
        ("cyl", (0.0, 0.0, 0.1), 0.6, 0.2, "dark"),
        ("cyl", (0.0, 0.0, 1.4), 0.1, 2.6, "light"),
        ("cyl", (0.0, 0.0, 2.8), 1.8, 0.3, "body"),
        ("sph", (0.0, 0.0, 3.0), 0.3, "body"),
    ]


def _forklift() -> list[_Part]:
    return [
        ("box", (0.0, 0.0, 0.7), (1.3, 0.7, 0.45), "body"),
        ("box", (-0.4, 0.0, 1.8), (0.6, 0.6, 0.65), "glass"),
        ("box", (1.45, 0.0, 1.6), (0.1, 0.6, 1.4), "dark"),
        ("box", (1.9, 0.0, 0.15), (0.45, 0.5, 0.05), "dark"),
        *_wheels(2.8, 1.4, 0.35),
    ]


_BUILDERS: dict[str, Callable[[], list[_Part]]] = {
    "car": _car, "truck": _truck, "bus": _bus, "van": _van, "person": _person, "bench": _bench,
    "tent": _tent, "bicycle": _bicycle, "boat": _boat, "excavator": _excavator, "parasol": _parasol,
    "forklift": _forklift,
}
assert set(_BUILDERS) == set(TRAIN_CATEGORIES) | set(UNSEEN_CATEGORIES)


def quarter_turns(yaw: float) -> int:
    """The yaw rounded to a whole number of quarter turns (0..3): boxes stay axis-aligned."""
    return int(round(yaw / (math.pi / 2))) % 4


def _rotate(x: float, y: float, turns: int) -> tuple[float, float]:
    for _ in range(turns):
        x, y = -y, x
    return x, y


def _colour(role: str, body: RGBA, colour: str) -> RGBA:
    if role == "body":
        return body
    if role == "dark":
        return (0.3, 0.3, 0.3, 1.0) if colour == "black" else _DARK
    if role == "glass":
        return _GLASS
    return _LIGHT


def build_object(rec: ObjectRecord) -> ObjectSpec:
    """Primitive parts of a catalogue object in its own frame (see the module docstring)."""
    if rec.category not in _BUILDERS:
        raise ValueError(f"unknown object category {rec.category!r}")
    if rec.colour not in COLOURS:
        raise ValueError(f"unknown object colour {rec.colour!r}")
    if rec.size not in SIZES:
        raise ValueError(f"unknown object size {rec.size!r}")
    s = SIZES[rec.size] * _CATEGORY_SCALE.get(rec.category, 1.0)
    body = COLOURS[rec.colour]
    parts: list[Primitive] = []
    for part in _BUILDERS[rec.category]():
        kind, (cx, cy, cz) = part[0], part[1]
        centre = (cx * s, cy * s, cz * s)
        rgba = _colour(part[-1], body, rec.colour)
        if kind == "box":
            hx, hy, hz = part[2]
            parts.append(Box(centre, (hx * s, hy * s, hz * s), rgba))
        elif kind == "cyl":
            parts.append(Cylinder(centre, part[2] * s, part[3] * s, rgba))
        else:
            parts.append(Sphere(centre, part[2] * s, rgba))
    yaw = quarter_turns(rec.yaw) * math.pi / 2
    return ObjectSpec(rec.category, rec.colour, rec.size, tuple(rec.position), yaw, tuple(parts))


def world_parts(spec: ObjectSpec) -> tuple[Primitive, ...]:
    """The parts in world coordinates: turned by the (quarter-turn) yaw, offset by the position."""
    turns = quarter_turns(spec.yaw)
    px, py, pz = spec.position
    out: list[Primitive] = []
    for p in spec.parts:
        rx, ry = _rotate(p.center[0], p.center[1], turns)
        centre = (px + rx, py + ry, pz + p.center[2])
        if isinstance(p, Box):
            hx, hy, hz = p.half_extents
            if turns % 2:
                hx, hy = hy, hx
            out.append(Box(centre, (hx, hy, hz), p.rgba))
        elif isinstance(p, Cylinder):
            out.append(Cylinder(centre, p.radius, p.height, p.rgba))
        else:
            out.append(Sphere(centre, p.radius, p.rgba))
    return tuple(out)


def object_extent(category: str, size: str) -> tuple[float, float, float]:
    """Half-extents (x, y, z-top) of the object's bounding box at yaw 0, for placement."""
    spec = build_object(ObjectRecord(category=category, colour="red", size=size, position=(0.0, 0.0, 0.0)))
    hx = hy = top = 0.0
    for p in spec.parts:
        if isinstance(p, Box):
            ex, ey, ez = p.half_extents
        elif isinstance(p, Cylinder):
            ex = ey = p.radius
            ez = p.height / 2
        else:
            ex = ey = ez = p.radius
        hx = max(hx, abs(p.center[0]) + ex)
        hy = max(hy, abs(p.center[1]) + ey)
        top = max(top, p.center[2] + ez)
    return hx, hy, top
