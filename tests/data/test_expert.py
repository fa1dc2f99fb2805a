"""The geometric checker and the expert: collision-free, on the bin grid, landing in the radius."""

import math

import numpy as np
import pytest

from recoverfly.config.data import DataConfig
from recoverfly.config.sim import EventsConfig, SimConfig
from recoverfly.data.expert import LAND, Expert, simulate
from recoverfly.sim.bins import BinGrid
from recoverfly.sim.kinematics import wrap_angle
from recoverfly.sim.occupancy import Geometry, height_map
from recoverfly.data.sampling import SceneSampler
from recoverfly.sim.objects import TRAIN_CATEGORIES, build_object, world_parts
from recoverfly.sim.scene import get_scene
from recoverfly.sim.scene_spec import Box, Cylinder, SceneSpec, Sphere

GREY = (0.5, 0.5, 0.5, 1.0)


def _clearance(points: np.ndarray, prims, step: float = 0.1) -> float:
    """Brute force, independent of occupancy.py: exact distance of densely sampled path points."""
    samples = []
    for a, b in zip(points[:-1], points[1:]):
        n = max(int(np.linalg.norm(b - a) / step) + 1, 2)
        samples.append(a + np.linspace(0, 1, n)[:, None] * (b - a))
    p = np.concatenate(samples)
    best = np.inf
    for o in prims:
        c = np.asarray(o.center)
        if isinstance(o, Box):
            d = np.maximum(np.abs(p - c) - np.asarray(o.half_extents), 0.0)
            dist = np.linalg.norm(d, axis=1)
        elif isinstance(o, Cylinder):
            radial = np.maximum(np.linalg.norm(p[:, :2] - c[:2], axis=1) - o.radius, 0.0)
            vertical = np.maximum(np.abs(p[:, 2] - c[2]) - o.height / 2, 0.0)
            dist = np.hypot(radial, vertical)
        else:
            dist = np.maximum(np.linalg.norm(p - c, axis=1) - o.radius, 0.0)
        best = min(best, float(dist.min()))
    return best


def test_segment_tests_hit_and_miss():
    g = Geometry.from_primitives([Box((10, 0, 5), (1, 1, 5), GREY), Cylinder((0, 10, 4), 0.2, 8, GREY),
                                  Sphere((-10, 0, 5), 1.0, GREY)])
    assert g.segment_hits((0, 0, 5), (20, 0, 5), 0.5)  # through the box
    assert g.segment_hits((0, 0, 5), (20, 0, 5), 0.0)
    assert g.segment_hits((0, 1.4, 5), (20, 1.4, 5), 0.5)  # grazing within the radius
    assert not g.segment_hits((0, 1.6, 5), (20, 1.6, 5), 0.5)
    assert not g.segment_hits((0, 0, 10.6), (20, 0, 10.6), 0.5)  # over the box
    assert g.segment_hits((-5, 10.6, 3), (5, 10.6, 3), 0.5)  # past the thin pole
    assert not g.segment_hits((-5, 10.8, 3), (5, 10.8, 3), 0.5)
    assert not g.segment_hits((-5, 10, 8.8), (5, 10, 8.8), 0.5)  # above the pole (capsule bound)
    assert g.segment_hits((-10, -5, 5), (-10, 5, 5), 0.5)  # through the sphere
    assert not g.segment_hits((-10, -5, 6.6), (-10, 5, 6.6), 0.5)
    assert g.segment_hits((10, 0, 20), (10, 0, 9), 0.5)  # vertical descent onto the roof
    assert g.box_overlaps((8, -1, 0), (8.6, 1, 1), 0.5) and not g.box_overlaps((7, -1, 0), (8.4, 1, 1), 0.5)


