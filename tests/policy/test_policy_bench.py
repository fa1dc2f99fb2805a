"""bench_policy on stubs whose costs are known: the figures it prints follow from those costs."""

import pytest
from policy_fixtures import TINY

import recoverfly.policy.bench as bench
from recoverfly.config import load_config
from recoverfly.policy.bench import bench_policy, format_bench


class FakeClock:
    """`time.perf_counter` that only the stubs below advance, by their known cost."""

    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now

    def costing(self, fn, seconds):
        def stub(*args, **kwargs):
            self.now += seconds
            return fn(*args, **kwargs)
        return stub


def test_the_least_disturbed_run_counts_and_warmups_do_not():
    clock = FakeClock()
    costs = iter([0.050, 0.040, 0.012, 0.004, 0.009])  # two warm-ups, then three timed runs

    def run():
        clock.now += next(costs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(bench.time, "perf_counter", clock)
        assert bench._time_ms(run, repeats=3) == pytest.approx(4.0)


def test_bench_figures_follow_from_known_step_costs(monkeypatch):
    """Our decoder costs 2 ms (+1 ms per row), generate() 6 ms (+3 per row), the prefill both
    pay 1.5 ms: the bench reports those times, their ratios, and our decoder's target met."""
    clock = FakeClock()
    cost = {"act": (0.002, 0.001), "generate_tokens": (0.006, 0.003), "_prefill_only": (0.0015, 0.0)}

    def priced(name):
        real = getattr(bench, name)
        base, per_row = cost[name]

        def stub(policy, inputs, *args, **kwargs):
            clock.now += base + per_row * len(inputs)
            return real(policy, inputs, *args, **kwargs)
        return stub

    for name in cost:
        monkeypatch.setattr(bench, name, priced(name))
    monkeypatch.setattr(bench.time, "perf_counter", clock)
    result = bench_policy(load_config("default", TINY), batches=(1, 3), repeats=2)
    one, three = result["batches"]["1"], result["batches"]["3"]
    assert (one["ours_ms"], one["generate_ms"], one["prefill_ms"]) == (3.0, 9.0, 1.5)
    assert (three["ours_ms"], three["generate_ms"], three["prefill_ms"]) == (5.0, 15.0, 1.5)
    assert (one["speedup"], one["speedup_bound"], three["speedup"], three["speedup_bound"]) == (3.0, 6.0, 3.0, 10.0)
    assert one["greedy_identical"] and three["greedy_identical"]  # the real decoders agree
    assert result["targets"] == {"no_slower_at_batch_1": True}
    text = format_bench(result)
    assert "    1      3.00         9.00    3.00x" in text and "target no_slower_at_batch_1: met" in text
