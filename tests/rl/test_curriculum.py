"""Scene samplers with the paper's long-tail counts, resume equivalence, budget arithmetic."""

from __future__ import annotations

import json
from collections import Counter
from types import SimpleNamespace

import numpy as np
import pytest

from recoverfly.errors import CheckpointError, ConfigError, DataError
from recoverfly.rl.curriculum import (
    EmpiricalSampler,
    QuotaSampler,
    UniformSampler,
    fresh_task_budget,
    group_by_scene,
    make_sampler,
    rollout_budget_fraction,
    total_episode_budget,
)
from recoverfly.rl.replay import EpisodeMixer

COMMON = [1545, 1232, 1010, 842, 710, 596, 520, 413, 330, 243, 170]
RARE = [59, 52, 45, 40, 36, 31, 31, 17]


def _scenes(counts):
    return {f"c{i:02d}": [f"c{i:02d}-{j}" for j in range(n)] for i, n in enumerate(counts)}


PAPER = _scenes(COMMON + RARE)


def test_paper_quota_cycle():
    s = QuotaSampler(PAPER, quota=100, rare_threshold=100)
    rng = np.random.default_rng(0)
    assert s.cycle_length() == 1900
    cycle = [s.next(rng) for _ in range(1900)]
    rare = set(s.rare_scenes())
    assert len(rare) == 8
    by_scene = Counter(s.scene_of(t) for t in cycle)
    assert all(v == 100 for v in by_scene.values()) and len(by_scene) == 19
    n_rare = sum(by_scene[c] for c in rare)
    assert n_rare == 800 and round(100 * n_rare / 1900, 2) == 42.11
    picked = set(cycle)
    for c in rare:
        assert set(PAPER[c]) <= picked  # every rare episode appears in the cycle
    for c in set(PAPER) - rare:  # common scenes: no repeats inside the cycle
        ids = [t for t in cycle if s.scene_of(t) == c]
        assert len(set(ids)) == 100
    # The cycle is shuffled, not grouped by scene.
    assert len({s.scene_of(t) for t in cycle[:100]}) > 10
    # Common streams continue across cycles: the second cycle has no episode of the first.
    second = [s.next(rng) for _ in range(1900)]
    c0 = [t for t in second if s.scene_of(t) == "c00"]
    assert not set(c0) & {t for t in cycle if s.scene_of(t) == "c00"}


def test_quota_common_scene_smaller_than_quota_cycles_without_replacement():
    scenes = {"big": [f"b{i}" for i in range(7)], "rare": ["r0", "r1"]}
    s = QuotaSampler(scenes, quota=10, rare_threshold=5)
    rng = np.random.default_rng(4)
    cycle = [s.next(rng) for _ in range(20)]
    big = [t for t in cycle if t.startswith("b")]
    assert len(big) == 10
    # 10 draws from a 7-episode stream: one full pass, then 3 of a reshuffled pass.
    assert set(big) == set(scenes["big"]) and max(Counter(big).values()) == 2
    rare = [t for t in cycle if t.startswith("r")]
    assert len(rare) == 10 and {"r0", "r1"} <= set(rare)


def test_empirical_frequencies_match_scene_shares():
    s = EmpiricalSampler(PAPER)
    rng = np.random.default_rng(1)
    n = sum(COMMON + RARE)
    epoch = [s.next(rng) for _ in range(n)]
    assert len(set(epoch)) == n  # without replacement per epoch
    # Partial epoch: scene frequencies track N_c / sum N.
    part = Counter(s.scene_of(s.next(rng)) for _ in range(3000))
    for scene, ids in PAPER.items():
        assert part[scene] / 3000 == pytest.approx(len(ids) / n, abs=0.015)


def test_uniform_sampler_equal_scene_share():
    s = UniformSampler(PAPER)
    rng = np.random.default_rng(2)
    draws = Counter(s.scene_of(s.next(rng)) for _ in range(19 * 20))
    assert set(draws.values()) == {20}


@pytest.mark.parametrize("name", ["empirical", "quota", "uniform"])
def test_resume_mid_cycle_continues_identically(name):
    scenes = _scenes([30, 12, 4, 2])
    a = make_sampler(name, scenes, quota=8, rare_threshold=10)
    rng = np.random.default_rng(5)
    for _ in range(27):
        a.next(rng)
    state = json.loads(json.dumps(a.state_dict()))
    rng_state = rng.bit_generator.state
    b = make_sampler(name, scenes, quota=8, rare_threshold=10)
    b.load_state_dict(state)
    rng_b = np.random.default_rng()
    rng_b.bit_generator.state = rng_state
    assert [a.next(rng) for _ in range(100)] == [b.next(rng_b) for _ in range(100)]


def test_deterministic_given_seed():
    def run(seed):
        s = make_sampler("quota", PAPER, 100, 100)
        rng = np.random.default_rng(seed)
        return [s.next(rng) for _ in range(500)]

    assert run(3) == run(3) and run(3) != run(4)


def test_bad_inputs():
    with pytest.raises(ConfigError):
        make_sampler("balanced", PAPER)
    with pytest.raises(DataError):
        EmpiricalSampler({"a": ["x"], "b": ["x"]})
    with pytest.raises(DataError):
        EmpiricalSampler({"a": []})
    with pytest.raises(CheckpointError):
        UniformSampler(PAPER).load_state_dict(EmpiricalSampler(PAPER).state_dict())
    with pytest.raises(CheckpointError):
        EmpiricalSampler(_scenes([3])).load_state_dict(EmpiricalSampler(_scenes([3, 1])).state_dict())


def test_group_by_scene_keeps_order():
    recs = [SimpleNamespace(id=i, scene=s) for i, s in [("e1", "b"), ("e2", "a"), ("e3", "b")]]
    assert group_by_scene(recs) == {"b": ["e1", "e3"], "a": ["e2"]}


def test_budget_arithmetic():
    assert rollout_budget_fraction(0.25, 0.2) == pytest.approx(0.3125)
    n_fresh = fresh_task_budget(7922, 0.25)
    assert n_fresh == 1981  # 1980.5 rounded half up
    total = total_episode_budget(n_fresh, 0.2)
    assert total == 2476 and total / 7922 == pytest.approx(0.3125, abs=1e-3)
    # Consistent with the mixer: exactly n_fresh fresh slots in `total` resets, not fewer.
    mixer = EpisodeMixer(0.2)
    fresh = [mixer.next(True) for _ in range(total)].count("fresh")
    assert fresh == n_fresh
    for eta in (0.0, 0.5, 0.7, 0.9):
        e = total_episode_budget(10, eta)
        m = EpisodeMixer(eta)
        assert e - m.replay_slots(e) >= 10 > (e - 1) - m.replay_slots(e - 1)
    with pytest.raises(ConfigError):
        fresh_task_budget(0, 0.25)