def test_height_map_is_conservative():
    g = Geometry.from_primitives([Box((10, 0, 20), (3, 3, 20), GREY), Cylinder((-10, 0, 4), 0.3, 8, GREY)])
    hm = height_map(g, (-20, -20, 20, 20), 2.0, 1.0)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-20, 20, (4000, 2))
    for x, y in pts:
        i, j = hm.index(x, y)
        near_box = abs(x - 10) <= 4 and abs(y) <= 4
        near_pole = math.hypot(x + 10, y) <= 1.3
        if near_box:
            assert hm.top[i, j] >= 41.0
        if near_pole:
            assert hm.top[i, j] >= 9.0
    assert hm.top[hm.index(0.0, 0.0)] == 0.0


def test_bin_grid_decoding():
    g = BinGrid(-5.0, 5.0, 99)
    assert g.value(49) == 0.0 and g.value(0) == -5.0 and g.value(98) == 5.0
    assert g.nearest(0.03) == 49 and g.on_grid(g.value(17)) and not g.on_grid(0.03)
    assert g.around(0.05) == [49, 50]
    assert wrap_angle(math.pi) == pytest.approx(-math.pi) and wrap_angle(-math.pi) == pytest.approx(-math.pi)


def test_simulate_rotates_then_translates():
    poses = simulate((0, 0, 10, 0), [(5.0, 1.0, math.pi / 2, 0), (5.0, -1.0, math.pi / 2, 0), LAND, (5, 0, 0, 0)])
    assert len(poses) == 3
    assert poses[1][:3] == pytest.approx((0, 5, 11), abs=1e-9)
    assert poses[2][:3] == pytest.approx((-5, 5, 10), abs=1e-9)


def test_expert_flies_around_a_tall_wall_and_over_a_low_one():
    sim, ev = SimConfig(), EventsConfig()
    tall = Box((0, 0, 50), (2, 40, 50), GREY)  # above the ceiling: must go around
    low = Box((40, 0, 5), (2, 60, 5), GREY)  # 10 m: flown over at cruise altitude 20 m
    scene = SceneSpec("t", "test", 0, (-100, -100, 100, 100), 60.0, GREY, (tall, low), ())
    ex = Expert(scene, sim, ev, 2.0)
    plan = ex.plan((-30, 0, 20, 0), (60, 0, 10), (60, 5, 0))
    assert plan is not None
    pts = np.asarray(plan.path)
    assert np.abs(pts[:, 1]).max() > 40  # went round the end of the tall wall
    assert np.abs(pts[:, 1]).max() < 60  # not round the end of the low one
    assert _clearance(pts, [tall, low]) >= sim.drone_radius
    # Blocked completely: no plan.
    closed = SceneSpec("c", "test", 0, (-100, -100, 100, 100), 60.0, GREY, (Box((0, 0, 50), (2, 100, 50), GREY),), ())
    assert Expert(closed, sim, ev, 2.0).plan((-30, 0, 20, 0), (60, 0, 10), (60, 5, 0)) is None


@pytest.fixture(scope="module")
def sampled():
    data = DataConfig(city_size_m=500.0)
    sim, ev = SimConfig(), EventsConfig()
    out = []
    for sid in ("city-00", "city-01", "city-03", "unseen-00"):
        sampler = SceneSampler(get_scene(sid, data), data, sim, ev)
        for k, want in enumerate(("easy", "hard", "easy")):
            rng = np.random.default_rng([7, k, len(out)])
            out.append((sampler, sampler.sample(rng, f"t-{sid}-{k}", "train", TRAIN_CATEGORIES, want), want))
    return sim, ev, data, out


def test_expert_paths_are_collision_free(sampled):
    sim, ev, data, eps = sampled
    for sampler, rec, _ in eps:
        pts = np.asarray(rec.reference_path)
        scene = sampler.scene
        objects = [build_object(o) for o in (rec.target, *rec.distractors)]
        prims = [*scene.buildings, *scene.obstacles, *(p for o in objects for p in world_parts(o))]
        # Independent dense check and the conservative checker, at the exact drone radius.
        assert _clearance(pts, prims) >= sim.drone_radius + 0.1, rec.id
        assert Geometry.from_primitives(prims).first_hit(pts, sim.drone_radius) == -1
        assert pts[:, 2].min() > sim.min_altitude and pts[:, 2].max() < sim.max_altitude
        xmin, ymin, xmax, ymax = scene.bounds
        assert xmin + sim.drone_radius < pts[:, 0].min() and pts[:, 0].max() < xmax - sim.drone_radius
        assert ymin + sim.drone_radius < pts[:, 1].min() and pts[:, 1].max() < ymax - sim.drone_radius


