"""Every bad input gives exit code 2 and one line naming the file (or key) and the problem.

Damaged checkpoints, damaged inputs, output paths (a file in the way, a full or read-only disk),
config values that a library would only reject mid-run, values that make no sense, --resume with
nothing to resume, misleading messages, and unknown CLI options on every command.
"""

from __future__ import annotations

import errno
import json
import shutil

import pytest
import torch
from safetensors.torch import load_file, save_file
from typer.testing import CliRunner

from recoverfly.cli import app

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def sets(overrides):
    return [a for o in overrides for a in ("--set", o)]


def assert_one_line(res, *needles):
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output
    lines = [line for line in res.stderr.strip().splitlines() if line.startswith("error")]  # not progress bars
    assert len(lines) == 1 and res.stderr.strip().splitlines()[-1] == lines[0], res.stderr
    for needle in needles:
        assert str(needle) in lines[0], (needle, lines[0])


# -- damaged checkpoints -------------------------------------------------------------------------

def _random_bytes(d):
    (d / "model.safetensors").write_bytes(bytes(range(256)) * 64)


def _truncated(d):
    data = (d / "model.safetensors").read_bytes()
    (d / "model.safetensors").write_bytes(data[: len(data) // 2])


def _other_architecture(d):
    state = load_file(str(d / "model.safetensors"))
    name = next(k for k, v in state.items() if v.dim() == 2)
    state[name] = torch.zeros(state[name].shape[0] + 1, state[name].shape[1])
    save_file(state, str(d / "model.safetensors"))


def _policy_json_without_key(d):
    meta = json.loads((d / "policy.json").read_text())
    del meta["policy"]
    (d / "policy.json").write_text(json.dumps(meta))


TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json")  # the HF-native layout: beside the weights


def _empty_tokenizer(d):
    for name in TOKENIZER_FILES:
        (d / name).write_text("{}")


def _damaged_tokenizer(d):
    for name in TOKENIZER_FILES:
        (d / name).write_bytes(b"\x00garbage{")


DAMAGES = {
    "random-bytes weights": (_random_bytes, "model.safetensors"),
    "truncated weights": (_truncated, "model.safetensors"),
    "another architecture": (_other_architecture, "model.safetensors"),
    "policy.json missing a key": (_policy_json_without_key, "policy.json"),
    "empty tokenizer": (_empty_tokenizer, "tokenizer"),
    "damaged tokenizer": (_damaged_tokenizer, "tokenizer"),
}


@pytest.mark.parametrize("damage", list(DAMAGES))
@pytest.mark.parametrize("role", ["--policy", "--init"])
def test_a_damaged_checkpoint_is_one_line(tiny_run, tmp_path, damage, role):
    overrides, cfg = tiny_run
    bad = tmp_path / "bad"
    shutil.copytree(cfg.run_dir / "init" / "policy", bad)
    fn, named = DAMAGES[damage]
    fn(bad)
    if role == "--policy":
        res = run("evaluate", "-c", "tiny", *sets(overrides), "--policy", bad, "--split", "seen",
                  "--out", tmp_path / "eval")
    else:
        res = run("train", "--stage", 1, "-c", "tiny", *sets(overrides), "--init", bad, "--out", tmp_path / "s1")
    assert_one_line(res, bad / named if named != "tokenizer" else bad, named)


# -- damaged inputs ------------------------------------------------------------------------------

def test_non_utf8_yaml_is_one_line(tmp_path):
    path = tmp_path / "cfg.yaml"
    path.write_bytes(b"base: tiny\nrun:\n  seed: \xff\xfe\n")
    assert_one_line(run("config", "show", "-c", path), path, "not UTF-8")


def test_a_config_whose_base_is_itself_is_one_line(tmp_path):
    path = tmp_path / "loop.yaml"
    path.write_text("base: loop.yaml\n")
    assert_one_line(run("config", "show", "-c", path), path, "refers back to itself")


@pytest.mark.parametrize("name, content, message", [
    ("eval_meta.json", b"{not json", "damaged"),
    ("eval_meta.json", b"\xff\xfe", "damaged"),
    ("episodes.jsonl", b"\xff\xfe\n{}\n", "line 1"),
])
def test_a_damaged_file_in_an_eval_directory_is_one_line(tiny_run, tmp_path, name, content, message):
    overrides, cfg = tiny_run
    out = tmp_path / "eval"
    out.mkdir()
    (out / name).write_bytes(content)
    res = run("evaluate", "-c", "tiny", *sets(overrides), "--policy", "expert", "--split", "seen", "--out", out)
    assert_one_line(res, out / name, message)


def test_a_damaged_metrics_json_is_rebuilt_from_the_episodes(tiny_run, tmp_path):
    """metrics.json is derived from episodes.jsonl: a damaged one is recomputed, not trusted."""
    overrides, cfg = tiny_run
    out = tmp_path / "eval"
    args = ("evaluate", "-c", "tiny", *sets(overrides), "--policy", "expert", "--split", "seen", "--out", out, "--json")
    good = run(*args)
    assert good.exit_code == 0
    (out / "metrics.json").write_bytes(b"\xff{")
    again = run(*args)
    assert again.exit_code == 0 and again.stdout == good.stdout
    assert json.loads((out / "metrics.json").read_text()) == json.loads(good.stdout)


# -- output paths --------------------------------------------------------------------------------

@pytest.mark.parametrize("command", ["evaluate", "pretrain", "train", "report", "prepare-data"])
def test_out_that_is_a_regular_file_is_one_line(tiny_run, tmp_path, command):
    overrides, cfg = tiny_run
    out = tmp_path / "a-file"
    out.write_text("keep me")
    args = {"evaluate": ["evaluate", "--policy", "expert"], "pretrain": ["pretrain"], "train": ["train", "--stage", 1],
            "report": ["report", "main", cfg.run_dir], "prepare-data": ["prepare-data"]}[command]
    res = run(*args, "-c", "tiny", *sets(overrides), "--out", out)
    assert_one_line(res, out, "file")
    assert out.read_text() == "keep me"


class _FailingFile:
    """A file whose writes fail as a full (or read-only) disk makes them fail."""

    def __init__(self, fh, code):
        self.fh, self.code = fh, code

    def write(self, data):
        raise OSError(self.code, errno.errorcode[self.code] and __import__("os").strerror(self.code))

    def __getattr__(self, name):
        return getattr(self.fh, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.fh.close()


@pytest.mark.parametrize("code, message", [(errno.ENOSPC, "free"), (errno.EROFS, "Read-only file system")])
def test_a_full_or_read_only_disk_is_one_line_and_leaves_no_partial_file(tiny_run, tmp_path, monkeypatch, code,
                                                                           message):
    import recoverfly.io as rio

    overrides, cfg = tiny_run
    real = rio.os.fdopen
    monkeypatch.setattr(rio.os, "fdopen", lambda fd, *a, **k: _FailingFile(real(fd, *a, **k), code))
    out = tmp_path / "eval"
    res = run("evaluate", "-c", "tiny", *sets(overrides), "--policy", "expert", "--split", "seen", "--out", out)
    assert_one_line(res, out / "config.yaml", message)  # the first file evaluate writes
    assert not [p.name for p in out.iterdir()]  # the temporary file is gone


def test_a_full_disk_while_appending_episodes_is_one_line_and_resumable(tiny_run, tmp_path, monkeypatch):
    from recoverfly.eval import evaluate as ev

    overrides, cfg = tiny_run
    out = tmp_path / "eval"

    def full(fh, line):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ev, "append_line", full)
    args = ("evaluate", "-c", "tiny", *sets(overrides), "--policy", "expert", "--split", "seen", "--out", out)
    assert_one_line(run(*args), out / "episodes.jsonl", "No space left on device", "free")
    monkeypatch.undo()
    assert run(*args).exit_code == 0  # the same command resumes once there is space


# -- config values caught deep in a library, and values that make no sense -------------------------

@pytest.mark.parametrize("override, key", [
    ("policy.backbone.num_heads=3", "policy.backbone.num_heads"),
    ("prompt.template='Fly {where} now'", "prompt.template"),
    ("sim.near=200", "sim.near"),
    ("eval.seeds=[]", "eval.seeds"),
])
def test_a_bad_config_value_names_its_key(override, key):
    assert_one_line(run("config", "show", "-c", "tiny", "--set", override), key)


@pytest.mark.parametrize("device", ["cuda:7", "gpu"])
def test_an_unknown_or_unavailable_device_names_the_key(tiny_run, tmp_path, device):
    overrides, cfg = tiny_run
    res = run("pretrain", "-c", "tiny", *sets(overrides), "--set", f"run.device={device}", "--out", tmp_path / "init")
    assert_one_line(res, "run.device")


def test_lora_targets_matching_no_module_name_the_key(tiny_run, tmp_path):
    overrides, cfg = tiny_run
    res = run("pretrain", "-c", "tiny", *sets(overrides), "--set", "bc.train=lora",
              "--set", "policy.lora.target_modules=[q_proj,qq_proj]", "--out", tmp_path / "init")
    assert_one_line(res, "policy.lora.target_modules", "qq_proj")


def test_an_empty_config_name_is_one_line():
    assert_one_line(run("config", "show", "-c", ""), "-c ''")


# -- --resume, and messages that said the wrong thing ----------------------------------------------

@pytest.mark.parametrize("command", [["pretrain"], ["train", "--stage", 1]])
def test_resume_with_nothing_to_resume_is_one_line(tiny_run, tmp_path, command):
    overrides, cfg = tiny_run
    out = tmp_path / "nothing"
    res = run(*command, "-c", "tiny", *sets(overrides), "--out", out, "--resume")
    assert_one_line(res, out, "nothing to resume")


def test_a_finished_pretrain_rerun_with_another_config_is_called_finished(tiny_run, tmp_path):
    overrides, cfg = tiny_run
    out = tmp_path / "init"
    shutil.copytree(cfg.run_dir / "init", out)
    res = run("pretrain", "-c", "tiny", *sets(overrides), "--set", "bc.lr=0.002", "--out", out)
    assert_one_line(res, out, "holds a finished pretrain made with another config")


def test_an_unreadable_train_state_is_called_unreadable(tiny_run, tmp_path):
    overrides, cfg = tiny_run
    out = tmp_path / "init"
    out.mkdir()
    (out / "train_state.pt").write_bytes(b"\x00not a torch file")
    res = run("pretrain", "-c", "tiny", *sets(overrides), "--out", out, "--resume")
    assert_one_line(res, out / "train_state.pt", "cannot read the resume checkpoint")


# -- unknown options: Click's usage box, exit code 2 -----------------------------------------------

COMMANDS = [["config", "show"], ["prepare-data"], ["pretrain"], ["train", "--stage", "1"], ["train-stage1"],
            ["train-stage2"], ["evaluate"], ["pipeline"], ["study", "--study", "ppo"], ["report", "main"],
            ["bench", "env"], ["bench", "policy"], ["bench", "evaluate"], ["bench", "train"], ["bench", "pretrain"], ["doctor", "."]]


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: " ".join(c))
def test_every_command_exits_2_on_an_unknown_option(command):
    res = run(*command, "--no-such-option")
    assert res.exit_code == 2
    assert "No such option" in res.output.strip().splitlines()[-2]  # the box's message line


def test_an_unknown_command_exits_2():
    res = run("no-such-command")
    assert res.exit_code == 2 and "No such command" in res.output
