"""The README's first command runs the `quickstart` preset, and `.ci/quickstart_check` (CI runs
it after the wheel check: the pipeline itself takes minutes) fails a run whose policies are not
clearly above random on test-seen or whose RL stages changed nothing."""

from __future__ import annotations

import json
import shlex
import subprocess
from pathlib import Path

import pytest

from recoverfly.config import load_config
from recoverfly.eval.metrics import aggregate
from recoverfly.report.build import report

REPO = Path(__file__).resolve().parents[1]
CHECK = REPO / ".ci" / "quickstart_check"


def test_readme_first_command_is_the_quickstart_preset_and_ci_checks_it():
    res = subprocess.run([str(CHECK), "--command"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    args = shlex.split(res.stdout)
    assert args[:2] == ["recoverfly", "pipeline"] and args[args.index("-c") + 1] == "quickstart"
    cfg = load_config("quickstart")
    default = load_config("default")
    assert cfg.preset == "quickstart" and cfg.run_dir == Path("runs/quickstart")
    # smaller than default where the time goes: demonstrations, images, evaluation
    assert cfg.bc.max_episodes < 791 and cfg.sim.image_size < default.sim.image_size
    assert len(cfg.eval.seeds) == 1 and cfg.data.test_seen * cfg.data.scale >= 40
    ci = (REPO / ".ci" / "run").read_text()
    assert ci.index(".ci/wheel_check") < ci.index(".ci/quickstart_check")


def _results(split_tasks: dict[str, int], succeeds) -> list[dict]:
    """One evaluation seed's episode results; succeeds(split, i) -> bool."""
    out = []
    for split, n in split_tasks.items():
        for i in range(n):
            ok = succeeds(split, i)
            out.append({"episode_id": f"{split}-{i}", "split": split, "scene": f"s{i % 3}",
                        "difficulty": "easy" if i % 2 else "hard", "seed": 1, "success": ok,
                        "oracle_success": ok, "ne": 5.0 if ok else 90.0 + i, "path_length": 150.0,
                        "gt_length": 170.0, "steps": 40, "termination": "success" if ok else "collision"})
    return out


def _run(root: Path, init_sr_every: int | None, final_sr_every: int | None, seen: int = 48,
         optimizer_steps: int = 8) -> Path:
    """A run directory as the pipeline leaves it, with the chosen success patterns on test-seen
    (every k-th task succeeds; None: none) and a report built from it."""
    run = root / "run"
    tasks = {"test-seen": seen, "test-unseen-map": 8, "test-unseen-object": 8}
    patterns = {"expert": lambda s, i: True, "random": lambda s, i: False, "fixed": lambda s, i: False,
                "init": lambda s, i: init_sr_every is not None and i % init_sr_every == 0,
                "final": lambda s, i: final_sr_every is not None and i % final_sr_every == 0}
    for name, pattern in patterns.items():
        d = run / "eval" / name
        d.mkdir(parents=True)
        results = _results(tasks, pattern)
        (d / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in results))
        (d / "metrics.json").write_text(json.dumps(aggregate(results)))
    for stage in ("stage1", "stage2"):
        (run / stage / "policy").mkdir(parents=True)
        (run / stage / "log.jsonl").write_text(json.dumps({"train/optimizer_steps": optimizer_steps}) + "\n")
    report("main", [run], run / "report")
    return run


def _check(run: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(CHECK), "--check", str(run)], capture_output=True, text=True, timeout=120)


def test_check_passes_policies_clearly_above_random_that_rl_changed(tmp_path):
    res = _check(_run(tmp_path, init_sr_every=4, final_sr_every=3))  # 25% and 33% of 48 tasks
    assert res.returncode == 0, res.stdout + res.stderr
    assert "quickstart check passed" in res.stdout


@pytest.mark.parametrize("init_every, final_every, seen, steps, why", [
    (None, None, 48, 8, "init: test-seen SR's lower 95% bound 0.00 is not 5.0 pp above random's upper bound 0.00"),
    (16, 3, 48, 8, "init: test-seen SR's lower 95% bound"),           # 3 of 48 tasks: not clearly above
    (4, 4, 48, 8, "RL changed nothing"),
    (4, 3, 24, 8, "init: 24 test-seen tasks, fewer than 40"),
    (4, 3, 48, 0, "stage1: its log.jsonl records no policy update"),
])
def test_check_fails_a_run_that_does_not_show_the_method(tmp_path, init_every, final_every, seen, steps, why):
    res = _check(_run(tmp_path, init_every, final_every, seen, steps))
    assert res.returncode != 0 and why in res.stderr, res.stdout + res.stderr
