"""The lazy-import rule (docs/ARCHITECTURE.md): `--help` and the torch-free commands never
load torch or transformers, and the layers import downwards only."""

import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "recoverfly"
LEVEL = {"config": 0, "sim": 1, "data": 2, "policy": 3, "rl": 4, "eval": 5, "report": 6}  # the sim plays records, the data layer writes them
TOP = {"cli", "pipeline", "experiments", "jobs", "bench"}  # above every layer


def test_torch_free_commands_import_no_torch():
    code = ("import sys; import recoverfly.cli, recoverfly.pipeline, recoverfly.bench, recoverfly.eval.evaluate, "
            "recoverfly.data.prepare, recoverfly.report.build, recoverfly.sim.bench; "
            "print(sorted(m for m in ('torch', 'transformers', 'peft') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_layers_import_downwards():
    upward = []
    for path in PACKAGE.rglob("*.py"):
        layer = path.relative_to(PACKAGE).parts[0]
        if layer not in LEVEL:
            continue  # cli, pipeline, bench sit on top; errors, io, progress below everything
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("recoverfly."):
                target = node.module.split(".")[1]
                if target in TOP or (target in LEVEL and LEVEL[target] > LEVEL[layer]):
                    upward.append(f"{path.relative_to(PACKAGE)} imports {node.module}")
    assert upward == []
