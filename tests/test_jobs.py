"""`run_at_once` (`run.jobs`): runs in processes of their own, errors back in the caller."""

import os
import time
from pathlib import Path

import pytest

from recoverfly.errors import ConfigError
from recoverfly.jobs import run_at_once


def write_pid(item: tuple[Path, str], progress: bool) -> None:
    """A job: record which process ran it and whether it was asked to draw progress bars."""
    directory, name = item
    if name == "bad":
        raise ConfigError("item bad: not allowed")
    if name == "die":
        os._exit(3)
    if name == "slow":
        time.sleep(1.0)
    (directory / name).write_text(f"{os.getpid()} {progress}")


def test_one_job_runs_in_this_process_in_order_with_its_bars(tmp_path):
    run_at_once(write_pid, [(tmp_path, "a"), (tmp_path, "b")], 1, ["a", "b"])
    assert {p.name: p.read_text() for p in tmp_path.iterdir()} == {"a": f"{os.getpid()} True", "b": f"{os.getpid()} True"}


def test_more_jobs_run_in_processes_of_their_own_without_bars(tmp_path):
    names = ["a", "b", "c"]
    run_at_once(write_pid, [(tmp_path, n) for n in names], 2, names)
    ran = {p.name: p.read_text().split() for p in tmp_path.iterdir()}
    assert sorted(ran) == names
    pids = {pid for pid, _ in ran.values()}
    assert str(os.getpid()) not in pids and len(pids) == 3  # a fresh process per run
    assert {bars for _, bars in ran.values()} == {"False"}


def test_after_an_error_no_run_starts_the_runs_going_finish_and_it_is_raised_here(tmp_path):
    names = ["bad", "slow", "b", "c"]
    with pytest.raises(ConfigError, match="item bad: not allowed"):
        run_at_once(write_pid, [(tmp_path, n) for n in names], 2, names)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["slow"]


def test_a_run_whose_process_dies_is_named(tmp_path):
    with pytest.raises(RuntimeError, match="the process of die ended abruptly [(]exit code 3"):
        run_at_once(write_pid, [(tmp_path, "a"), (tmp_path, "die")], 2, ["a", "die"])
    assert (tmp_path / "a").is_file()
