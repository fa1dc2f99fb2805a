"""Episode files: the records (`sim/records.py`) one per line, validated when read.

Reading refuses a truncated or edited file with the file name, line and what is wrong.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable

from pydantic import ValidationError

from recoverfly.errors import DataError
from recoverfly.io import atomic_path
from recoverfly.sim.records import EpisodeRecord, Record


def write_jsonl(path: Path, records: Iterable[Record]) -> None:
    """Write records one per line, atomically (temporary name, then rename)."""
    with atomic_path(path) as tmp, tmp.open("w") as fh:
        for rec in records:
            fh.write(json.dumps(rec.model_dump(mode="json"), sort_keys=True, separators=(",", ":")))
            fh.write("\n")


def read_episodes(path: Path) -> list[EpisodeRecord]:
    """Read and validate an episode file; DataError names the file, the line and the problem."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: dataset file is missing")
    out: list[EpisodeRecord] = []
    raw_bytes = path.read_bytes()
    try:
        text = raw_bytes.decode("utf-8")
    except UnicodeDecodeError as exc:
        lineno = raw_bytes[:exc.start].count(b"\n") + 1
        raise DataError(f"{path}: line {lineno}: not UTF-8 text") from None
    if text and not text.endswith("\n"):
        raise DataError(f"{path}: line {text.count(chr(10)) + 1}: truncated (no final newline)")
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            raise DataError(f"{path}: line {lineno}: empty line")
        try:
            raw = json.loads(line)
        except json.JSONDecodeError as exc:
            raise DataError(f"{path}: line {lineno}: not valid JSON ({exc.msg})") from None
        try:
            out.append(EpisodeRecord.model_validate(raw))
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(p) for p in err["loc"]) or "record"
            raise DataError(f"{path}: line {lineno}: {loc}: {err['msg']}") from None
    return out
