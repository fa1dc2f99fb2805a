"""Scenes: seeded, styled, bounded primitive counts, low and tall buildings; the object catalogue."""

import math

import numpy as np
import pytest

from recoverfly.config.data import DataConfig
from recoverfly.sim.records import ObjectRecord
from recoverfly.sim.objects import (COLOURS, SIZES, TRAIN_CATEGORIES, UNSEEN_CATEGORIES, build_object,
                                    object_extent, world_parts)
from recoverfly.sim.scene import MAX_BUILDINGS, MAX_THIN, _build, get_scene, scene_catalogue
from recoverfly.sim.scene_spec import Box, Cylinder, Sphere


def test_catalogue_roles_and_order():
    cfg = DataConfig()
    cat = scene_catalogue(cfg)
    train = [s for s in cat if s.role == "train"]
    unseen = [s for s in cat if s.role == "unseen-map"]
    assert len(train) == 19 == len(cfg.common_counts) + len(cfg.rare_counts)
    assert len(unseen) == cfg.unseen_map_scenes
    assert cat[:19] == train and cat[19:] == unseen  # train first, in long-tail order
    assert len({s.scene_id for s in cat}) == len(cat)
    assert len({s.seed for s in cat}) == len(cat)
    assert len({s.style for s in train}) >= 4
    # Unseen maps are new environments: no training scene shares their style.
    assert not {s.style for s in unseen} & {s.style for s in train}
    # A different dataset seed gives different scenes.
    assert [s.seed for s in scene_catalogue(DataConfig(seed=1))] != [s.seed for s in cat]


def test_scene_is_deterministic_and_cached():
    cfg = DataConfig(city_size_m=400.0)
    a = get_scene("city-03", cfg)
    assert get_scene("city-03", cfg) is a
    _build.cache_clear()
    b = get_scene("city-03", cfg)
    assert a == b and a is not b
    assert get_scene("city-04", cfg) != a
    with pytest.raises(KeyError, match="unknown scene"):
        get_scene("city-99", cfg)


@pytest.mark.parametrize("sid", ["city-00", "city-01", "city-02", "city-03", "city-04", "unseen-00"])
def test_scene_content(sid):
    cfg = DataConfig()
    sc = get_scene(sid, cfg)
    half = cfg.city_size_m / 2
    assert sc.bounds == (-half, -half, half, half)
    assert 10 <= len(sc.buildings) <= MAX_BUILDINGS
    assert 0 < len(sc.obstacles) <= MAX_THIN
    heights = np.array([2 * b.half_extents[2] for b in sc.buildings])
    assert (heights > 60.0).any(), "tall buildings above the ceiling make avoidance matter"
    assert (heights < 30.0).any(), "low buildings can be flown over"
    for b in sc.buildings:
        assert isinstance(b, Box)
        assert b.center[2] == pytest.approx(b.half_extents[2])  # standing on the ground
        assert -half <= b.center[0] - b.half_extents[0] and b.center[0] + b.half_extents[0] <= half
    assert any(isinstance(o, Cylinder) for o in sc.obstacles)
    thin = [o for o in sc.obstacles if isinstance(o, Cylinder)]
    assert all(o.radius < 0.5 for o in thin)  # poles and trunks are thin
    assert all(isinstance(o, (Cylinder, Sphere)) for o in sc.obstacles)


def test_categories_disjoint_and_buildable():
    assert not set(TRAIN_CATEGORIES) & set(UNSEEN_CATEGORIES)
    assert len(UNSEEN_CATEGORIES) >= 3 and len(TRAIN_CATEGORIES) >= 6
    for cat in TRAIN_CATEGORIES + UNSEEN_CATEGORIES:
        spec = build_object(ObjectRecord(category=cat, colour="red", size="medium", position=(0, 0, 0)))
        assert spec.parts and any(p.rgba == COLOURS["red"] for p in spec.parts)


def test_parts_in_object_frame_and_quarter_turns():
    rec = ObjectRecord(category="bus", colour="blue", size="medium", position=(100.0, -50.0, 0.0), yaw=1.4)
    spec = build_object(rec)
    assert spec.yaw == pytest.approx(math.pi / 2)  # rounded to a quarter turn
    assert spec.position == (100.0, -50.0, 0.0)
    assert spec.parts[0].center[:2] == (0.0, 0.0) and spec.parts[0].half_extents[0] == pytest.approx(6.0)
    world = world_parts(spec)
    xs = [p.center[0] for p in world]
    ys = [p.center[1] for p in world]
    assert 95 < min(xs) and max(xs) < 105 and -57 < min(ys) and max(ys) < -43
    # Turned a quarter: the 12 m length now lies along y.
    assert world[0].half_extents[1] == pytest.approx(6.0) and world[0].half_extents[0] == pytest.approx(1.25)
    wheel = world[2]
    assert wheel.center[:2] == pytest.approx((100.0 - spec.parts[2].center[1], -50.0 + spec.parts[2].center[0]))
    assert min(p.center[2] for p in world) > 0  # above the ground
    with pytest.raises(ValueError, match="unknown object category"):
        build_object(ObjectRecord(category="dragon", colour="red", size="small", position=(0, 0, 0)))


def test_realistic_sizes():
    hx, hy, top = object_extent("car", "medium")
    assert 2 * hx == pytest.approx(4.5, abs=0.3) and 2 * hy == pytest.approx(1.8, abs=0.3) and 1.3 < top < 1.8
    hx, hy, top = object_extent("bus", "medium")
    assert 2 * hx == pytest.approx(12.0, abs=0.5) and 2.8 < top < 3.3


@pytest.mark.parametrize("cat", TRAIN_CATEGORIES + UNSEEN_CATEGORIES)
def test_visible_from_20m_at_64px(cat):
    # 90-degree FOV at 64 px: one pixel is 2*20*tan(45)/64 = 0.625 m at 20 m; 16 px = 6.25 m^2.
    for size in SIZES:
        hx, hy, top = object_extent(cat, size)
        silhouette = max(2 * hx * top, 2 * hy * top, 4 * hx * hy)
        assert silhouette / 0.625**2 >= 16, (cat, size, silhouette)
