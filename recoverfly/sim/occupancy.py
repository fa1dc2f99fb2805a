"""Numpy geometry of a scene: conservative swept-sphere tests and a height map (for the expert's
planner in `data/expert.py`, and the analytic backend of `sim/testing.py`).

The drone is a sphere of radius r swept along straight segments. Every test here is
conservative (it may report a hit that PyBullet's exact capsule query would not, never the
reverse): a box grown by r is replaced by the box inflated by r on every side, a cylinder or a
sphere grown by r by the capsule around its axis. So a path this module calls clear is clear
in the world too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from recoverfly.sim.scene_spec import Box, Cylinder, Primitive, SceneSpec, Sphere


@dataclass(frozen=True)
class Geometry:
    """Obstacles as arrays: boxes (lo, hi), vertical cylinders (axis ends, radius), spheres."""

    box_lo: np.ndarray  # (B, 3)
    box_hi: np.ndarray  # (B, 3)
    cyl_a: np.ndarray  # (C, 3) bottom centre
    cyl_b: np.ndarray  # (C, 3) top centre
    cyl_r: np.ndarray  # (C,)
    sph_c: np.ndarray  # (S, 3)
    sph_r: np.ndarray  # (S,)

    @staticmethod
    def from_primitives(prims: Iterable[Primitive]) -> "Geometry":
        lo, hi, ca, cb, cr, sc, sr = [], [], [], [], [], [], []
        for p in prims:
            if isinstance(p, Box):
                c, h = np.asarray(p.center), np.asarray(p.half_extents)
                lo.append(c - h)
                hi.append(c + h)
            elif isinstance(p, Cylinder):
                x, y, z = p.center
                ca.append((x, y, z - p.height / 2))
                cb.append((x, y, z + p.height / 2))
                cr.append(p.radius)
            elif isinstance(p, Sphere):
                sc.append(p.center)
                sr.append(p.radius)
            else:  # pragma: no cover - the Primitive union is closed
                raise TypeError(f"unknown primitive {p!r}")
        a3 = lambda v: np.asarray(v, dtype=np.float64).reshape(-1, 3)  # noqa: E731
        a1 = lambda v: np.asarray(v, dtype=np.float64).reshape(-1)  # noqa: E731
        return Geometry(a3(lo), a3(hi), a3(ca), a3(cb), a1(cr), a3(sc), a1(sr))

    @staticmethod
    def from_scene(scene: SceneSpec, extra: Sequence[Primitive] = ()) -> "Geometry":
        return Geometry.from_primitives([*scene.buildings, *scene.obstacles, *extra])

    def merged(self, other: "Geometry") -> "Geometry":
        return Geometry(*(np.concatenate([a, b]) for a, b in zip(self._arrays(), other._arrays())))

    def _arrays(self) -> tuple[np.ndarray, ...]:
        return (self.box_lo, self.box_hi, self.cyl_a, self.cyl_b, self.cyl_r, self.sph_c, self.sph_r)

    # -- queries ----------------------------------------------------------------------
    def segment_hits(self, p0: Sequence[float], p1: Sequence[float], inflate: float) -> bool:
        """Whether a sphere of radius `inflate` swept from p0 to p1 may touch an obstacle."""
        p0 = np.asarray(p0, dtype=np.float64)
        p1 = np.asarray(p1, dtype=np.float64)
        if len(self.box_lo) and _segment_boxes(p0, p1, self.box_lo - inflate, self.box_hi + inflate).any():
            return True
        if len(self.cyl_r) and (_segment_segments(p0, p1, self.cyl_a, self.cyl_b) <= self.cyl_r + inflate).any():
            return True
        if len(self.sph_r) and (_point_segment(self.sph_c, p0, p1) <= self.sph_r + inflate).any():
            return True
        return False

    def first_hit(self, points: np.ndarray, inflate: float) -> int:
        """Index of the first segment points[i] -> points[i+1] that may collide, or -1."""
        for i in range(len(points) - 1):
            if self.segment_hits(points[i], points[i + 1], inflate):
                return i
        return -1

    def box_overlaps(self, lo: Sequence[float], hi: Sequence[float], clearance: float) -> bool:
        """Whether the AABB [lo, hi] grown by `clearance` overlaps an obstacle's bounding box."""
        lo = np.asarray(lo, dtype=np.float64) - clearance
        hi = np.asarray(hi, dtype=np.float64) + clearance
        olo = [self.box_lo, _cyl_lo(self.cyl_a, self.cyl_r), self.sph_c - self.sph_r[:, None]]
        ohi = [self.box_hi, _cyl_hi(self.cyl_b, self.cyl_r), self.sph_c + self.sph_r[:, None]]
        for a, b in zip(olo, ohi):
            if len(a) and ((a <= hi) & (b >= lo)).all(axis=1).any():
                return True
        return False


