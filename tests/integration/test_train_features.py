"""RL training features on the real tiny benchmark: stage aliases and the run-dir convention,
`bench train`, the cold-start pool seeding, full fine-tuning, the JSONL health record and the
NaN guard in a real run. All reuse the session's tiny dataset and initial policy."""

from __future__ import annotations

import json
import math
import re
import shutil
from collections import Counter
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from recoverfly.cli import app
from recoverfly.rl import log_keys as K
from recoverfly.rl.loop import TrainingDiverged
from recoverfly.rl.trainer import train_stage
from test_trainer import cfg_with, log_lines, strip_timing

HEALTH_KEYS = {K.APPROX_KL, K.CLIP_FRAC, K.RATIO_MIN, K.RATIO_MAX, K.KL_REF, K.ENTROPY, K.EXPLAINED_VARIANCE,
               K.VALUE_LOSS, K.GRAD_NORM, K.LR_POLICY, K.LR_VALUE}
runner = CliRunner()


def sets(overrides) -> list[str]:
    return [a for o in overrides for a in ("--set", o)]


def weights(policy_dir: Path) -> dict[str, torch.Tensor]:
    """Every tensor of a policy directory (the LM, the vision encoder, the value head) under
    VlaPolicy's state_dict names."""
    from safetensors.torch import load_file

    return {f"{attr}.{k}": v for attr, name in (("backbone", "model"), ("vision", "vision"), ("value_head", "value_head"))
            for k, v in load_file(str(Path(policy_dir) / f"{name}.safetensors")).items()}


# -- a. train-stage1 / train-stage2 ----------------------------------------------------

def test_stage_aliases_equal_train_stage_and_follow_the_run_dir(tiny_run, tmp_path):
    """`train-stage1`/`train-stage2` without paths: RUN/init -> RUN/stage1 -> RUN/stage2, with
    the same logs, pool and weights as `train --stage 1|2` in another run directory."""
    overrides, cfg = tiny_run
    common = [o for o in overrides if not o.startswith("run.dir=")] + [f"data.dir={cfg.data_dir}",
                                                                       "ppo.rollout_epochs=1"]
    runs = {}
    for name, commands in {"alias": (["train-stage1"], ["train-stage2"]),
                           "train": (["train", "--stage", "1"], ["train", "--stage", "2"])}.items():
        run_dir = tmp_path / name
        shutil.copytree(cfg.run_dir / "init", run_dir / "init")  # only init/: the session's run stays as it is
        for stage, command in enumerate(commands, 1):
            res = runner.invoke(app, [*command, "-c", "tiny", *sets([f"run.dir={run_dir}", *common])])
            assert res.exit_code == 0, res.output
            assert f"stage {stage} policy: {run_dir / f'stage{stage}'}" in res.stdout
        runs[name] = run_dir
    alias = runs["alias"]
    meta1 = json.loads((alias / "stage1" / "train_meta.json").read_text())
    meta2 = json.loads((alias / "stage2" / "train_meta.json").read_text())
    assert (meta1["stage"], meta2["stage"]) == (1, 2)
    assert meta1["init"] == str((alias / "init" / "policy").resolve())  # stage 1 read RUN/init
    assert meta2["init"] == str((alias / "stage1" / "policy").resolve())  # stage 2 read RUN/stage1
    for stage in ("stage1", "stage2"):
        a, b = alias / stage, runs["train"] / stage
        assert [r[K.STAGE] for r in log_lines(a)] == [int(stage[-1])]
        assert strip_timing(log_lines(a)) == strip_timing(log_lines(b))
        assert (a / "replay_pool.json").read_bytes() == (b / "replay_pool.json").read_bytes()
        wa, wb = weights(a / "policy"), weights(b / "policy")
        assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    # the stage-2 pool carried stage 1's entries over (it read RUN/stage1, not a fresh pool)
    carried = {e["task_id"] for e in json.loads((alias / "stage1" / "replay_pool.json").read_text())["entries"]}
    assert carried and carried <= {e["task_id"] for e in
                                   json.loads((alias / "stage2" / "replay_pool.json").read_text())["entries"]}


# -- b. bench train --------------------------------------------------------------------

