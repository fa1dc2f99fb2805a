"""The drone's kinematics, shared by the env, every simulator backend and the expert planner.

Yaw 0 looks along +x; positive yaw turns left (counter-clockwise seen from above). A command
`(dx, dz, dpsi)` first turns (`yaw += dpsi`, wrapped), then moves `dx` along the new heading
and `dz` vertically.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from recoverfly.sim.scene_spec import Vec3


@dataclass(frozen=True)
class DronePose:
    """Kinematic drone state; yaw 0 looks along +x, positive yaw turns left."""

    x: float
    y: float
    z: float
    yaw: float

    @property
    def position(self) -> Vec3:
        return (self.x, self.y, self.z)


def wrap_angle(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def wrap_bearing(a: float) -> float:
    """Wrap an angle to (-pi, pi] as atan2 does: the prompt's bearings (rounded as they always
    were, apart from `wrap_angle`'s, so that every prompt stays the same)."""
    return math.atan2(math.sin(a), math.cos(a))


def kinematic_step(pose: DronePose, dx: float, dz: float, dpsi: float) -> DronePose:
    """Rotate first, then move `dx` along the new heading and `dz` vertically."""
    yaw = wrap_angle(pose.yaw + dpsi)
    return DronePose(pose.x + dx * math.cos(yaw), pose.y + dx * math.sin(yaw), pose.z + dz, yaw)
