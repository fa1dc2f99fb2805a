"""The simulator seam: what `UavVlnEnv` needs of a simulator, so another one can stand in.

A backend holds one scene (`BackendFactory(scene, sim_cfg)` places it) and answers four
questions; the env owns the drone's pose (it is kinematic, `sim/kinematics.py`), the events
and the reward, so a backend only places, sweeps and renders:

- `place_objects(objects, target_index)`: replace the episode's target and distractors;
- `sweep(p0, p1) -> bool`: whether the drone's sphere hits anything moving from p0 to p1
  (ground clearance, ceiling and map bounds included: `outside_limits`);
- `render(pose) -> {"front_rgb", "down_rgb", "front_depth"}`: the cameras at the pose
  (uint8 HxWx3, uint8 HxWx3, float32 HxW metres);
- `close()`.

`sim/world.py`'s PyBullet `World` is the implementation the project ships;
`sim/testing.py` has an analytic one (`BoxBackend`) for tests.
"""

from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

from recoverfly.config.sim import SimConfig
from recoverfly.sim.kinematics import DronePose
from recoverfly.sim.scene_spec import ObjectSpec, SceneSpec, Vec3


class SimBackend(Protocol):
    def place_objects(self, objects: list[ObjectSpec], target_index: int = 0) -> None: ...

    def sweep(self, p0: Vec3, p1: Vec3) -> bool: ...

    def render(self, pose: DronePose) -> dict[str, np.ndarray]: ...

    def close(self) -> None: ...


BackendFactory = Callable[[SceneSpec, SimConfig], SimBackend]


def outside_limits(pt: Vec3, scene: SceneSpec, sim_cfg: SimConfig) -> bool:
    """Ground clearance, ceiling and map bounds for the drone's sphere at `pt` (analytic, the
    same for every backend; `scene.ceiling` is nominal, the config's `max_altitude` decides)."""
    r = sim_cfg.drone_radius
    xmin, ymin, xmax, ymax = scene.bounds
    x, y, z = pt
    return (z - r < sim_cfg.min_altitude or z > sim_cfg.max_altitude
            or x - r < xmin or x + r > xmax or y - r < ymin or y + r > ymax)
