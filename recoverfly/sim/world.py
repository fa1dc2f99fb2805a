"""The PyBullet world of one scene: scene database, renderer and collision-query engine.

The drone is kinematic and has no PyBullet body: `stepSimulation` is never called. Collisions
are swept-sphere queries (a capsule along each motion segment) so no step can
tunnel through a thin wall; ground, ceiling and map bounds are tested analytically. The scene
is built once per `World`; an episode only re-places its target and distractor objects.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p

from recoverfly.config.sim import SimConfig
from recoverfly.sim.backend import outside_limits
from recoverfly.sim.events import depth_too_close
from recoverfly.sim.kinematics import DronePose
from recoverfly.sim.scene_spec import Box, Cylinder, ObjectSpec, Primitive, SceneSpec, Sphere, Vec3

CAPSULE_STEP_M = 0.1  # capsule lengths are quantised up to this, so the cache stays small
PURE_YAW_EPS_M = 1e-6  # a segment shorter than this is checked with a sphere
GROUND_TILE_M = 100.0  # ground is visual-only tiles (TinyRenderer copes badly with huge triangles)


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


def _segment_quat(d: tuple[float, float, float]) -> tuple[float, float, float, float]:
    """Quaternion turning the capsule's local z axis onto unit vector `d` (shortest arc)."""
    dx, dy, dz = d
    # z x d = (-dy, dx, 0); the rotation angle is acos(dz).
    s = math.hypot(dx, dy)
    if s < 1e-9:
        return (0.0, 0.0, 0.0, 1.0) if dz > 0 else (1.0, 0.0, 0.0, 0.0)
    half = math.atan2(s, dz) / 2.0
    k = math.sin(half) / s
    return (-dy * k, dx * k, 0.0, math.cos(half))


