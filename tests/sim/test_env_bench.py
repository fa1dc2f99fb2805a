"""bench_env runs end to end on the synthetic city and reports consistent figures."""

import pytest

from recoverfly.config import RecoverflyConfig
from recoverfly.sim.bench import bench_env, format_bench


def test_bench_env_reports_all_figures():
    cfg = RecoverflyConfig().with_overrides({"sim.image_size": 32})
    r = bench_env(cfg, seconds=0.3)
    assert r["single_steps_per_s"] > 0 and r["vector_steps_per_s"] > 0 and r["workers"] == 2
    assert r["vector_envs"] == 8  # eval.num_envs of the default config
    assert len(r["worker_busy"]) == 2 and all(0 < b <= 1 for b in r["worker_busy"])
    assert r["step_over_render"] == pytest.approx(r["step_ms"] / (r["bare_render_ms"] * r["renders_per_step"]))
    assert r["vector_over_single"] == r["vector_steps_per_s"] / r["single_steps_per_s"]
    # the scaling baseline: the same slots in one process
    assert r["inprocess_steps_per_s"] > 0
    assert r["vector_over_inprocess"] == r["vector_steps_per_s"] / r["inprocess_steps_per_s"]
    assert r["inprocess_over_single"] == r["inprocess_steps_per_s"] / r["single_steps_per_s"]
    assert r["worker_clients"] == 4 and r["clients_render_over_one"] > 0
    assert 1.0 <= r["renders_per_step"] <= 2.0
    assert r["independent_steps_per_s"] > 0
    assert r["ceiling_over_single"] == r["independent_steps_per_s"] / r["single_steps_per_s"]
    assert r["vector_over_ceiling"] == r["vector_steps_per_s"] / r["independent_steps_per_s"]
    # busy-waiting one env step per slot cannot beat 2 workers' worth of CPU
    assert 0 < r["lockstep_over_single"] <= 2.2
    text = format_bench(r)
    assert "target <= 1.25x" in text and "target >= 1.7x" in text and "machine ceiling" in text and "lockstep ceiling" in text and "busy share" in text
    assert "x 1 process (target >= 1.7x)" in text and "4 PyBullet clients in turn" in text