def test_expert_avoids_tall_buildings_rather_than_overflying(sampled):
    sim, _, _, eps = sampled
    assert max(np.asarray(r.reference_path)[:, 2].max() for _, r, _ in eps) < sim.max_altitude - 5
    # Some route passes beside a building taller than the ceiling (within 15 m horizontally).
    beside = 0
    for sampler, rec, _ in eps:
        pts = np.asarray(rec.reference_path)
        for b in sampler.scene.buildings:
            if 2 * b.half_extents[2] > sim.max_altitude:
                d = np.maximum(np.abs(pts[:, :2] - np.asarray(b.center[:2])) - np.asarray(b.half_extents[:2]), 0)
                beside += int(np.linalg.norm(d, axis=1).min() < 15)
    assert beside > 0


def test_commands_on_grid_replay_to_path_and_land_in_radius(sampled):
    sim, ev, data, eps = sampled
    acts = sim.actions
    grids = [BinGrid(*acts.forward, acts.n_bins), BinGrid(*acts.vertical, acts.n_bins), BinGrid(*acts.yaw, acts.n_bins)]
    for _, rec, want in eps:
        assert rec.difficulty == want
        assert rec.expert_actions[-1] == (0.0, 0.0, 0.0, 1)
        assert all(a[3] == 0 for a in rec.expert_actions[:-1])
        assert len(rec.expert_actions) <= ev.max_steps
        for a in rec.expert_actions:
            for v, g, (lo, hi) in zip(a[:3], grids, (acts.forward, acts.vertical, acts.yaw)):
                assert lo <= v <= hi and g.on_grid(v)
        poses = simulate((rec.start.x, rec.start.y, rec.start.z, rec.start.yaw), rec.expert_actions)
        replay = np.asarray([p[:3] for p in poses])
        assert replay == pytest.approx(np.asarray(rec.reference_path), abs=2e-3)
        length = np.linalg.norm(np.diff(replay, axis=0), axis=1).sum()
        assert rec.reference_length == pytest.approx(length, abs=1e-2)
        assert data.route_min_m <= rec.reference_length <= data.route_max_m
        end = replay[-1]
        assert np.linalg.norm(end - np.asarray(rec.target.position)) < ev.success_radius
        assert 5.0 <= end[2] <= 15.0
        # The env's continuous-away rule would not end the expert's episode.
        d = np.linalg.norm(replay - np.asarray(rec.target.position), axis=1)
        run = best = 0
        for inc in np.diff(d) > 0:
            run = run + 1 if inc else 0
            best = max(best, run)
        assert best < ev.away_steps


def test_distractors_make_the_description_matter(sampled):
    for _, rec, _ in sampled[3]:
        t = rec.target
        assert 2 <= len(rec.distractors) <= 4
        assert all((d.category, d.colour) != (t.category, t.colour) for d in rec.distractors)
        assert any(d.category == t.category for d in rec.distractors)
        assert any(d.colour == t.colour for d in rec.distractors)
        for d in rec.distractors:  # outside the success radius: landing by a distractor fails
            assert 26.0 <= math.dist(d.position[:2], t.position[:2]) <= 45.0
        assert t.category in rec.instruction and t.colour in rec.instruction and t.size in rec.instruction


def test_objects_stand_in_free_space(sampled):
    for sampler, rec, _ in sampled[3]:
        g = sampler.expert.geometry
        for o in (rec.target, *rec.distractors):
            for p in world_parts(build_object(o)):
                c = np.asarray(p.center)
                e = np.asarray(p.half_extents) if isinstance(p, Box) else np.full(3, getattr(p, "radius", 0.0))
                assert not g.box_overlaps(c - e, c + e, 0.0)
