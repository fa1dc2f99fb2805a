"""Safe writes and exclusive output directories: the one home of both rules.

- Atomic writes: a temporary name in the same directory, fsync, then a rename (and an fsync
  of the directory), so a kill or a power cut leaves the old file or the new one, never half
  a file: `write_bytes/text/json` for data in hand, `atomic_path` for writers that take a
  file name (torch.save, safetensors, matplotlib, imageio). `replace_dir` does the same for a
  directory built under a temporary name (`atomic_dir` builds one and renames it).
- Write failures (full disk, read-only directory, a file where a directory should be) become
  one `OutputError` line naming the path and, for a full disk, the free space left; the
  temporary file is removed.
- `output_lock(dir)`: an exclusive lock (filelock, i.e. flock) per output directory; a second
  process gets one line naming the holder's pid. The kernel drops the lock when its process
  dies, so a lock left by a killed run never blocks.

Files and directories are created with the user's umask (like `mkdir`), never `mkstemp`'s
0600 or `mkdtemp`'s 0700, so a run directory is as readable to the user's group as any other
file they write.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from recoverfly.errors import UserError

# errno values that mean "this output path cannot be written", not a bug.
OUTPUT_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EISDIR,
                 errno.ENOTDIR, errno.EEXIST, errno.ENAMETOOLONG}


class OutputError(UserError):
    """An output path cannot be written (full disk, permissions, a file in the way)."""


class OutputLocked(UserError):
    """Another process is writing the same output directory."""


# -- errors ------------------------------------------------------------------------------------

def _existing_parent(path: Path) -> Path:
    path = Path(path).absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def free_space(path: Path) -> str:
    """Free space on the file system holding `path` (or its nearest existing parent)."""
    try:
        free = shutil.disk_usage(_existing_parent(path)).free
    except OSError:
        return "unknown"
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if free < 1024 or unit == "TiB":
            return f"{free:.0f} {unit}" if unit == "B" else f"{free:.1f} {unit}"
        free /= 1024
    return "unknown"  # pragma: no cover


def describe_os_error(exc: OSError, path: Path | str | None = None) -> str:
    """One line for a failed write: the path, the reason, the free space if the disk is full."""
    where = exc.filename or path or "output"
    reason = exc.strerror or str(exc)
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return f"cannot write {where}: {reason} ({free_space(Path(where))} free); free space and re-run"
    if exc.errno == errno.ENOTDIR or (exc.errno == errno.EEXIST and Path(where).is_file()):
        return f"cannot write {where}: a file is in the way of an output directory; choose another path"
    return f"cannot write {where}: {reason}"


@contextlib.contextmanager
def output_errors(path: Path | str) -> Iterator[None]:
    """Turn an OSError that means "cannot write here" into an OutputError naming `path`."""
    try:
        yield
    except OSError as exc:
        if exc.errno in OUTPUT_ERRNOS:
            raise OutputError(describe_os_error(exc, path)) from None
        raise


def make_output_dir(path: Path | str) -> Path:
    """Create an output directory (and its parents), one clear line if that is impossible."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{path} is a file, not a directory: choose another output path")
    with output_errors(path):
        path.mkdir(parents=True, exist_ok=True)
    if not os.access(path, os.W_OK | os.X_OK):
        raise OutputError(f"cannot write {path}: permission denied")
    return path


# -- atomic writes -----------------------------------------------------------------------------

def fsync_dir(path: Path | str) -> None:
    """Make a rename inside `path` durable (a no-op where directories cannot be opened)."""
    try:
        fd = os.open(str(path), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    fd = os.open(str(path), os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: Path | str, durable: bool = True, keep_suffix: bool = False) -> Iterator[Path]:
    """A temporary file name for a writer that wants one (torch.save, savefig, imageio, a
    streamed JSONL) in a fresh hidden directory beside `path`, renamed into place when the
    block ends; removed, with its directory, if the block raises. The name is fixed, as some
    writers record it (torch.save names its archive after the file: same data, same bytes):
    `NAME.tmp`, or with `keep_suffix` `STEM.tmp.SUFFIX` for writers that pick the format by
    the name (ffmpeg)."""
    path = Path(path)
    with output_errors(path):
        tmp_dir = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
        tmp = tmp_dir / (f"{path.stem}.tmp{path.suffix}" if keep_suffix else f"{path.name}.tmp")
        try:
            yield tmp
            if durable:
                _fsync_file(tmp)
            os.chmod(tmp, 0o666 & ~current_umask())
            os.replace(tmp, path)
        finally:
            shutil.rmtree(tmp_dir, ignore_errors=True)
        if durable:
            fsync_dir(path.parent)


def write_bytes(path: Path | str, data: bytes, durable: bool = True) -> Path:
    """Write `data` to `path` atomically (temporary name, fsync, rename)."""
    with atomic_path(path, durable) as tmp:
        with os.fdopen(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), "wb") as fh:
            fh.write(data)
    return Path(path)


