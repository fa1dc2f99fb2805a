"""bench_env on a backend whose render costs a known time: the figures must carry that cost."""

import functools

from recoverfly.config import RecoverflyConfig
from recoverfly.sim.bench import bench_env, format_bench
from recoverfly.sim.testing import GeometryBackend

RENDER_MS = 2.0


def test_bench_env_measures_a_known_render_cost():
    """Every render busy-waits RENDER_MS: a step (which renders once) cannot take less, a bare
    render cannot take less, one env cannot exceed 1000 / RENDER_MS steps/s, and the step
    costs at least its bare render (the env's own work comes on top)."""
    cfg = RecoverflyConfig().with_overrides({"sim.image_size": 32})
    slow = functools.partial(GeometryBackend, render_s=RENDER_MS / 1000)
    r = bench_env(cfg, seconds=0.3, backend_factory=slow)
    assert r["workers"] == 2 and r["vector_envs"] == 8  # eval.num_envs of the default config
    assert 1.0 <= r["renders_per_step"] <= 2.0  # each step renders; resets render once more
    assert r["bare_render_ms"] >= RENDER_MS
    assert r["step_ms"] >= RENDER_MS * r["renders_per_step"]
    assert r["single_steps_per_s"] <= 1000 / RENDER_MS
    assert r["step_over_render"] >= 0.95
    # slots share a worker's CPU: no process, however many slots it steps, beats one render at a time
    assert r["inprocess_steps_per_s"] <= 1000 / RENDER_MS
    assert r["vector_steps_per_s"] <= r["workers"] * 1000 / RENDER_MS
    assert len(r["worker_busy"]) == 2 and all(0 < b <= 1 for b in r["worker_busy"])
    assert r["independent_steps_per_s"] <= r["workers"] * 1000 / RENDER_MS
    assert r["worker_clients"] == 4 and r["clients_render_over_one"] > 0
    text = format_bench(r)
    assert "target <= 1.25x" in text and "target >= 1.7x" in text and "machine ceiling" in text