def test_bench_train_prints_speeds_and_time_shares(tiny_run):
    overrides, _ = tiny_run
    res = runner.invoke(app, ["bench", "train", "-c", "tiny", *sets(overrides)])
    assert res.exit_code == 0, res.output
    out = res.stdout
    steps = re.search(r"^rollout\s+(\d+) env steps/s \((\d+) envs", out, re.M)
    tokens = re.search(r"^PPO update\s+(\d+) action tokens/s", out, re.M)
    shares = re.search(r"^time shares\s+env (\d+)%\s+policy inference (\d+)%\s+update (\d+)%\s+other (\d+)%", out, re.M)
    assert steps and tokens and shares, out
    assert int(steps.group(1)) > 0 and int(steps.group(2)) == 2 and int(tokens.group(1)) > 0
    env, policy, update, other = (int(g) for g in shares.groups())
    assert env > 0 and policy > 0 and update > 0
    assert abs(env + policy + update + other - 100) <= 2  # four shares, each rounded to 1%
    from recoverfly.config import load_config
    from recoverfly.data.prepare import load_dataset

    train = load_dataset(load_config("tiny", overrides)).split("train")
    drawn = re.search(r"^tasks\s+(\d+) train tasks in (\d+) scene", out, re.M)
    assert drawn and (int(drawn.group(1)), int(drawn.group(2))) == (len(train), len({ep.scene for ep in train})), out
    assert int(drawn.group(2)) > 1  # the slots move between scenes, as a stage's do


def test_bench_train_starts_from_a_policy_checkpoint_as_train_init_does(tiny_run, tmp_path):
    from recoverfly.config import load_config

    overrides, _ = tiny_run
    init = load_config("tiny", overrides).run_dir / "init" / "policy"
    res = runner.invoke(app, ["bench", "train", "-c", "tiny", "--tasks", "first", "--policy", str(init),
                              *sets(overrides)])
    assert res.exit_code == 0, res.output
    assert re.search(r"^rollout\s+\d+ env steps/s", res.stdout, re.M), res.stdout
    missing = runner.invoke(app, ["bench", "train", "-c", "tiny", "--policy", str(tmp_path / "none"), *sets(overrides)])
    assert missing.exit_code == 2 and "Traceback" not in missing.output
    assert str(tmp_path / "none") in missing.output and len(missing.output.strip().splitlines()) == 1


def test_bench_train_refuses_an_unknown_task_draw_in_one_line():
    res = runner.invoke(app, ["bench", "train", "-c", "tiny", "--tasks", "some"])
    assert res.exit_code == 2
    assert "--tasks 'some': expected one of all, first" in res.output and "Traceback" not in res.output


def test_time_shares_split_the_epoch_wall_time():
    """A rollout of 6 s (env 2 s, policy 3 s, 1 s the collector's own) and an update of 4 s."""
    from recoverfly.bench import time_shares

    assert time_shares(2.0, 3.0, 6.0, 4.0) == pytest.approx(
        {"share_env": 0.2, "share_policy_inference": 0.3, "share_update": 0.4, "share_other": 0.1})
    assert time_shares(2.0, 3.0, 4.5, 4.0)["share_other"] == 0.0  # timer overlap never goes negative


# -- c + e. one stage-1 run watched from inside ----------------------------------------

@pytest.fixture(scope="module")
def watched_stage1(tiny_run, tmp_path_factory):
    """Stage 1 (2 epochs, 4 seeding episodes) with the pool updates recorded: for each call of
    update_pool, whether it came from the cold-start seeding, its outcomes and the pool after."""
    import recoverfly.rl.trainer as trainer

    calls, seeding = [], {"on": False}
    real_update, real_seed = trainer.update_pool, trainer._seed_pool

    def update_pool(pool, outcomes):
        outcomes = list(outcomes)
        real_update(pool, outcomes)
        calls.append({"seeding": seeding["on"], "outcomes": outcomes, "pool": pool.to_json()})

    def seed_pool(*args, **kwargs):
        seeding["on"] = True
        try:
            return real_seed(*args, **kwargs)
        finally:
            seeding["on"] = False

    cfg = cfg_with(tiny_run, "replay.seed_episodes=4")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(trainer, "update_pool", update_pool)
        mp.setattr(trainer, "_seed_pool", seed_pool)
        out = train_stage(cfg, 1, out=tmp_path_factory.mktemp("watched") / "s1", progress=False)
    return cfg, out, calls