class World:
    """One DIRECT PyBullet client holding one scene; cheap to re-use across episodes."""

    def __init__(self, scene: SceneSpec, sim_cfg: SimConfig):
        self.scene = scene
        self.cfg = sim_cfg
        self.client = p.connect(p.DIRECT)
        self._shapes: dict[tuple, tuple[int, int]] = {}
        self._capsules: dict[int, int] = {}
        self._object_bodies: list[int] = []
        self.target_bodies: tuple[int, ...] = ()
        n = sim_cfg.image_size
        self._proj = p.computeProjectionMatrixFOV(sim_cfg.fov_deg, 1.0, sim_cfg.near, sim_cfg.far)
        self._size = n
        self._build_scene()

    # -- building ------------------------------------------------------------------------
    def _shape(self, prim: Primitive, collide: bool = True) -> tuple[int, int]:
        """Collision and visual shape ids for a primitive, cached by geometry and colour."""
        if isinstance(prim, Box):
            key = ("box", tuple(round(h, 4) for h in prim.half_extents), prim.rgba, collide)
            geom = dict(shapeType=p.GEOM_BOX, halfExtents=list(prim.half_extents))
            vis = geom
        elif isinstance(prim, Cylinder):
            key = ("cyl", round(prim.radius, 4), round(prim.height, 4), prim.rgba, collide)
            geom = dict(shapeType=p.GEOM_CYLINDER, radius=prim.radius, height=prim.height)
            vis = dict(shapeType=p.GEOM_CYLINDER, radius=prim.radius, length=prim.height)
        elif isinstance(prim, Sphere):
            key = ("sph", round(prim.radius, 4), prim.rgba, collide)
            geom = dict(shapeType=p.GEOM_SPHERE, radius=prim.radius)
            vis = geom
        else:
            raise TypeError(f"unknown primitive {type(prim).__name__}")
        if key not in self._shapes:
            col = p.createCollisionShape(**geom, physicsClientId=self.client) if collide else -1
            vid = p.createVisualShape(**vis, rgbaColor=list(prim.rgba), physicsClientId=self.client)
            self._shapes[key] = (col, vid)
        return self._shapes[key]

    def _build_scene(self) -> None:
        s = self.scene
        xmin, ymin, xmax, ymax = s.bounds
        # Ground: visual only (the ground test is analytic), tiled, top face at z = 0.
        nx = max(1, math.ceil((xmax - xmin) / GROUND_TILE_M))
        ny = max(1, math.ceil((ymax - ymin) / GROUND_TILE_M))
        tx, ty = (xmax - xmin) / nx, (ymax - ymin) / ny
        tile = Box((0.0, 0.0, 0.0), (tx / 2, ty / 2, 0.05), s.ground_rgba)
        _, gv = self._shape(tile, collide=False)
        pos = [[xmin + (i + 0.5) * tx, ymin + (j + 0.5) * ty, -0.05] for i in range(nx) for j in range(ny)]
        self._create(-1, gv, pos)
        # Buildings and obstacles: one shape pair per distinct geometry+colour, batched.
        groups: dict[tuple[int, int], list[list[float]]] = {}
        for prim in (*s.buildings, *s.obstacles):
            groups.setdefault(self._shape(prim), []).append(list(prim.center))
        for (col, vis), centres in groups.items():
            self._create(col, vis, centres)
        p.performCollisionDetection(physicsClientId=self.client)

    def _create(self, col: int, vis: int, centres: list[list[float]], orn=(0, 0, 0, 1)) -> list[int]:
        if len(centres) == 1:
            return [p.createMultiBody(0, col, vis, basePosition=centres[0], baseOrientation=orn,
                                      physicsClientId=self.client)]
        ids = p.createMultiBody(0, col, vis, batchPositions=centres, physicsClientId=self.client)
        return list(ids)

    def place_objects(self, objects: list[ObjectSpec], target_index: int = 0) -> None:
        """Remove the previous episode's objects and place these; `objects[target_index]` is the target."""
        for b in self._object_bodies:
            p.removeBody(b, physicsClientId=self.client)
        self._object_bodies = []
        targets: list[int] = []
        for k, obj in enumerate(objects):
            c, s_ = math.cos(obj.yaw), math.sin(obj.yaw)
            for part in obj.parts:
                ox, oy, oz = part.center
                centre = [obj.position[0] + c * ox - s_ * oy, obj.position[1] + s_ * ox + c * oy,
                          obj.position[2] + oz]
                col, vis = self._shape(part)
                (bid,) = self._create(col, vis, [centre], orn=_yaw_quat(obj.yaw))
                self._object_bodies.append(bid)
                if k == target_index:
                    targets.append(bid)
        self.target_bodies = tuple(targets)
        p.performCollisionDetection(physicsClientId=self.client)

    # -- collision -----------------------------------------------------------------------
    def _capsule(self, length: float) -> tuple[int, float]:
        k = max(1, math.ceil(length / CAPSULE_STEP_M - 1e-9))
        if k not in self._capsules:
            self._capsules[k] = p.createCollisionShape(
                p.GEOM_CAPSULE, radius=self.cfg.drone_radius, height=k * CAPSULE_STEP_M,
                physicsClientId=self.client)
        return self._capsules[k], k * CAPSULE_STEP_M

    def outside_limits(self, pt: Vec3) -> bool:
        return outside_limits(pt, self.scene, self.cfg)

    def sweep(self, p0: Vec3, p1: Vec3) -> bool:
        """True if the drone's sphere hits anything moving in a straight line from p0 to p1."""
        if self.outside_limits(p0) or self.outside_limits(p1):
            return True
        r = self.cfg.drone_radius
        seg = (p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2])
        length = math.sqrt(seg[0] ** 2 + seg[1] ** 2 + seg[2] ** 2)
        mid = [(p0[i] + p1[i]) / 2.0 for i in range(3)]
        if length < PURE_YAW_EPS_M:
            shape, orn = self._sphere(), (0.0, 0.0, 0.0, 1.0)
            ext = [r, r, r]
        else:
            shape, qlen = self._capsule(length)
            d = (seg[0] / length, seg[1] / length, seg[2] / length)
            orn = _segment_quat(d)
            ext = [abs(d[i]) * qlen / 2.0 + r for i in range(3)]
        lo = [mid[i] - ext[i] for i in range(3)]
        hi = [mid[i] + ext[i] for i in range(3)]
        cands = p.getOverlappingObjects(lo, hi, physicsClientId=self.client) or []
        seen: set[int] = set()
        for body, _link in cands:
            if body in seen:
                continue
            seen.add(body)
            hits = p.getClosestPoints(bodyA=-1, bodyB=body, distance=0.0, collisionShapeA=shape,
                                      collisionShapePositionA=mid,
                                      collisionShapeOrientationA=orn, physicsClientId=self.client)
            if hits:
                return True
        return False

    def _sphere(self) -> int:
        if 0 not in self._capsules:
            self._capsules[0] = p.createCollisionShape(p.GEOM_SPHERE, radius=self.cfg.drone_radius,
                                                       physicsClientId=self.client)
        return self._capsules[0]

    # -- cameras -------------------------------------------------------------------------
    def _views(self, pose: DronePose) -> tuple[list[float], list[float]]:
        eye = [pose.x, pose.y, pose.z]
        pitch = math.radians(self.cfg.front_pitch_deg)
        cy, sy = math.cos(pose.yaw), math.sin(pose.yaw)
        fwd = [cy * math.cos(pitch), sy * math.cos(pitch), -math.sin(pitch)]
        front = p.computeViewMatrix(eye, [eye[i] + fwd[i] for i in range(3)], [0.0, 0.0, 1.0])
        down = p.computeViewMatrix(eye, [eye[0], eye[1], eye[2] - 1.0], [cy, sy, 0.0])
        return front, down

    def _camera(self, view, segmentation: bool):
        flags = 0 if segmentation else p.ER_NO_SEGMENTATION_MASK
        n = self._size
        return p.getCameraImage(n, n, view, self._proj, renderer=p.ER_TINY_RENDERER, shadow=0,
                                flags=flags, physicsClientId=self.client)

    def render(self, pose: DronePose, segmentation: bool = False) -> dict[str, np.ndarray]:
        """front_rgb, down_rgb (uint8 HxWx3) and front_depth (float32 HxW, metres); with
        `segmentation`, also front_seg/down_seg (body id per pixel, -1 for background)."""
        front_view, down_view = self._views(pose)
        _, _, rgb, depth, seg = self._camera(front_view, segmentation)
        near, far = self.cfg.near, self.cfg.far
        d = np.asarray(depth, dtype=np.float32)
        metric = (far * near / (far - (far - near) * d)).astype(np.float32)
        np.clip(metric, near, far, out=metric)
        out = {"front_rgb": np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8)[:, :, :3]),
               "front_depth": metric}
        if segmentation:
            out["front_seg"] = np.asarray(seg, dtype=np.int64)
        if self.cfg.down_camera:
            _, _, drgb, _, dseg = self._camera(down_view, segmentation)
            out["down_rgb"] = np.ascontiguousarray(np.asarray(drgb, dtype=np.uint8)[:, :, :3])
            if segmentation:
                out["down_seg"] = np.asarray(dseg, dtype=np.int64)
        else:
            n = self._size
            out["down_rgb"] = np.zeros((n, n, 3), np.uint8)
            if segmentation:
                out["down_seg"] = np.full((n, n), -1, np.int64)
        return out

    def bare_render(self, pose: DronePose) -> None:
        """Only the getCameraImage calls of `render` (the benchmark's reference cost)."""
        front_view, down_view = self._views(pose)
        self._camera(front_view, False)
        if self.cfg.down_camera:
            self._camera(down_view, False)

    def depth_too_close(self, front_depth: np.ndarray) -> bool:
        return depth_too_close(front_depth, self.cfg)

    def target_pixels(self, pose: DronePose) -> tuple[int, int]:
        """Pixels of the target in the front and down views (segmentation mask)."""
        img = self.render(pose, segmentation=True)
        ids = np.asarray(self.target_bodies)
        f = int(np.isin(img["front_seg"] & 0xFFFFFF, ids).sum()) if ids.size else 0
        d = int(np.isin(img["down_seg"] & 0xFFFFFF, ids).sum()) if ids.size else 0
        return f, d

    def close(self) -> None:
        if self.client is not None and self.client >= 0:
            try:
                p.disconnect(physicsClientId=self.client)
            except p.error:
                pass
            self.client = -1

    def __del__(self):  # best effort: a forgotten World must not leak a client
        try:
            self.close()
        except Exception:
            pass
