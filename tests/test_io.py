"""recoverfly.io: atomic writes and the one-writer lock, tested with real processes."""

import os
import signal
import subprocess
import sys
import textwrap

import pytest

from recoverfly.io import (OutputLocked, atomic_dir, atomic_path, lock_path, output_lock, replace_dir, write_json,
                           write_text)

HOLD = textwrap.dedent("""
    import sys, time
    from recoverfly.io import output_lock
    with output_lock(sys.argv[1], "test holder"):
        print("locked", flush=True)
        time.sleep(60)
""")


def _hold(directory):
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(directory)], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_a_second_writer_exits_2_naming_the_holder_and_a_killed_holder_does_not_block(tmp_path):
    data = tmp_path / "data"
    holder = _hold(data)
    try:
        second = subprocess.run([sys.executable, "-m", "recoverfly.cli", "prepare-data", "-c", "tiny", "--out", str(data)],
                                capture_output=True, text=True, timeout=120,
                                env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
        assert second.returncode == 2, second.stderr
        assert f"in use by process {holder.pid}" in second.stderr and len(second.stderr.strip().splitlines()) == 1
        assert not data.exists()  # the refused command wrote nothing
        with pytest.raises(OutputLocked, match=str(holder.pid)):
            with output_lock(data, "this test"):
                pass
    finally:
        holder.send_signal(signal.SIGKILL)  # a kill -9: the lock file stays, the lock does not
        holder.wait()
    assert lock_path(data).is_file()
    with output_lock(data, "this test"):  # the stale lock does not block
        assert lock_path(data).read_text().strip() == str(os.getpid())


def test_the_lock_is_reentrant_within_one_process(tmp_path):
    with output_lock(tmp_path / "run", "outer"):
        with output_lock(tmp_path / "run", "inner"):
            pass


def test_atomic_writes_replace_whole_files_and_leave_no_temporary(tmp_path):
    path = tmp_path / "x.json"
    write_json(path, {"a": 1})
    write_text(path, "new")
    assert path.read_text() == "new" and [p.name for p in tmp_path.iterdir()] == ["x.json"]
    d = tmp_path / "d"
    d.mkdir()
    (d / "old").write_text("1")
    new = tmp_path / "new"
    new.mkdir()
    (new / "f").write_text("2")
    replace_dir(new, d)
    assert [p.name for p in d.iterdir()] == ["f"] and sorted(p.name for p in tmp_path.iterdir()) == ["d", "x.json"]


def test_a_writer_that_fails_leaves_the_old_file_and_no_temporary(tmp_path):
    """atomic_path (torch.save, figures, recordings) and atomic_dir (datasets, checkpoints)."""
    path = tmp_path / "state.pt"
    path.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_path(path) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("killed mid-write")
    with pytest.raises(RuntimeError):
        with atomic_dir(tmp_path / "ckpt") as tmp:
            (tmp / "weights").write_bytes(b"half")
            raise RuntimeError("killed mid-write")
    assert path.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["state.pt"]
    with atomic_path(path) as tmp:
        tmp.write_bytes(b"new")
    with atomic_dir(tmp_path / "ckpt") as tmp:
        (tmp / "weights").write_bytes(b"w")
    assert path.read_bytes() == b"new" and (tmp_path / "ckpt" / "weights").read_bytes() == b"w"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt", "state.pt"]


def test_torch_save_through_atomic_path_gives_the_same_bytes_every_time(tmp_path):
    """torch.save names its archive after the file: the temporary name must not vary."""
    import torch

    state = {"w": torch.arange(4.0)}
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        with atomic_path(tmp_path / name / "train_state.pt") as tmp:
            torch.save(state, tmp)
    assert (tmp_path / "a" / "train_state.pt").read_bytes() == (tmp_path / "b" / "train_state.pt").read_bytes()
