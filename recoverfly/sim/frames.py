"""Pictures of an episode: the front camera beside a top-down map of the flight.

One frame is `[front RGB | map]`, both `size` px square. The map shows the buildings and thin
obstacles (darker = taller), the reference path (thin blue), the flown path so far (orange, with
the drone and its heading), the target (red ring of the success radius) and the distractors
(purple), and the step number. It is used by `render_mode="rgb_array"` and by `evaluate --record`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from recoverfly.sim.scene_spec import Box, Cylinder, SceneSpec

Point = Sequence[float]
BACKGROUND = (236, 236, 228)
REFERENCE = (60, 110, 220)
FLOWN = (245, 130, 20)
TARGET = (210, 30, 30)
DISTRACTOR = (140, 60, 170)
MARGIN_M = 25.0


def _view(points: list[Point], scene: SceneSpec) -> tuple[float, float, float]:
    """(x0, y0, metres per map side): a square around the points, inside the scene where it can be."""
    xs, ys = [p[0] for p in points], [p[1] for p in points]
    side = max(max(xs) - min(xs), max(ys) - min(ys)) + 2 * MARGIN_M
    cx, cy = (max(xs) + min(xs)) / 2, (max(ys) + min(ys)) / 2
    return cx - side / 2, cy - side / 2, side


def top_down_map(scene: SceneSpec, flown: Sequence[Point], target: Point, distractors: Sequence[Point] = (),
                 reference: Sequence[Point] = (), yaw: float | None = None, success_radius: float = 20.0,
                 size: int = 256) -> np.ndarray:
    """uint8[size, size, 3]: the map around the flight (north = +y up)."""
    from PIL import Image, ImageDraw

    points = [*flown, *reference, target, *distractors]
    x0, y0, side = _view(points, scene)
    scale = size / side

    def px(p: Point) -> tuple[float, float]:
        return (p[0] - x0) * scale, size - (p[1] - y0) * scale

    img = Image.new("RGB", (size, size), BACKGROUND)
    draw = ImageDraw.Draw(img)
    top = max(scene.ceiling, 1.0)
    for shape in (*scene.buildings, *scene.obstacles):
        if isinstance(shape, Box):
            (cx, cy, cz), (hx, hy, hz) = shape.center, shape.half_extents
            shade = int(200 - 150 * min(1.0, (cz + hz) / top))
            a, b = px((cx - hx, cy + hy)), px((cx + hx, cy - hy))
            draw.rectangle([a, b], fill=(shade, shade, shade))
        elif isinstance(shape, Cylinder):
            (cx, cy, _), r = shape.center, max(shape.radius * scale, 1.0)
            x, y = px((cx, cy))
            draw.ellipse([x - r, y - r, x + r, y + r], fill=(90, 130, 90))
    if len(reference) > 1:
        draw.line([px(p) for p in reference], fill=REFERENCE, width=1)
    r = success_radius * scale
    tx, ty = px(target)
    draw.ellipse([tx - r, ty - r, tx + r, ty + r], outline=TARGET, width=1)
    draw.ellipse([tx - 3, ty - 3, tx + 3, ty + 3], fill=TARGET)
    for d in distractors:
        x, y = px(d)
        draw.ellipse([x - 3, y - 3, x + 3, y + 3], fill=DISTRACTOR)
    if flown:
        if len(flown) > 1:
            draw.line([px(p) for p in flown], fill=FLOWN, width=2)
        x, y = px(flown[-1])
        draw.ellipse([x - 3, y - 3, x + 3, y + 3], fill=FLOWN)
        if yaw is not None:
            draw.line([(x, y), (x + 9 * math.cos(yaw), y - 9 * math.sin(yaw))], fill=(0, 0, 0), width=2)
        draw.text((4, 4), f"step {len(flown) - 1}", fill=(0, 0, 0))  # also keeps a blocked step's frame distinct
    return np.asarray(img, dtype=np.uint8)


def episode_frame(front_rgb: np.ndarray, scene: SceneSpec, flown: Sequence[Point], target: Point,
                  distractors: Sequence[Point] = (), reference: Sequence[Point] = (), yaw: float | None = None,
                  success_radius: float = 20.0, size: int = 256) -> np.ndarray:
    """uint8[size, 2 * size, 3]: the front camera (scaled up, nearest) beside the map."""
    from PIL import Image

    front = np.asarray(Image.fromarray(np.asarray(front_rgb, dtype=np.uint8)).resize((size, size), Image.NEAREST))
    world = top_down_map(scene, flown, target, distractors, reference, yaw, success_radius, size)
    return np.concatenate([front, world], axis=1)