def _cyl_lo(a: np.ndarray, r: np.ndarray) -> np.ndarray:
    return a - np.stack([r, r, np.zeros_like(r)], axis=1)


def _cyl_hi(b: np.ndarray, r: np.ndarray) -> np.ndarray:
    return b + np.stack([r, r, np.zeros_like(r)], axis=1)


def _segment_boxes(p0: np.ndarray, p1: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Slab test: does the segment p0->p1 intersect each box [lo, hi]? (N,) bool."""
    d = p1 - p0
    tmin = np.zeros(len(lo))
    tmax = np.ones(len(lo))
    for k in range(3):
        if abs(d[k]) < 1e-12:
            inside = (p0[k] >= lo[:, k]) & (p0[k] <= hi[:, k])
            tmax = np.where(inside, tmax, -1.0)
            continue
        t1 = (lo[:, k] - p0[k]) / d[k]
        t2 = (hi[:, k] - p0[k]) / d[k]
        tmin = np.maximum(tmin, np.minimum(t1, t2))
        tmax = np.minimum(tmax, np.maximum(t1, t2))
    return tmin <= tmax


def _point_segment(c: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Distance from each point c[i] to the segment p0->p1."""
    d = p1 - p0
    dd = float(d @ d)
    t = np.zeros(len(c)) if dd < 1e-12 else np.clip((c - p0) @ d / dd, 0.0, 1.0)
    return np.linalg.norm(p0 + t[:, None] * d - c, axis=1)


def _segment_segments(p0: np.ndarray, p1: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance between the segment p0->p1 and each segment a[i]->b[i] (Ericson, 5.1.9)."""
    d1 = p1 - p0
    d2 = b - a
    r = p0 - a
    aa = float(d1 @ d1)
    e = np.einsum("ij,ij->i", d2, d2)
    f = np.einsum("ij,ij->i", d2, r)
    if aa < 1e-12:
        t = np.where(e > 1e-12, np.clip(f / np.maximum(e, 1e-12), 0, 1), 0.0)
        return np.linalg.norm(a + t[:, None] * d2 - p0, axis=1)
    c = r @ d1
    bb = d2 @ d1
    denom = aa * e - bb * bb
    s = np.where(denom > 1e-12, np.clip((bb * f - c * e) / np.where(denom > 1e-12, denom, 1.0), 0, 1), 0.0)
    t = np.where(e > 1e-12, (bb * s + f) / np.maximum(e, 1e-12), 0.0)
    s = np.where(e > 1e-12, s, np.clip(-c / aa, 0, 1))
    # Clamp t to [0, 1] and recompute s for the clamped t.
    s = np.where(t < 0, np.clip(-c / aa, 0, 1), np.where(t > 1, np.clip((bb - c) / aa, 0, 1), s))
    t = np.clip(t, 0, 1)
    q1 = p0 + s[:, None] * d1
    q2 = a + t[:, None] * d2
    return np.linalg.norm(q1 - q2, axis=1)


@dataclass(frozen=True)
class HeightMap:
    """Top height (m) of the obstacles, grown by `inflate`, over each cell of a square grid.

    A cell is marked with an obstacle's top when ANY point of the cell lies within `inflate` of
    the obstacle's footprint, so flying above `top` anywhere in the cell is clear of it.
    """

    x0: float
    y0: float
    cell: float
    top: np.ndarray  # (nx, ny)
    inflate: float

    def index(self, x: float, y: float) -> tuple[int, int]:
        i = int(np.floor((x - self.x0) / self.cell))
        j = int(np.floor((y - self.y0) / self.cell))
        return min(max(i, 0), self.top.shape[0] - 1), min(max(j, 0), self.top.shape[1] - 1)

    def centre(self, i: int, j: int) -> tuple[float, float]:
        return self.x0 + (i + 0.5) * self.cell, self.y0 + (j + 0.5) * self.cell

    def top_near(self, xy: np.ndarray) -> np.ndarray:
        """Max top over the 3x3 cells around each point (N, 2): robust to cell boundaries."""
        nx, ny = self.top.shape
        i = np.clip(np.floor((xy[:, 0] - self.x0) / self.cell).astype(int), 0, nx - 1)
        j = np.clip(np.floor((xy[:, 1] - self.y0) / self.cell).astype(int), 0, ny - 1)
        out = np.zeros(len(xy))
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                out = np.maximum(out, self.top[np.clip(i + di, 0, nx - 1), np.clip(j + dj, 0, ny - 1)])
        return out


def height_map(geom: Geometry, bounds: tuple[float, float, float, float], cell: float, inflate: float) -> HeightMap:
    """Rasterise the obstacles' tops, grown by `inflate`, onto cells of side `cell`."""
    xmin, ymin, xmax, ymax = bounds
    nx = int(np.ceil((xmax - xmin) / cell))
    ny = int(np.ceil((ymax - ymin) / cell))
    top = np.zeros((nx, ny))

    def span(a: float, b: float, origin: float, n: int) -> tuple[int, int]:
        i0 = max(int(np.floor((a - origin) / cell)), 0)
        i1 = min(int(np.ceil((b - origin) / cell)), n)
        return i0, i1

    for lo, hi in zip(geom.box_lo, geom.box_hi):
        i0, i1 = span(lo[0] - inflate, hi[0] + inflate, xmin, nx)
        j0, j1 = span(lo[1] - inflate, hi[1] + inflate, ymin, ny)
        if i0 < i1 and j0 < j1:
            top[i0:i1, j0:j1] = np.maximum(top[i0:i1, j0:j1], hi[2] + inflate)
    discs = [(c[0], c[1], r, c[2]) for c, r in zip(geom.cyl_b, geom.cyl_r)]
    discs += [(c[0], c[1], r, c[2] + r) for c, r in zip(geom.sph_c, geom.sph_r)]
    for cx, cy, r, ztop in discs:
        rr = r + inflate
        i0, i1 = span(cx - rr, cx + rr, xmin, nx)
        j0, j1 = span(cy - rr, cy + rr, ymin, ny)
        if i0 >= i1 or j0 >= j1:
            continue
        xs0 = xmin + np.arange(i0, i1) * cell
        ys0 = ymin + np.arange(j0, j1) * cell
        # Distance from the centre to the nearest point of each cell rectangle.
        dx = np.maximum(np.maximum(xs0 - cx, cx - (xs0 + cell)), 0.0)
        dy = np.maximum(np.maximum(ys0 - cy, cy - (ys0 + cell)), 0.0)
        near = dx[:, None] ** 2 + dy[None, :] ** 2 <= rr * rr
        block = top[i0:i1, j0:j1]
        top[i0:i1, j0:j1] = np.where(near, np.maximum(block, ztop + inflate), block)
    return HeightMap(xmin, ymin, cell, top, inflate)
