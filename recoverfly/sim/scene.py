"""Procedurally generated, seeded city scenes and the scene catalogue.

A city is a grid of blocks separated by streets on a square of `data_cfg.city_size_m`,
centred on the origin. Blocks hold axis-aligned box buildings (a mix of low ones that can be
flown over and tall ones above the default 60 m ceiling) or parks with trees; streets carry
poles and trees as thin obstacles. Styles differ in block size, street width, height mix,
palette and the amount of greenery. The unseen-map scenes use styles of their own (harbour,
campus) that no training scene has, as TravelUAV's unseen maps are new environments.
Everything follows from (style, seed, city size), so the same config gives the same scene in
every process.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal

import numpy as np

from recoverfly.config.data import DataConfig
from recoverfly.config.sim import SimConfig
from recoverfly.sim.scene_spec import RGBA, Box, Cylinder, Primitive, SceneSpec, Sphere

MAX_BUILDINGS = 150
MAX_THIN = 100  # primitives (a tree is two: trunk and crown)
# Nominal ceiling stored in SceneSpec; the env uses cfg.sim.max_altitude. Tall buildings exceed it.
NOMINAL_CEILING = float(SimConfig.model_fields["max_altitude"].default)


@dataclass(frozen=True)
class Style:
    block: tuple[float, float]  # block side range, m
    street: tuple[float, float]  # street width range, m
    heights: tuple[float, float, float]  # probability of low / mid / tall buildings
    park: float  # probability that a block is a park
    poles: float  # poles per 100 m of street side
    street_trees: float  # trees per 100 m of street side
    palette: tuple[RGBA, ...]
    ground: RGBA


STYLES: dict[str, Style] = {
    "downtown": Style((50, 65), (18, 24), (0.30, 0.25, 0.45), 0.06, 1.2, 0.3,
                      ((0.55, 0.6, 0.68, 1), (0.35, 0.4, 0.5, 1), (0.7, 0.72, 0.75, 1), (0.25, 0.3, 0.38, 1)),
                      (0.32, 0.32, 0.34, 1)),
    "suburb": Style((45, 60), (14, 18), (0.75, 0.13, 0.12), 0.22, 0.6, 1.0,
                    ((0.85, 0.75, 0.6, 1), (0.8, 0.55, 0.45, 1), (0.9, 0.88, 0.8, 1), (0.6, 0.5, 0.4, 1)),
                    (0.36, 0.48, 0.3, 1)),
    "industrial": Style((70, 90), (20, 26), (0.55, 0.25, 0.20), 0.05, 0.8, 0.2,
                        ((0.55, 0.5, 0.45, 1), (0.45, 0.45, 0.42, 1), (0.65, 0.6, 0.5, 1), (0.5, 0.35, 0.3, 1)),
                        (0.42, 0.4, 0.36, 1)),
    "oldtown": Style((38, 50), (12, 16), (0.50, 0.30, 0.20), 0.10, 0.7, 0.6,
                     ((0.8, 0.6, 0.4, 1), (0.75, 0.45, 0.3, 1), (0.85, 0.8, 0.65, 1), (0.65, 0.55, 0.5, 1)),
                     (0.45, 0.42, 0.38, 1)),
    "parkland": Style((55, 75), (16, 22), (0.45, 0.25, 0.30), 0.35, 0.5, 0.8,
                      ((0.7, 0.75, 0.8, 1), (0.6, 0.65, 0.6, 1), (0.8, 0.8, 0.85, 1), (0.5, 0.55, 0.6, 1)),
                      (0.3, 0.5, 0.28, 1)),
    # Styles only the unseen-map scenes use: other palettes, ground, block and height mixes.
    "harbour": Style((60, 80), (20, 28), (0.55, 0.30, 0.15), 0.04, 1.0, 0.2,
                     ((0.85, 0.86, 0.9, 1), (0.3, 0.45, 0.62, 1), (0.62, 0.32, 0.26, 1), (0.72, 0.68, 0.35, 1)),
                     (0.36, 0.4, 0.46, 1)),
    "campus": Style((42, 58), (14, 20), (0.60, 0.30, 0.10), 0.28, 0.9, 1.2,
                    ((0.62, 0.3, 0.25, 1), (0.9, 0.86, 0.72, 1), (0.5, 0.7, 0.76, 1), (0.55, 0.55, 0.56, 1)),
                    (0.42, 0.46, 0.34, 1)),
}
STYLE_ORDER: tuple[str, ...] = ("downtown", "suburb", "industrial", "oldtown", "parkland")
UNSEEN_STYLE_ORDER: tuple[str, ...] = ("harbour", "campus")
_HEIGHTS = ((6.0, 30.0), (30.0, 50.0), (70.0, 140.0))  # low, mid, tall ranges (m)
_TRUNK: RGBA = (0.4, 0.28, 0.15, 1.0)
_CROWN: RGBA = (0.15, 0.45, 0.15, 1.0)
_POLE: RGBA = (0.25, 0.25, 0.27, 1.0)

Role = Literal["train", "unseen-map"]


@dataclass(frozen=True)
class SceneInfo:
    scene_id: str
    style: str
    seed: int
    role: Role


def scene_catalogue(data_cfg: DataConfig) -> list[SceneInfo]:
    """Training scenes in long-tail order (common, then rare), then the unseen-map scenes."""
    n_train = len(data_cfg.common_counts) + len(data_cfg.rare_counts)
    out: list[SceneInfo] = []
    for i in range(n_train):
        out.append(SceneInfo(f"city-{i:02d}", STYLE_ORDER[i % len(STYLE_ORDER)], _seed(data_cfg.seed, 0, i), "train"))
    for j in range(data_cfg.unseen_map_scenes):
        style = UNSEEN_STYLE_ORDER[j % len(UNSEEN_STYLE_ORDER)]
        out.append(SceneInfo(f"unseen-{j:02d}", style, _seed(data_cfg.seed, 1, j), "unseen-map"))
    return out


def _seed(base: int, role: int, index: int) -> int:
    return int(np.random.SeedSequence([base, role, index]).generate_state(1)[0])


def get_scene(scene_id: str, data_cfg: DataConfig) -> SceneSpec:
    """The scene with this id (cached: built once per process and config)."""
    for info in scene_catalogue(data_cfg):
        if info.scene_id == scene_id:
            return _build(info.scene_id, info.style, info.seed, float(data_cfg.city_size_m))
    known = ", ".join(s.scene_id for s in scene_catalogue(data_cfg))
    raise KeyError(f"unknown scene {scene_id!r}; scenes: {known}")


@functools.lru_cache(maxsize=64)
def _build(scene_id: str, style_name: str, seed: int, size: float) -> SceneSpec:
    style = STYLES[style_name]
    rng = np.random.default_rng(seed)
    block = float(rng.uniform(*style.block))
    street = float(rng.uniform(*style.street))
    pitch = block + street
    n = max(1, int((size - street) // pitch))
    origin = -(n * pitch - street) / 2  # first block's lower edge; streets also ring the blocks
    half = size / 2
    parks = rng.random((n, n)) < style.park
    n_built = max(1, int((~parks).sum()))
    max_lots = max(1, MAX_BUILDINGS // n_built)

    buildings: list[Box] = []
    park_cells: list[tuple[float, float]] = []
    for bi in range(n):
        for bj in range(n):
            x0 = origin + bi * pitch
            y0 = origin + bj * pitch
            if parks[bi, bj]:
                park_cells.append((x0, y0))
                continue
            buildings.extend(_block_buildings(rng, style, x0, y0, block, max_lots))
    buildings = buildings[:MAX_BUILDINGS]

    thin: list[Primitive] = []
    # Park trees first (a few per park), then poles and trees along the street sides.
    for x0, y0 in park_cells:
        for _ in range(int(rng.integers(2, 5))):
            if len(thin) + 2 > MAX_THIN:
                break
            x = x0 + float(rng.uniform(4, block - 4))
            y = y0 + float(rng.uniform(4, block - 4))
            thin.extend(_tree(rng, x, y))
    side_len = 4 * n * block  # street-side length next to blocks, m
    n_poles = int(rng.poisson(style.poles * side_len / 100))
    n_trees = int(rng.poisson(style.street_trees * side_len / 100))
    kinds = ["pole"] * n_poles + ["tree"] * n_trees
    rng.shuffle(kinds)
    for kind in kinds:
        need = 1 if kind == "pole" else 2
        if len(thin) + need > MAX_THIN:
            break
        x, y = _sidewalk_point(rng, origin, pitch, block, n)
        if kind == "pole":
            h = float(rng.uniform(6, 11))
            thin.append(Cylinder((x, y, h / 2), float(rng.uniform(0.15, 0.3)), h, _POLE))
        else:
            thin.extend(_tree(rng, x, y))
    return SceneSpec(
        scene_id=scene_id,
        style=style_name,
        seed=seed,
        bounds=(-half, -half, half, half),
        ceiling=NOMINAL_CEILING,
        ground_rgba=style.ground,
        buildings=tuple(buildings),
        obstacles=tuple(thin),
    )


def _block_buildings(rng: np.random.Generator, style: Style, x0: float, y0: float, block: float,
                     max_lots: int) -> list[Box]:
    """One block split into 1, 2 or 4 lots, each a box with a setback and a sampled height."""
    options = [k for k in (1, 2, 4) if k <= max_lots]
    k = int(rng.choice(options))
    nx, ny = {1: (1, 1), 2: (2, 1) if rng.random() < 0.5 else (1, 2), 4: (2, 2)}[k]
    gap = 3.0
    lw = (block - gap * (nx - 1)) / nx
    lh = (block - gap * (ny - 1)) / ny
    out: list[Box] = []
    for i in range(nx):
        for j in range(ny):
            sx = lw * float(rng.uniform(0.7, 1.0))
            sy = lh * float(rng.uniform(0.7, 1.0))
            cx = x0 + i * (lw + gap) + lw / 2 + float(rng.uniform(-1, 1)) * (lw - sx) / 2
            cy = y0 + j * (lh + gap) + lh / 2 + float(rng.uniform(-1, 1)) * (lh - sy) / 2
            band = int(rng.choice(3, p=np.asarray(style.heights) / sum(style.heights)))
            h = float(rng.uniform(*_HEIGHTS[band]))
            base = style.palette[int(rng.integers(len(style.palette)))]
            shade = float(rng.uniform(0.85, 1.1))
            rgba = (min(base[0] * shade, 1.0), min(base[1] * shade, 1.0), min(base[2] * shade, 1.0), 1.0)
            out.append(Box((cx, cy, h / 2), (sx / 2, sy / 2, h / 2), rgba))
    return out


def _tree(rng: np.random.Generator, x: float, y: float) -> list[Primitive]:
    trunk_h = float(rng.uniform(3, 6))
    crown = float(rng.uniform(1.8, 3.2))
    return [
        Cylinder((x, y, trunk_h / 2), float(rng.uniform(0.2, 0.35)), trunk_h, _TRUNK),
        Sphere((x, y, trunk_h + crown * 0.8), crown, _CROWN),
    ]


def _sidewalk_point(rng: np.random.Generator, origin: float, pitch: float, block: float, n: int) -> tuple[float, float]:
    """A point 1.5 m outside a random side of a random block (on the sidewalk)."""
    bi, bj = int(rng.integers(n)), int(rng.integers(n))
    x0 = origin + bi * pitch
    y0 = origin + bj * pitch
    t = float(rng.uniform(2, block - 2))
    side = int(rng.integers(4))
    if side == 0:
        return x0 + t, y0 - 1.5
    if side == 1:
        return x0 + t, y0 + block + 1.5
    if side == 2:
        return x0 - 1.5, y0 + t
    return x0 + block + 1.5, y0 + t