def write_text(path: Path | str, text: str, if_changed: bool = False, durable: bool = True) -> Path:
    """`if_changed`: leave a file that already holds `text` alone (its mtime says when it changed)."""
    path = Path(path)
    if if_changed and path.is_file() and path.read_bytes() == text.encode("utf-8"):
        return path
    return write_bytes(path, text.encode("utf-8"), durable)


def write_json(path: Path | str, data, if_changed: bool = False, durable: bool = True) -> Path:
    return write_text(path, json.dumps(data, indent=2, sort_keys=True), if_changed, durable)


def append_line(fh, line: str) -> None:
    """Append one line to an open file and push it to the kernel (a kill loses nothing
    written; a torn last line is what readers of append-only files must expect)."""
    fh.write(line)
    fh.flush()


def replace_dir(tmp: Path | str, final: Path | str) -> Path:
    """Move a directory built under a temporary name into place, replacing an older one.

    The old directory is first renamed aside and removed only once the new one is in place,
    so at every moment one complete directory stands under the final name or beside it."""
    tmp, final = Path(tmp), Path(final)
    old = None
    with output_errors(final):
        if final.exists():
            old = final.parent / f".{final.name}.old-{os.getpid()}"
            shutil.rmtree(old, ignore_errors=True)
            os.replace(final, old)
        os.replace(tmp, final)
        fsync_dir(final.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return final


def current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def temp_dir_beside(final: Path) -> Path:
    """A fresh hidden sibling directory of `final` (to rename into place), mode 0777 & ~umask."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=final.parent))
    os.chmod(tmp, 0o777 & ~current_umask())
    return tmp


@contextlib.contextmanager
def atomic_dir(final: Path | str) -> Iterator[Path]:
    """A temporary sibling directory to build `final` in: renamed into place (replacing an
    older one, `replace_dir`) when the block ends, removed if it raises."""
    tmp = temp_dir_beside(Path(final))
    try:
        yield tmp
        replace_dir(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# -- exclusive output directories ----------------------------------------------------------

_held: dict[str, list] = {}  # lock path -> [FileLock, depth]: re-entrant within this process
_waiting = [0]  # > 0 inside `waiting_for_locks()`


@contextlib.contextmanager
def waiting_for_locks() -> Iterator[None]:
    """Inside this block a locked directory is waited for instead of refused: for the steps
    a study shares with a pipeline running alongside (the dataset, the initial policy), which
    the second one then finds done and skips."""
    _waiting[0] += 1
    try:
        yield
    finally:
        _waiting[0] -= 1


def lock_path(directory: Path | str) -> Path:
    """The lock of an output directory: a hidden sibling, so the directory itself can be
    replaced by a rename (a dataset, a checkpoint) while the lock stays held."""
    d = Path(directory).absolute()
    return d.parent / f".{d.name}.lock"


def _holder(path: Path) -> str:
    """Who holds the lock: the pid its holder wrote into the lock file."""
    try:
        pid = path.read_text().strip()
    except (OSError, UnicodeDecodeError):
        pid = ""
    return f"process {pid}" if pid.isdigit() else "another process"


@contextlib.contextmanager
def output_lock(directory: Path | str, what: str) -> Iterator[None]:
    """Hold an exclusive lock on `directory` while `what` writes it; refuse if another holds it.

    Not taken on torchrun ranks other than 0 (they write the same directory as one run)."""
    from filelock import FileLock, Timeout

    if int(os.environ.get("RANK", "0")) != 0:
        yield
        return
    path = lock_path(directory)
    key = str(path)
    if key in _held:  # this process holds it already (a pipeline calling its steps)
        _held[key][1] += 1
        try:
            yield
        finally:
            _held[key][1] -= 1
        return
    with output_errors(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        lock = FileLock(str(path), timeout=0)
        try:
            lock.acquire()
        except Timeout:
            if _waiting[0]:
                import sys

                print(f"waiting for {_holder(path)} to finish writing {directory}", file=sys.stderr)
                lock.acquire(timeout=-1)
        if not lock.is_locked:
            raise OutputLocked(f"{directory} is in use by {_holder(path)} ({what} cannot write it at the same "
                               "time); wait for it to finish or use another output directory") from None
    try:
        with contextlib.suppress(OSError), open(path, "r+") as fh:  # the holder's pid, for the refusal
            fh.truncate()
            fh.write(f"{os.getpid()}\n")
        _held[key] = [lock, 1]
        yield
    finally:
        _held.pop(key, None)
        lock.release()
