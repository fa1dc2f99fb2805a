"""`recoverfly critic`: the value head's fit on a split's tasks, each played once as in training."""

import json
import math

from typer.testing import CliRunner

from recoverfly.cli import app
from recoverfly.data.prepare import load_dataset
from recoverfly.rl.critic_fit import critic_fit

runner = CliRunner()


def test_every_task_once_and_the_same_figures_again(tiny_run):
    overrides, cfg = tiny_run
    n = min(3, len(load_dataset(cfg).split("val")))
    fit = critic_fit(cfg, cfg.run_dir / "init", "val", max_episodes=n)
    assert fit["episodes"] == n and fit["transitions"] >= n
    for key in ("explained_variance", "explained_variance_discounted"):
        assert math.isnan(fit[key]) or fit[key] <= 1.0
    assert critic_fit(cfg, cfg.run_dir / "init", "val", max_episodes=n) == fit  # a seed fixes it
    other = critic_fit(cfg, cfg.run_dir / "init", "seen", max_episodes=2)
    assert other["split"] == "seen" and other["episodes"] == 2


def test_cli_json_and_a_bad_split_in_one_line(tiny_run):
    overrides, cfg = tiny_run
    sets = [a for o in overrides for a in ("--set", o)]
    res = runner.invoke(app, ["critic", "-c", "tiny", *sets, "--policy", str(cfg.run_dir / "init"),
                              "--max-episodes", "1", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["episodes"] == 1
    res = runner.invoke(app, ["critic", "-c", "tiny", *sets, "--policy", str(cfg.run_dir / "init"), "--split", "train"])
    assert res.exit_code == 2 and "--split 'train'" in res.output and "Traceback" not in res.output
