"""Atomic file writes: a temporary name, then a rename, so a kill never leaves half a file.

Directories are created with the user's umask (like `mkdir`), never `mkdtemp`'s 0700, so a
run directory is as readable to the user's group as any other file they write.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


def write_text(path: Path, text: str, if_changed: bool = False) -> None:
    """`if_changed`: leave a file that already holds `text` alone (its mtime says when it changed)."""
    path = Path(path)
    if if_changed and path.is_file() and path.read_text() == text:
        return
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_json(path: Path, data, if_changed: bool = False) -> None:
    write_text(path, json.dumps(data, indent=2, sort_keys=True), if_changed)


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