def test_cold_start_seeds_the_pool_outside_the_fresh_task_budget(watched_stage1):
    cfg, out, calls = watched_stage1
    lines = log_lines(out)
    assert [c["seeding"] for c in calls] == [True] + [False] * len(lines)  # seeding first, then one per epoch
    seed = calls[0]
    assert len(seed["outcomes"]) == cfg.replay.seed_episodes and not any(o.replay for o in seed["outcomes"])
    failed = [o for o in seed["outcomes"] if not o.success]
    assert failed, "the initial tiny policy fails its seeding tasks, so the pool is seeded"
    # the seeded pool is exactly the initial policy's failures, with their failure types
    assert [(e["task_id"], e["failure"], e["state"], e["attempts"]) for e in seed["pool"]["entries"]] == \
        [(o.task_id, o.termination, "active", 0) for o in failed]
    # epoch 1 replays come from the seeded pool: the cold start works before any training failure
    epoch1 = calls[1]["outcomes"]
    replayed = [o.task_id for o in epoch1 if o.replay]
    assert replayed and set(replayed) <= {o.task_id for o in failed}
    # the seeding episodes are not part of the fresh-task budget: fresh_tasks counts epochs only
    fresh = 0
    for rec, call in zip(lines, calls[1:]):
        fresh += sum(not o.replay for o in call["outcomes"])
        assert rec[K.FRESH_TASKS] == fresh
        assert rec[K.REPLAYED_TASKS] == sum(o.replay for c in calls[1:rec[K.UPDATE] + 1] for o in c["outcomes"])
        assert rec[K.BUDGET_SHARE] == pytest.approx((rec[K.FRESH_TASKS] + rec[K.REPLAYED_TASKS]) /
                                                    sum(1 for _ in (cfg.data_dir / "train.jsonl").open()))
    # the final pool still holds every seeded task (entries are never removed, only change state)
    final = {e["task_id"]: e for e in json.loads((out / "replay_pool.json").read_text())["entries"]}
    assert {o.task_id for o in failed} <= set(final)


def test_every_log_record_has_the_health_metrics(watched_stage1):
    cfg, out, calls = watched_stage1
    lines = log_lines(out)
    assert len(lines) == cfg.ppo.rollout_epochs
    for rec, call in zip(lines, calls[1:]):
        outcomes = call["outcomes"]
        missing = HEALTH_KEYS - set(rec)
        assert not missing, missing
        assert all(isinstance(rec[k], float) and math.isfinite(rec[k]) for k in HEALTH_KEYS)
        assert rec[K.APPROX_KL] >= -1e-6 and 0.0 <= rec[K.CLIP_FRAC] <= 1.0  # k3 >= 0
        assert rec[K.RATIO_MIN] <= 1 + 1e-5 and rec[K.RATIO_MAX] >= 1 - 1e-5  # each update starts at ratio 1
        assert rec[K.ENTROPY] > 0 and rec[K.VALUE_LOSS] >= 0 and rec[K.GRAD_NORM] > 0
        assert 0 < rec[K.LR_POLICY] <= cfg.ppo.policy_lr and 0 < rec[K.LR_VALUE] <= cfg.ppo.value_lr
        # returns, success rate, events, pool states and scene mix are those of this epoch's episodes
        assert rec[K.EPISODES] == len(outcomes) > 0
        assert rec[K.MEAN_RETURN] == pytest.approx(sum(o.ret for o in outcomes) / len(outcomes))
        assert rec[K.SUCCESS_RATE] == pytest.approx(sum(o.success for o in outcomes) / len(outcomes))
        assert rec[K.EVENTS] == dict(Counter(o.termination for o in outcomes))
        assert rec[K.SCENE_MIX] == dict(Counter(o.scene for o in outcomes))
        states = [e["state"] for e in call["pool"]["entries"]]  # the pool after this epoch's update
        assert K.pool_counts(rec) == {s: states.count(s) for s in ("active", "solved", "dropped")}


# -- d. ppo.finetune=full --------------------------------------------------------------

