"""The README's Python API example runs as written (its paths pointed at a test run)."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_python_api_example_runs(tiny_run, tmp_path, monkeypatch, capsys):
    _, cfg = tiny_run
    text = README.read_text()
    code = re.search(r"<!-- python-api -->\n```python\n(.*?)```", text, re.S).group(1)
    assert 'recoverfly.load_policy("runs/tiny/stage2")' in code
    # the test run has no stage 2: its init policy flies instead; no dataset in the working
    # directory, so the env takes the synthetic city
    code = code.replace('"runs/tiny/stage2"', repr(str(cfg.run_dir / "init")))
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    event, success, distance, positions = capsys.readouterr().out.split()
    assert scope["done"] and int(positions) == len(scope["frames"]) >= 2
    assert scope["frames"][0].shape == (256, 512, 3)
