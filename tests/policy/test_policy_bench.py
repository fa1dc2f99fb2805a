import pytest
from policy_fixtures import TINY

from recoverfly.config import load_config
from recoverfly.policy.bench import bench_policy, format_bench


def test_bench_reports_both_decoders_and_agreement():
    result = bench_policy(load_config("default", TINY), batches=(1, 3), repeats=1)
    assert set(result["batches"]) == {"1", "3"}
    for row in result["batches"].values():
        assert row["ours_ms"] > 0 and row["generate_ms"] > 0 and row["greedy_identical"] is True
        # the bound is computed before rounding the times it is made of: agree to the last digit
        assert 0 < row["prefill_ms"]
        assert row["speedup_bound"] == pytest.approx(row["generate_ms"] / row["prefill_ms"], rel=0.01, abs=0.011)
        assert row["speedup"] == pytest.approx(row["generate_ms"] / row["ours_ms"], rel=0.01, abs=0.011)
    assert set(result["targets"]) == {"no_slower_at_batch_1"}
    text = format_bench(result)
    assert "generate ms" in text and "bound" in text and len(text.splitlines()) == 6
