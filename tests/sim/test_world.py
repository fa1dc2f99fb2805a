"""World: kinematics, swept-sphere collisions, limits, depth check, target visibility."""

import math

import pytest

from recoverfly.config.sim import SimConfig
from recoverfly.sim.records import ObjectRecord
from recoverfly.sim.kinematics import DronePose, kinematic_step, wrap_angle
from recoverfly.sim.world import World
from recoverfly.sim.testing import fixture_object, fixture_scene

CFG = SimConfig(image_size=64)


@pytest.fixture(scope="module")
def wall():
    w = World(fixture_scene("fixture-wall"), CFG)  # wall faces at x = 9.9 and 10.1, |y| <= 10, z <= 30
    yield w
    w.close()


def test_kinematic_step_rotates_then_translates():
    p = kinematic_step(DronePose(0, 0, 10, 0), 5.0, -2.0, math.pi / 2)  # turn left, then forward
    assert (p.x, p.y, p.z) == pytest.approx((0.0, 5.0, 8.0), abs=1e-12)
    assert p.yaw == pytest.approx(math.pi / 2)
    assert wrap_angle(math.pi) == pytest.approx(-math.pi)
    assert kinematic_step(DronePose(0, 0, 0, 3.0), 0, 0, 0.5).yaw == pytest.approx(3.5 - 2 * math.pi)


def test_thin_wall_across_a_5m_step_is_not_tunnelled(wall):
    p0, p1 = (7.5, 0.0, 10.0), (12.5, 0.0, 10.0)
    assert not wall.sweep(p0, p0) and not wall.sweep(p1, p1)  # both endpoints are free
    assert wall.sweep(p0, p1)
    assert wall.sweep(p1, p0)


def test_capsule_follows_the_segment_direction(wall):
    # 5.5 m along +x ending 0.4 m from the face: the capsule's end cap (r = 0.5) touches it.
    assert wall.sweep((4.0, 0.0, 10.0), (9.5, 0.0, 10.0))
    assert not wall.sweep((4.0, 0.0, 10.0), (9.3, 0.0, 10.0))
    # parallel to the wall at 0.6 m / 0.3 m from its face
    assert not wall.sweep((9.3, -5.0, 10.0), (9.3, 5.0, 10.0))
    assert wall.sweep((9.6, -5.0, 10.0), (9.6, 5.0, 10.0))
    # diagonal through the wall, climbing
    assert wall.sweep((8.0, -2.0, 5.0), (11.0, 1.0, 8.0))


def test_graze_closer_than_the_radius_is_a_hit(wall):
    assert wall.sweep((7.5, 10.3, 10.0), (12.5, 10.3, 10.0))  # passes 0.3 m beside the wall's end
    assert not wall.sweep((7.5, 10.6, 10.0), (12.5, 10.6, 10.0))


def test_vertical_moves_over_the_wall_top(wall):
    assert wall.sweep((10.0, 0.0, 35.0), (10.0, 0.0, 30.0))
    assert not wall.sweep((10.0, 0.0, 36.0), (10.0, 0.0, 31.0))


def test_ground_ceiling_and_bounds_are_analytic(wall):
    r, lo = CFG.drone_radius, CFG.min_altitude
    assert wall.sweep((0, 0, 5), (0, 0, lo + r - 0.05))
    assert not wall.sweep((0, 0, 5), (0, 0, lo + r + 0.05))
    assert wall.sweep((0, 0, 55), (0, 0, 60.5))  # ceiling: cfg.sim.max_altitude = 60
    assert not wall.sweep((0, 0, 55), (0, 0, 59.9))
    assert wall.sweep((-95, 0, 10), (-99.6, 0, 10))  # map edge at -100
    assert not wall.sweep((-95, 0, 10), (-99.4, 0, 10))


def test_objects_are_obstacles_and_are_replaced_per_episode(wall):
    car = fixture_object(ObjectRecord(category="car", colour="red", size="small", position=(-20.0, 0.0, 0.0)))
    wall.place_objects([car])
    assert wall.sweep((-25.0, 0.0, 1.2), (-15.0, 0.0, 1.2))  # through the car body (z <= 1.5)
    moved = fixture_object(ObjectRecord(category="car", colour="red", size="small", position=(-20.0, 30.0, 0.0)))
    wall.place_objects([moved])
    assert not wall.sweep((-25.0, 0.0, 1.2), (-15.0, 0.0, 1.2))
    assert wall.sweep((-25.0, 30.0, 1.2), (-15.0, 30.0, 1.2))
    wall.place_objects([])


def test_depth_check_counts_close_front_pixels(wall):
    near = wall.render(DronePose(9.3, 0.0, 10.0, 0.0))  # 0.6 m from the wall, facing it
    far = wall.render(DronePose(5.0, 0.0, 10.0, 0.0))
    assert near["front_depth"].dtype.name == "float32" and near["front_depth"].shape == (64, 64)
    # metric depth: the optical axis (pitched 15 deg down) meets the wall at 0.6 / cos(15 deg)
    centre = near["front_depth"][31:33, 31:33].mean()
    assert centre == pytest.approx(0.6 / math.cos(math.radians(CFG.front_pitch_deg)), abs=0.03)
    assert wall.depth_too_close(near["front_depth"])
    assert not wall.depth_too_close(far["front_depth"])
    assert near["front_rgb"].shape == (64, 64, 3) and near["down_rgb"].dtype.name == "uint8"


@pytest.mark.parametrize(
    "pose, view",
    [
        (DronePose(-16.0, 0.0, 10.0, 0.0), 0),  # 18.9 m away, facing it
        (DronePose(-10.0, 12.0, 8.0, -math.atan2(12, 10)), 0),  # diagonal, 17.5 m
        (DronePose(0.0, 0.0, 19.0, 1.0), 1),  # straight above, down camera
        (DronePose(3.0, -4.0, 15.0, 2.0), 1),
    ],
)
def test_target_is_visible_within_the_success_radius(pose, view):
    w = World(fixture_scene("fixture-empty"), CFG)
    try:
        w.place_objects([fixture_object(ObjectRecord(category="car", colour="red", size="small", position=(0.0, 0.0, 0.0)))])
        assert math.dist(pose.position, (0, 0, 0)) <= 20.0
        pixels = w.target_pixels(pose)
        assert pixels[view] >= 16, pixels
        assert w.target_pixels(DronePose(-16.0, 0.0, 10.0, math.pi))[0] == 0  # looking away
    finally:
        w.close()
