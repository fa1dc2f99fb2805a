"""The privileged expert: a collision-free reference route and per-step commands.

Plan: A* over the 2.5-D height map (cells of `data_cfg.expert_grid_m`, obstacles grown by the
drone radius plus a safety margin) at the start altitude, so low buildings are flown over and
tall ones, poles and trees are flown around; line-of-sight shortcutting; then a closed-loop
tracker that emits commands already snapped to the policy's bin grid, descending towards the
landing altitude as soon as the height map allows, and a final LAND. The snapped commands are
re-simulated with the env's kinematics and the swept path is verified with the conservative
checker of `occupancy.py`, also against the episode's objects; the env's events (away, stuck,
step limit) are checked too, so replaying the commands in the env reaches the target.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from recoverfly.config.sim import ActionRanges, EventsConfig, SimConfig
from recoverfly.sim.occupancy import Geometry, HeightMap, height_map
from recoverfly.sim.bins import command_grids
from recoverfly.sim.kinematics import DronePose, kinematic_step, wrap_angle
from recoverfly.sim.objects import world_parts
from recoverfly.sim.scene_spec import ObjectSpec, SceneSpec

Vec3 = tuple[float, float, float]
Action = tuple[float, float, float, int]
LAND: Action = (0.0, 0.0, 0.0, 1)
_SQRT2 = math.sqrt(2.0)


@dataclass(frozen=True)
class ExpertPlan:
    actions: tuple[Action, ...]  # (dx, dz, dpsi, land), the last one is LAND
    path: tuple[Vec3, ...]  # achieved positions, start included (LAND adds none)
    length: float


def simulate(start: Sequence[float], actions: Sequence[Action]) -> list[tuple[float, float, float, float]]:
    """The poses (x, y, z, yaw) the env's kinematics reach after every non-LAND action, the
    start pose first."""
    pose = DronePose(*(float(v) for v in start))
    out = [(pose.x, pose.y, pose.z, pose.yaw)]
    for dx, dz, dpsi, land in actions:
        if land:
            break
        pose = kinematic_step(pose, dx, dz, dpsi)
        out.append((pose.x, pose.y, pose.z, pose.yaw))
    return out


class Expert:
    """Plans episodes in one scene; builds the scene's geometry and height map once."""

    def __init__(self, scene: SceneSpec, sim: SimConfig, events: EventsConfig, grid_m: float,
                 margin: float = 1.5, verify_margin: float = 0.2):
        self.scene = scene
        self.sim = sim
        self.events = events
        self.margin = margin
        self.verify_margin = verify_margin
        self.geometry = Geometry.from_scene(scene)
        self.inflate = sim.drone_radius + margin
        self.hmap: HeightMap = height_map(self.geometry, scene.bounds, grid_m, self.inflate)
        edge = int(math.ceil(self.inflate / grid_m))  # the map bounds are walls to the env
        top = self.hmap.top
        top[:edge, :] = top[-edge:, :] = top[:, :edge] = top[:, -edge:] = math.inf
        acts: ActionRanges = sim.actions
        self.fwd, self.vert, self.yaw = command_grids(acts)
        self.max_dx = self.fwd.value(self.fwd.nearest(min(acts.forward[1], 5.0)))
        self.max_dz = min(abs(acts.vertical[0]), acts.vertical[1])
        nx, ny = self.hmap.top.shape
        self._nx, self._ny = nx, ny
        # Flat-index neighbours on a grid padded by one blocked cell on every side.
        w = ny + 2
        # (offset, cost, the two orthogonal cells a diagonal move squeezes between)
        self._nbrs = [(di * w + dj, _SQRT2 if di and dj else 1.0, di * w, dj)
                      for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]

    # -- public --------------------------------------------------------------------------
    def free_at(self, x: float, y: float, z: float) -> bool:
        """Whether the grown obstacles leave (x, y) free at altitude z."""
        i, j = self.hmap.index(x, y)
        return bool(self.hmap.top[i, j] <= z)

    def plan(self, start: Sequence[float], goal: Vec3, target: Vec3,
             objects: Sequence[ObjectSpec] = ()) -> ExpertPlan | None:
        """Commands from `start` (x, y, z, yaw) to hover at `goal`, then LAND; None if no safe route.

        The route is flown at the start altitude and descends to goal's altitude on the way.
        """
        x0, y0, z0, _ = (float(v) for v in start)
        route = self._route((x0, y0), (goal[0], goal[1]), z0)
        if route is None:
            return None
        actions = self._track(start, route, goal[2], target)
        if actions is None:
            return None
        poses = simulate(start, actions)
        pts = np.asarray([p[:3] for p in poses])
        if not self._verify(pts, actions, target, objects):
            return None
        length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
        return ExpertPlan(tuple(actions), tuple((float(a), float(b), float(c)) for a, b, c in pts), length)

    # -- planning --------------------------------------------------------------------
    def _route(self, a: tuple[float, float], b: tuple[float, float], z: float) -> np.ndarray | None:
        free = self.hmap.top <= z
        sa, sb = self.hmap.index(*a), self.hmap.index(*b)
        if not free[sa] or not free[sb]:
            return None
        cells = self._astar(free, sa, sb)
        if cells is None:
            return None
        pts = [a] + [self.hmap.centre(i, j) for i, j in cells[1:-1]] + [b]
        return self._shortcut(np.asarray(pts), free)

    def _astar(self, free: np.ndarray, s: tuple[int, int], g: tuple[int, int]) -> list[tuple[int, int]] | None:
        w = self._ny + 2
        padded = np.zeros((self._nx + 2, w), dtype=bool)
        padded[1:-1, 1:-1] = free
        ok = padded.ravel().tolist()
        start = (s[0] + 1) * w + s[1] + 1
        goal = (g[0] + 1) * w + g[1] + 1
        gi, gj = divmod(goal, w)
        best = {start: 0.0}
        parent = {start: -1}
        heap = [(0.0, 0.0, start)]
        closed = set()
        nbrs = self._nbrs
        while heap:
            _, cost, u = heapq.heappop(heap)
            if u == goal:
                break
            if u in closed:
                continue
            closed.add(u)
            for off, step, o1, o2 in nbrs:
                v = u + off
                if not ok[v] or v in closed:
                    continue
                if step > 1.0 and not (ok[u + o1] and ok[u + o2]):
                    continue  # no corner cutting between two blocked cells
                nc = cost + step
                if nc < best.get(v, math.inf):
                    best[v] = nc
                    parent[v] = u
                    vi, vj = divmod(v, w)
                    di, dj = abs(vi - gi), abs(vj - gj)
                    h = (di + dj) + (_SQRT2 - 2.0) * min(di, dj)
                    heapq.heappush(heap, (nc + h, nc, v))
        if goal not in parent:
            return None
        out = []
        u = goal
        while u != -1:
            i, j = divmod(u, w)
            out.append((i - 1, j - 1))
            u = parent[u]
        return out[::-1]

    def _visible(self, p: np.ndarray, q: np.ndarray, free: np.ndarray) -> bool:
        n = max(int(np.linalg.norm(q - p) / (0.25 * self.hmap.cell)) + 2, 2)
        t = np.linspace(0.0, 1.0, n)[:, None]
        xy = p + t * (q - p)
        i = np.clip(np.floor((xy[:, 0] - self.hmap.x0) / self.hmap.cell).astype(int), 0, self._nx - 1)
        j = np.clip(np.floor((xy[:, 1] - self.hmap.y0) / self.hmap.cell).astype(int), 0, self._ny - 1)
        return bool(free[i, j].all())

    def _shortcut(self, pts: np.ndarray, free: np.ndarray) -> np.ndarray:
        """Greedy line-of-sight smoothing: from each anchor jump to the furthest visible point."""
        out = [pts[0]]
        i = 0
        n = len(pts)
        while i < n - 1:
            if self._visible(pts[i], pts[n - 1], free):
                k = n - 1
            else:
                k = i + 1
                while k + 1 < n and self._visible(pts[i], pts[k + 1], free):
                    k += 1
            out.append(pts[k])
            i = k
        return np.asarray(out)

    # -- tracking --------------------------------------------------------------------
    def _track(self, start: Sequence[float], route: np.ndarray, z_land: float,
               target: Vec3 | None = None) -> list[Action] | None:
        x, y, z, yaw = (float(v) for v in start)
        seg = np.diff(route, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg_len)])
        req_s, req_z = self._descent_profile(route, cum, z_land)
        actions: list[Action] = []
        k = 0  # index of the vertex we fly towards
        limit = self.events.max_steps - 1
        while len(actions) < limit:
            while k < len(route) - 1 and math.hypot(route[k][0] - x, route[k][1] - y) < 0.3:
                k += 1
            tx, ty = route[k]
            dist = math.hypot(tx - x, ty - y)
            s_here = cum[k] - dist if k > 0 else 0.0
            z_goal = min(z, max(z_land, float(np.interp(max(s_here - 2.0, 0.0), req_s, req_z))))
            if k == len(route) - 1 and dist < 0.3:
                break
            if dist > self.max_dx:  # carrot one full step ahead along the current segment
                ux, uy = (tx - x) / dist, (ty - y) / dist
                cx, cy = x + ux * self.max_dx, y + uy * self.max_dx
            else:
                cx, cy = tx, ty
            want_yaw = math.atan2(cy - y, cx - x)
            want_dx = math.hypot(cx - x, cy - y)
            best = None
            here = DronePose(x, y, z, yaw)
            for bi in self.yaw.around(wrap_angle(want_yaw - yaw)):
                dpsi = self.yaw.value(bi)
                for fi in self.fwd.around(want_dx):
                    dx = self.fwd.value(fi)
                    there = kinematic_step(here, dx, 0.0, dpsi)
                    err = math.hypot(there.x - cx, there.y - cy)
                    if best is None or err < best[0]:
                        best = (err, dx, dpsi)
            _, dx, dpsi = best
            dz = self.vert.value(self.vert.nearest(max(z_goal - z, -self.max_dz)))
            if z + dz < z_goal - 1e-9 and dz < 0:  # never dip below the allowed altitude
                dz = self.vert.value(self.vert.nearest(max(z_goal - z, -self.max_dz)) + 1)
            actions.append((dx, dz, dpsi, 0))
            there = kinematic_step(DronePose(x, y, z, yaw), dx, dz, dpsi)
            x, y, z, yaw = there.x, there.y, there.z, there.yaw
            if dx == 0.0 and dist >= 0.3:
                return None  # cannot progress on the bin grid
        else:
            return None
        # Face the target before landing: the final steps then read "straight ahead", so the
        # off-axis direction phrases keep meaning "turn and go", never "stop here".
        if target is not None:
            bi = self.yaw.nearest(wrap_angle(math.atan2(target[1] - y, target[0] - x) - yaw))
            dpsi = self.yaw.value(bi)
            if abs(dpsi) > 1e-9:
                actions.append((0.0, 0.0, dpsi, 0))
                yaw = wrap_angle(yaw + dpsi)
        # Vertical descent in place to the landing altitude, then LAND.
        while z - z_land > self.vert.step / 2 and len(actions) < limit:
            b = self.vert.nearest(max(z_land - z, -self.max_dz))
            dz = self.vert.value(b)
            if z + dz < z_land - self.vert.step:
                dz = self.vert.value(b + 1)
            actions.append((0.0, dz, 0.0, 0))
            z += dz
        if z - z_land > self.vert.step:
            return None
        actions.append(LAND)
        return actions

    def _descent_profile(self, route: np.ndarray, cum: np.ndarray, z_land: float) -> tuple[np.ndarray, np.ndarray]:
        """Arc length -> lowest altitude clear of everything still ahead (monotone descent)."""
        total = float(cum[-1])
        s = np.linspace(0.0, total, max(int(total) + 2, 2))
        xy = np.stack([np.interp(s, cum, route[:, 0]), np.interp(s, cum, route[:, 1])], axis=1)
        tops = self.hmap.top_near(xy)
        req = np.maximum.accumulate(tops[::-1])[::-1]
        return s, np.maximum(req, z_land)

    # -- verification ----------------------------------------------------------------
    def _verify(self, pts: np.ndarray, actions: Sequence[Action], target: Vec3,
                objects: Sequence[ObjectSpec]) -> bool:
        sim, ev = self.sim, self.events
        if len(actions) > ev.max_steps:
            return False
        if pts[:, 2].min() < sim.min_altitude + sim.drone_radius + 0.5:
            return False
        if pts[:, 2].max() > sim.max_altitude - sim.drone_radius - 0.5:
            return False
        xmin, ymin, xmax, ymax = self.scene.bounds
        pad = sim.drone_radius + 0.5
        if (pts[:, 0].min() < xmin + pad or pts[:, 0].max() > xmax - pad
                or pts[:, 1].min() < ymin + pad or pts[:, 1].max() > ymax - pad):
            return False
        geom = self.geometry
        if objects:
            geom = geom.merged(Geometry.from_primitives([p for o in objects for p in world_parts(o)]))
        r = sim.drone_radius + self.verify_margin
        if geom.first_hit(pts, r) >= 0:
            return False
        # The column below the landing point (the env may descend on LAND).
        end = pts[-1]
        if geom.segment_hits(end, (end[0], end[1], sim.min_altitude), r):
            return False
        d = np.linalg.norm(pts - np.asarray(target), axis=1)
        if d[-1] > ev.success_radius - 2.0:
            return False
        if _longest_run(np.diff(d) > 0) >= ev.away_steps - 1:
            return False
        moves = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        if _longest_run(moves < ev.near_zero_move) >= ev.still_steps - 1:
            return False
        return True


def _longest_run(flags: np.ndarray) -> int:
    best = run = 0
    for f in flags.tolist():
        run = run + 1 if f else 0
        best = max(best, run)
    return best