def test_full_finetune_trains_every_weight_against_a_frozen_copy(tiny_run, tmp_path):
    from recoverfly.policy.checkpoint import load_policy

    _, base_cfg = tiny_run
    init = weights(base_cfg.run_dir / "init" / "policy")
    still = train_stage(cfg_with(tiny_run, "ppo.finetune=full", "ppo.policy_lr=0", "ppo.value_lr=0",
                                 "ppo.rollout_epochs=1"), 1, out=tmp_path / "lr0", progress=False)
    (rec,) = log_lines(still)
    assert abs(rec[K.KL_REF]) < 1e-7 and abs(rec[K.RATIO_MIN] - 1) < 1e-5 and abs(rec[K.RATIO_MAX] - 1) < 1e-5
    cfg = cfg_with(tiny_run, "ppo.finetune=full", "ppo.policy_lr=0.01", "ppo.warmup_steps=0")
    out = train_stage(cfg, 1, out=tmp_path / "full", progress=False)
    lines = log_lines(out)
    # the reference stays the initial policy while the policy moves (a live reference would give 0)
    assert lines[-1][K.KL_REF] > 1e-4
    trained = weights(out / "policy")
    assert trained.keys() == init.keys()
    unchanged = [k for k in init if torch.equal(init[k], trained[k])]
    assert not unchanged, unchanged  # backbone, embeddings, vision and value head all trained
    policy = load_policy(out / "policy", cfg)
    assert not policy.has_adapter
    loaded = policy.state_dict()
    assert all(torch.equal(loaded[k], trained[k]) for k in trained)


# -- f. NaN in a real run --------------------------------------------------------------

def test_nan_loss_keeps_the_last_checkpoint_and_the_cli_says_so_in_one_line(tiny_run, tmp_path, monkeypatch):
    import recoverfly.rl.losses as losses

    overrides, _ = tiny_run
    cfg = cfg_with(tiny_run)
    out = tmp_path / "s1"
    train_stage(cfg, 1, out=out, progress=False, stop_after=1)
    state, log = (out / "train_state.pt").read_bytes(), (out / "log.jsonl").read_bytes()
    real_value_loss = losses.clipped_value_loss
    monkeypatch.setattr(losses, "clipped_value_loss", lambda *a, **k: real_value_loss(*a, **k) * float("nan"))

    with pytest.raises(TrainingDiverged, match=r"loss became nan; stopped before the update, last checkpoint kept"):
        train_stage(cfg, 1, out=out, progress=False, resume=True)
    assert (out / "train_state.pt").read_bytes() == state and (out / "log.jsonl").read_bytes() == log
    assert not (out / "policy").exists()

    res = runner.invoke(app, ["train", "--stage", "1", "-c", "tiny", *sets(overrides), "--out", str(out), "--resume"])
    assert res.exit_code == 2
    errors = [line for line in res.stderr.strip().splitlines() if line.startswith("error")]  # besides the run's size
    assert errors == ["error: loss became nan; stopped before the update, last checkpoint kept"]
    assert "Traceback" not in res.stderr
    assert "Traceback" not in res.output
    assert (out / "train_state.pt").read_bytes() == state

    monkeypatch.undo()  # the kept checkpoint resumes and completes the stage
    train_stage(cfg, 1, out=out, progress=False, resume=True)
    lines = log_lines(out)
    assert len(lines) == cfg.ppo.rollout_epochs and lines[0] == json.loads(log)
    assert (out / "policy").is_dir()


# -- g. the last layer at the rows read --------------------------------------------------

def test_read_rows_train_a_stage_a_seed_fixes_from_an_init_made_with_every_row(tiny_run, tmp_path):
    """`policy.last_layer_rows: read` trains an RL stage from the session's initial policy (BC
    computed every row): the same seed gives the same weights and log, and the first update is
    the one of every row, up to rounding (tiny's one layer is the last one; two layers:
    tests/policy/test_read_rows.py)."""
    runs = {name: train_stage(cfg_with(tiny_run, "ppo.rollout_epochs=1", *extra), 1,
                              out=tmp_path / name, progress=False)
            for name, extra in {"read": ["policy.last_layer_rows=read"], "again": ["policy.last_layer_rows=read"],
                                "all": []}.items()}
    read, again, full = (weights(runs[n] / "policy") for n in ("read", "again", "all"))
    assert all(torch.equal(read[k], again[k]) for k in read)
    assert strip_timing(log_lines(runs["read"])) == strip_timing(log_lines(runs["again"]))
    (first_read,), (first_all,) = log_lines(runs["read"])[:1], log_lines(runs["all"])[:1]
    for key in (K.LOSS, K.VALUE_LOSS, K.KL_REF):
        assert first_read[key] == pytest.approx(first_all[key], rel=1e-3, abs=1e-6), key
