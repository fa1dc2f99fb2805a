"""evaluate returns what was asked even where its directory holds more, and metrics.json is
byte-identical however the evaluation was interrupted (a fixed aggregation order)."""

import json
import random
from types import SimpleNamespace

import pytest

from recoverfly.config import load_config
from recoverfly.eval import evaluate as ev
from recoverfly.eval.metrics import aggregate


class StubAgent:
    name, fingerprint = "stub", "fp"


def _line(ep_id, seed, split="test-seen", ne=None):
    rng = random.Random(f"{ep_id}-{seed}")
    return {"episode_id": ep_id, "split": split, "scene": "s", "difficulty": rng.choice(["easy", "hard"]),
            "seed": seed, "success": rng.random() < 0.5, "oracle_success": True,
            "ne": ne if ne is not None else rng.uniform(0, 100) / 3, "path_length": rng.uniform(20, 90) / 7,
            "gt_length": rng.uniform(20, 90) / 3, "steps": 3, "termination": "success"}


@pytest.fixture
def harness(tmp_path, monkeypatch):
    """evaluate() over fake 4-episode splits whose jobs finish in a shuffled order."""
    splits = {s: [SimpleNamespace(id=f"{s}-e{i}", reference_length=40.0 + (7 * i) % 5) for i in range(4)]
              for s in ("test-seen", "test-unseen-map", "test-unseen-object")}
    monkeypatch.setattr(ev, "load_dataset", lambda cfg: SimpleNamespace(split=lambda n: splits[n]))
    played, order = [], {"seed": 0, "given": []}

    def run_jobs(cfg, agent, jobs, on_result):
        jobs = list(jobs)
        order["given"].append([(ep.reference_length, ep.id, seed) for ep, seed in jobs])
        random.Random(order["seed"]).shuffle(jobs)  # workers finish episodes in any order
        for ep, seed in jobs:
            played.append((ep.id, seed))
            on_result(_line(ep.id, seed, split=ep.id.rsplit("-e", 1)[0]))

    monkeypatch.setattr(ev, "run_jobs", run_jobs)
    return tmp_path, played, order


def evaluate(overrides, out):
    cfg = load_config("tiny", overrides)
    return ev.evaluate(cfg, policy="expert", out=out, agent=StubAgent(), progress=False)


def test_a_narrower_evaluation_returns_the_requested_subset(harness):
    tmp_path, played, _ = harness
    out = tmp_path / "eval"
    wide = evaluate(["eval.split=all", "eval.seeds=[1,2]", "eval.max_episodes=4"], out).metrics
    assert set(wide) == {"seen", "unseen-map", "unseen-object"}
    played.clear()
    narrow = evaluate(["eval.split=seen", "eval.seeds=[2]", "eval.max_episodes=2"], out).metrics
    assert played == []  # every result was there already
    assert set(narrow) == {"seen"} and set(narrow["seen"]["per_seed"]) == {"2"}
    assert narrow["seen"]["full"]["n"] == 2
    alone = evaluate(["eval.split=seen", "eval.seeds=[2]", "eval.max_episodes=2"], tmp_path / "alone").metrics
    assert narrow == alone  # what a fresh evaluation of just that subset gives
    assert json.loads((out / "metrics.json").read_text()) == narrow


def test_metrics_json_is_byte_identical_however_the_evaluation_was_interrupted(harness):
    tmp_path, played, order = harness
    over = ["eval.split=all", "eval.seeds=[1,2,3]", "eval.max_episodes=4"]
    evaluate(over, tmp_path / "straight")
    reference = (tmp_path / "straight" / "metrics.json").read_bytes()
    for cut in (1, 7, 20):
        out = tmp_path / f"cut{cut}"
        order["seed"] = cut
        evaluate(over, out)
        lines = (out / "episodes.jsonl").read_text().splitlines(keepends=True)
        (out / "episodes.jsonl").write_text("".join(lines[:cut]))  # killed after `cut` episodes
        (out / "metrics.json").unlink()
        order["seed"] = cut + 100  # the rest finishes in yet another order
        evaluate(over, out)
        assert (out / "metrics.json").read_bytes() == reference


def test_aggregate_does_not_depend_on_the_order_of_the_results():
    # Values whose float sum depends on the order: 0.1 + 0.2 + 0.3 != 0.3 + 0.2 + 0.1.
    rows = [_line(f"e{i}", 1, ne=v) for i, v in enumerate([0.1, 0.2, 0.3, 1e16, 1.0, -1e16])]
    want = aggregate(rows, [1])
    for k in range(5):
        shuffled = rows[:]
        random.Random(k).shuffle(shuffled)
        assert aggregate(shuffled, [1]) == want


def test_the_longest_episodes_start_first(harness):
    """So the env slots run out of work together (the order never changes a result)."""
    tmp_path, _, order = harness
    evaluate(["eval.split=all", "eval.seeds=[1,2]", "eval.max_episodes=4"], tmp_path / "eval")
    (given,) = order["given"]
    built = [(40.0 + (7 * i) % 5, f"{split}-e{i}", seed)  # the order evaluate builds its jobs in
             for split in ("test-seen", "test-unseen-map", "test-unseen-object") for seed in (1, 2) for i in range(4)]
    assert given == sorted(built, key=lambda job: -job[0])  # longest first, ties in the built order
    assert given != built
