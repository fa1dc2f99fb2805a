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


def _rare_share(scope: str, resets: int = 5000) -> float:
    """Rare-scene share of all episodes (fresh and replays) in stage II: the paper's per-scene
    counts, the quota sampler (q = 100: rare scenes are 42.11% of a cycle), eta = 0.2 and a
    pool of mostly common-scene entries (20 per common scene, one in 4 of the 8 rare scenes)."""
    from recoverfly.config.data import PAPER_COMMON_COUNTS, PAPER_RARE_COUNTS

    counts = [*PAPER_COMMON_COUNTS, *PAPER_RARE_COUNTS]
    eps = [SimpleNamespace(id=f"s{c}-{i}", scene=f"s{c}") for c, n in enumerate(counts) for i in range(n)]
    rare = {f"s{c}" for c, n in enumerate(counts) if n < 100}
    pool = FailurePool()
    for c, n in enumerate(counts):
        for i in range(20 if n >= 100 else int(c % 2 == 0)):
            pool.record_fresh(f"s{c}-{i}", f"s{c}", False, "collision")
    cfg = RecoverflyConfig().with_overrides({"replay.eta": 0.2, "replay.scope": scope, "curriculum.quota": 100,
                                             "curriculum.rare_threshold": 100})
    source = TaskSource(cfg, {e.id: e for e in eps}, make_sampler_for(cfg, "quota", eps), pool,
                        np.random.default_rng(3))
    played = [source() for _ in range(resets)]
    replays = sum(replay for _, replay in played)
    if scope == "pool":
        assert replays == resets // 5  # every fifth reset, from the whole pool
    else:  # a replay slot of a rare scene without entries plays the selection fresh
        assert 0.15 * resets < replays < resets // 5
    return 100 * sum(task.scene in rare for task, _ in played) / resets


def test_scene_scoped_replay_keeps_the_quota_cycles_rare_share():
    """replay.scope=scene: the scene is sampled first and a replay slot replays an entry of it,
    so all episodes keep the quota cycle's 42.11% rare share (measured: 42.3%). With
    scope=pool the replays keep the pool's common-scene mix: 34.3% (0.8 x 42.1 + 0.2 x 1.8)."""
    assert abs(_rare_share("scene") - 42.11) <= 2.0
    assert _rare_share("pool") < 36.0


def test_scene_scoped_replay_takes_an_entry_of_the_sampled_scene_or_plays_the_selection():
    cfg = RecoverflyConfig().with_overrides({"replay.eta": 0.5, "curriculum.quota": 4, "curriculum.rare_threshold": 2})
    episodes, eps = _episodes()
    pool = FailurePool()
    pool.record_fresh("s0-5", "s0", False, "collision")
    scene_source = TaskSource(cfg, episodes, make_sampler_for(cfg, "quota", eps), pool, np.random.default_rng(1))
    stream = TaskSource(cfg.with_overrides({"replay.enabled": False}), episodes, make_sampler_for(cfg, "quota", eps),
                        FailurePool(), np.random.default_rng(1))
    for i in range(24):
        selection, _ = stream()
        task, replay = scene_source()
        if replay:  # a replay slot of scene s0 replays s0's entry
            assert i % 2 == 1 and selection.scene == "s0" and task.id == "s0-5"
        else:  # fresh, or a replay slot of a scene without entries: the selection itself
            assert task.id == selection.id
    assert scene_source.replays > 0 and scene_source.fresh + scene_source.replays == 24
