"""A diverging update (non-finite or exploded weights, a NaN sampling distribution) stops the
stage with exit 2 before anything of that epoch is saved; the last good checkpoint stays."""

from __future__ import annotations

import pytest
import torch
from typer.testing import CliRunner

from recoverfly.cli import app
from recoverfly.errors import UserError
from recoverfly.rl import ppo, trainer
from recoverfly.rl.trainer import train_stage

from test_trainer import cfg_with, log_lines


def test_policy_lr_1e30_exits_2_and_saves_nothing(tiny_run, tmp_path):
    overrides, _ = tiny_run
    out = tmp_path / "s1"
    args = ["train", "--stage", "1", "-c", "tiny", *[a for o in overrides for a in ("--set", o)],
            "--set", "ppo.policy_lr=1e30", "--set", "ppo.warmup_steps=0", "--out", str(out)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2, res.output
    errors = [line for line in res.stderr.splitlines() if line.startswith("error")]
    assert len(errors) == 1 and ("last good checkpoint is kept" in errors[0] or "last checkpoint kept" in errors[0])
    assert "Traceback" not in res.output
    assert not (out / "checkpoint").exists() and not (out / "train_state.pt").exists() and not (out / "policy").exists()


def _break(kind):
    def broken(policy, *args, **kwargs):
        metrics = real(policy, *args, **kwargs)
        calls.append(1)
        if len(calls) == 2:  # the second epoch's update goes wrong
            p = next(p for p in policy.parameters() if p.requires_grad)
            with torch.no_grad():
                if kind == "nan":
                    p.view(-1)[0] = float("nan")
                else:
                    p.mul_(1e12)
        return metrics

    real, calls = ppo.ppo_update, []
    return broken


@pytest.mark.parametrize("kind", ["nan", "explode"])
def test_a_good_checkpoint_stays_when_a_later_update_diverges(tiny_run, tmp_path, monkeypatch, kind):
    cfg = cfg_with(tiny_run, "ppo.policy_lr=0.01")
    out = tmp_path / "s1"
    saved = {}
    broken = _break(kind)

    def snapshot_then_break(policy, *args, **kwargs):
        if (out / "train_state.pt").is_file():  # epoch 1 is saved: remember it as it is
            saved.update({p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()})
        return broken(policy, *args, **kwargs)

    monkeypatch.setattr(ppo, "ppo_update", snapshot_then_break)
    if hasattr(trainer, "ppo_update"):
        monkeypatch.setattr(trainer, "ppo_update", snapshot_then_break)
    with pytest.raises(UserError, match="non-finite|exploded"):
        train_stage(cfg, 1, out=out, progress=False)
    assert saved and (out / "checkpoint").is_dir() and not (out / "policy").exists()
    now = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert now == saved  # nothing of the diverged epoch was written: checkpoint/, train_state.pt, log
    monkeypatch.undo()
    train_stage(cfg, 1, out=out, progress=False, resume=True)  # the good state resumes
    assert len(log_lines(out)) == cfg.ppo.rollout_epochs and (out / "policy").is_dir()
