"""`run.tensorboard=true`: the scalars of log.jsonl, read back with TensorBoard's own reader."""

from __future__ import annotations

import json

import pytest
import torch

from recoverfly.rl.loop import TrainLoop

pytest.importorskip("tensorboard", reason="tensorboard is in the dev extra: pip install -e .[dev]")
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402


def make_loop(out_dir):
    torch.manual_seed(0)
    module = torch.nn.Linear(3, 1)
    return TrainLoop(module, out_dir, {"policy": [module.weight], "value": [module.bias]},
                     {"policy": 0.1, "value": 0.1}, 0.0, 1.0, 0, 10, 0.1, tensorboard=True)


def scalars(out_dir) -> dict[str, list[tuple[int, float]]]:
    """Every scalar tag under out_dir/tensorboard as [(step, value)], as TensorBoard shows it."""
    acc = EventAccumulator(str(out_dir / "tensorboard"))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def record(i: int) -> dict:
    return {"update": i, "kl_ref": 0.25 * i, "events": {"collision": i, "timeout": 2 * i},
            "replay": {"active": 10 - i}, "flags": {"ok": True}, "complete": True, "preset": "tiny", "scene_mix": {}}


def test_log_records_become_scalars_at_their_line_number(tmp_path):
    loop = make_loop(tmp_path)
    loop.truncate_log(0)
    for i in (1, 2, 3):
        loop.log(record(i))
    assert list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    got = scalars(tmp_path)
    # numbers and a dict's numbers (as key/sub); bools, strings and empty dicts are not scalars
    assert set(got) == {"update", "kl_ref", "events/collision", "events/timeout", "replay/active"}
    assert got["update"] == [(1, 1.0), (2, 2.0), (3, 3.0)]
    assert got["kl_ref"] == [(1, 0.25), (2, 0.5), (3, 0.75)]
    assert got["events/collision"] == [(1, 1.0), (2, 2.0), (3, 3.0)]
    assert got["events/timeout"] == [(1, 2.0), (2, 4.0), (3, 6.0)]
    assert got["replay/active"] == [(1, 9.0), (2, 8.0), (3, 7.0)]
    assert [json.loads(line)["update"] for line in (tmp_path / "log.jsonl").read_text().splitlines()] == [1, 2, 3]


def test_resumed_run_shows_each_step_once_with_the_resumed_values(tmp_path):
    """An interrupted run logged step 3 past its checkpoint (step 2); the resumed run logs step 3
    anew: TensorBoard shows the resumed values, not both (the writer's purge_step)."""
    loop = make_loop(tmp_path)
    loop.truncate_log(0)
    for i in (1, 2, 3):
        loop.log(record(i))
        if i == 2:
            loop.save_state({})
    resumed = make_loop(tmp_path)
    resumed.load_state()
    resumed.log({**record(3), "kl_ref": -1.0})
    got = scalars(tmp_path)
    assert len(list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))) == 2
    assert got["kl_ref"] == [(1, 0.25), (2, 0.5), (3, -1.0)]
    assert got["update"] == [(1, 1.0), (2, 2.0), (3, 3.0)]


def test_run_restarted_afresh_hides_the_old_runs_scalars(tmp_path):
    """A fresh start in the same directory (train_state.pt deleted, or a stale run restarted)
    clears log.jsonl; TensorBoard then shows only the new run, old-only tags included."""
    old = make_loop(tmp_path)
    old.truncate_log(0)
    for i in (1, 2, 3):
        old.log(record(i))
    new = make_loop(tmp_path)
    new.truncate_log(0)
    new.log({"update": 1, "kl_ref": 9.0})
    got = scalars(tmp_path)
    assert got["kl_ref"] == [(1, 9.0)] and got["update"] == [(1, 1.0)]
    assert got.get("events/collision", []) == []  # a tag only the old run wrote


def test_train_stage_writes_the_log_jsonl_scalars(tiny_run, tmp_path):
    from recoverfly.config import load_config
    from recoverfly.rl import log_keys as K
    from recoverfly.rl.trainer import train_stage

    overrides, _ = tiny_run
    cfg = load_config("tiny", [*overrides, "run.tensorboard=true"])
    out = train_stage(cfg, 1, out=tmp_path / "s1", progress=False)
    lines = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert len(lines) == cfg.ppo.rollout_epochs >= 2
    got = scalars(out)
    for key in (K.KL_REF, K.APPROX_KL, K.SUCCESS_RATE, K.MEAN_RETURN, K.FRESH_TASKS, K.LR_POLICY, K.POOL_ACTIVE):
        assert got[key] == [(i, pytest.approx(rec[key], rel=1e-6, abs=1e-12)) for i, rec in enumerate(lines, 1)], key
    for key in (K.EVENTS, K.SCENE_MIX):
        for i, rec in enumerate(lines, 1):
            assert rec[key], key  # non-empty on this run, so the nested tags are really checked
            for sub, value in rec[key].items():
                assert (i, float(value)) in got[f"{key}/{sub}"], (key, sub)
