"""TaskSource under torchrun: one scene-sampler stream dealt to the ranks in turn."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from recoverfly.config import RecoverflyConfig
from recoverfly.rl.replay import FailurePool
from recoverfly.rl.trainer import TaskSource, make_sampler_for


def _episodes():
    eps = [SimpleNamespace(id=f"s{c}-{i}", scene=f"s{c}") for c, n in enumerate([6, 3, 1]) for i in range(n)]
    return {e.id: e for e in eps}, eps


def _source(cfg, rank, world, seed=7):
    episodes, eps = _episodes()
    sampler = make_sampler_for(cfg, "quota", eps)
    rng = np.random.default_rng(seed + rank)
    shared = np.random.default_rng(seed) if world > 1 else rng
    return TaskSource(cfg, episodes, sampler, FailurePool(), rng, rank=rank, world_size=world, sampler_rng=shared)


def test_ranks_take_alternate_selections_of_one_stream():
    cfg = RecoverflyConfig().with_overrides({"replay.enabled": False, "curriculum.quota": 4,
                                             "curriculum.rare_threshold": 2})
    single = _source(cfg, 0, 1)
    stream = [single().__getitem__(0).id for _ in range(24)]  # two quota cycles of 3 scenes x 4
    r0, r1 = _source(cfg, 0, 2), _source(cfg, 1, 2)
    got0 = [r0()[0].id for _ in range(12)]
    got1 = [r1()[0].id for _ in range(12)]
    assert got0 == stream[0::2] and got1 == stream[1::2]
    for cycle in (slice(0, 12), slice(12, 24)):  # together the ranks keep each cycle's quota
        together = stream[cycle]
        assert sorted(t.split("-")[0] for t in together) == ["s0"] * 4 + ["s1"] * 4 + ["s2"] * 4


def test_resume_restores_the_shared_stream():
    cfg = RecoverflyConfig().with_overrides({"replay.enabled": False})
    a = _source(cfg, 1, 2)
    for _ in range(3):
        a()
    b = _source(cfg, 1, 2)
    b.load_state_dict(a.state_dict())
    assert [a()[0].id for _ in range(5)] == [b()[0].id for _ in range(5)]
