"""A real package: a wheel with its presets, --version, python -m, choices in --help, the resolved
config.yaml in every output directory, directories with the user's umask, progress on stderr."""

from __future__ import annotations

import io
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from rich.console import Console
from typer.testing import CliRunner

import recoverfly
from recoverfly import progress
from recoverfly.cli import app
from recoverfly.config import load_config

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()


def test_wheel_install_has_presets_and_runs_the_cli():
    """.ci/wheel_check: build the wheel, install it alone into a fresh venv, run `config show -c tiny`
    from outside the tree (CI also runs the tiny pipeline from it: `.ci/wheel_check --pipeline`)."""
    res = subprocess.run([str(REPO / ".ci" / "wheel_check")], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"recoverfly {recoverfly.__version__}" in res.stdout and "wheel check passed" in res.stdout


def test_version_and_python_m():
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.stdout.strip() == f"recoverfly {recoverfly.__version__}"
    res = subprocess.run([sys.executable, "-m", "recoverfly", "config", "show", "-c", "tiny"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and yaml.safe_load(res.stdout)["preset"] == "tiny"


@pytest.mark.parametrize("command, choices", [
    (["evaluate"], ["seen|unseen-map", "expert|random|fixed|DIR", "default|earlier_semantics|paper", "tiny|PATH]"]),
    (["train"], ["[1|2]"]),
    (["study"], ["ablations|ppo|sampling|val_lora_layers|val_passes|val_select|val_sweep"]),
    (["report"], ["main|ablations|sampling|replay|ppo|sweep|all"]),
])
def test_help_lists_the_choices(command, choices):
    res = runner.invoke(app, [*command, "--help"], env={"COLUMNS": "250", "TERMINAL_WIDTH": "250"})
    assert res.exit_code == 0
    for choice in choices:
        assert choice in res.stdout, (choice, res.stdout)


def test_every_output_directory_has_its_resolved_config(tiny_run):
    overrides, cfg = tiny_run
    for d in (cfg.data_dir, cfg.run_dir / "init"):
        assert yaml.safe_load((d / "config.yaml").read_text()) == cfg.to_dict()


def test_saved_config_reruns_the_same_config(tmp_path):
    cfg = load_config("tiny", ["ppo.clip=0.15"])
    again = load_config(str(cfg.save(tmp_path)))
    assert again.to_dict() == cfg.to_dict()


def test_checkpoint_directories_follow_the_umask(tiny_run, tmp_path):
    from recoverfly.policy.checkpoint import load_policy, save_policy

    _, cfg = tiny_run
    policy = load_policy(cfg.run_dir / "init" / "policy", cfg)
    old = os.umask(0o022)
    try:
        out = save_policy(policy, tmp_path / "ckpt")
    finally:
        os.umask(old)
    assert stat.S_IMODE(out.stat().st_mode) == 0o755  # mkdtemp alone gives 0700


def test_progress_is_on_stderr_and_keeps_its_label_at_80_columns(monkeypatch):
    assert progress.stderr_console().stderr
    quiet = io.StringIO()
    monkeypatch.setattr(progress, "stderr_console", lambda: Console(file=quiet, width=80, force_terminal=False))
    with progress.Bars() as bars:  # not a terminal (a log, a pipe): no bar frames at all
        bars.advance(bars.add("stage 1", 8), info="SR 12%")
    assert quiet.getvalue() == ""
    buf = io.StringIO()
    monkeypatch.setattr(progress, "stderr_console", lambda: Console(file=buf, width=80, force_terminal=True,
                                                                    color_system=None))
    with progress.Bars() as bars:
        bars.add("render demonstrations", 8)
        task = bars.add("stage 1", 8)
        bars.advance(task, info="SR 12%  return +0.12  kl_ref 0.0012  pool {'active': 3, 'retired': 1, 'solved': 4}")
    lines = [line.split("\r")[-1] for line in buf.getvalue().splitlines() if "stage 1" in line]
    lines = [line[line.index("stage 1"):] for line in lines if "stage 1" in line]
    last = lines[-1]  # the final frame
    assert len(last) <= 80 and last.startswith("stage 1 ") and "1/8" in last and last.rstrip().endswith("-:--:--")
    assert "…" in last  # the info was cut, not the label
