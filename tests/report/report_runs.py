"""Builders of fixture run and study directories for the report tests (not a test module)."""

import json

from recoverfly.eval.metrics import aggregate
from recoverfly.rl import log_keys as K

SPLIT_FILES = ("test-seen", "test-unseen-map", "test-unseen-object")


def episodes(success_pattern, seeds=(1, 42, 12345)):
    """Results for 4 episodes per split per seed; success_pattern(split_i, ep_i, seed) -> bool."""
    out = []
    for si, split in enumerate(SPLIT_FILES):
        for seed in seeds:
            for i in range(4):
                ok = success_pattern(si, i, seed)
                out.append({"episode_id": f"{split}-{i}", "split": split, "scene": f"s{i % 2}",
                            "difficulty": "easy" if i < 2 else "hard", "seed": seed, "success": ok,
                            "oracle_success": ok or i == 3, "ne": 5.0 if ok else 80.0 + i,
                            "path_length": 150.0, "gt_length": 170.0 + 100 * i, "steps": 40,
                            "termination": "success" if ok else "collision"})
    return out


def write_eval(run_dir, policy, results, with_metrics=True):
    d = run_dir / "eval" / policy
    d.mkdir(parents=True, exist_ok=True)
    (d / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in results))
    if with_metrics:
        (d / "metrics.json").write_text(json.dumps(aggregate(results)))


def write_stage(run_dir, stage, returns, events, pool=None):
    d = run_dir / stage
    d.mkdir(parents=True, exist_ok=True)
    (d / "log.jsonl").write_text("".join(
        json.dumps({K.UPDATE: i, K.STAGE: int(stage[-1]), K.MEAN_RETURN: r, K.EVENTS: events}) + "\n"
        for i, r in enumerate(returns)))
    if pool is not None:
        (d / "replay_pool.json").write_text(json.dumps({"entries": pool}))


def make_ablation_study(root):
    study = root / "abl"
    variants = [
        {"name": "id1", "label": "ID 1", "components": {"failure_replay": False, "reference_kl": False}},
        {"name": "id2", "label": "ID 2", "components": {"failure_replay": True, "reference_kl": False}},
        {"name": "id3", "label": "ID 3", "components": {"failure_replay": True, "reference_kl": True}},
    ]
    study.mkdir(parents=True)
    (study / "study.json").write_text(json.dumps({"study": "ablations", "variants": variants}))
    write_eval(study / "init", "init", episodes(lambda s, i, seed: i == 0))
    # id1: successes on episodes 0, 1; id2: 0 and 2 -> on each split and seed S->S 1, S->F 1, F->S 1, F->F 1
    write_eval(study / "id1", "final", episodes(lambda s, i, seed: i in (0, 1)))
    write_eval(study / "id2", "final", episodes(lambda s, i, seed: i in (0, 2)))
    write_eval(study / "id3", "final", episodes(lambda s, i, seed: True), with_metrics=False)
    write_stage(study / "id1", "stage1", [0.0, 1.0], {"collision": 1})
    write_stage(study / "id2", "stage1", [0.5], {"collision": 2, "stuck": 1}, pool=[
        {"task_id": "t", "scene": "s0", "failure": "collision", "state": "active", "attempts": 0}])
    return study
