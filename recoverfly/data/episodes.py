"""The episode record (one task of the benchmark) and validated JSONL IO.

A record holds everything a closed-loop episode needs: the scene, the target and distractor
objects, the start pose, the instruction, the expert's reference path and per-step commands.
Reading refuses a truncated or edited file with the file name, line and what is wrong.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from recoverfly.errors import DataError
from recoverfly.io import atomic_path

Split = Literal["train", "test-seen", "test-unseen-map", "test-unseen-object", "val"]
# Generation order; a split's index seeds its episodes, so `val` (last, added later) has a
# stream of its own and leaves the other splits' files as they were.
SPLITS: tuple[Split, ...] = ("train", "test-seen", "test-unseen-map", "test-unseen-object", "val")
# CLI split names -> file split names: the three test splits (what `--split all` means).
TEST_SPLITS: dict[str, Split] = {
    "seen": "test-seen",
    "unseen-map": "test-unseen-map",
    "unseen-object": "test-unseen-object",
}
# ... and the validation split: tasks of the training scenes, disjoint from train, for choosing settings.
EVAL_SPLITS: dict[str, Split] = {**TEST_SPLITS, "val": "val"}


class Record(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ObjectRecord(Record):
    """An object placed for an episode; the world builds its primitives from the catalogue."""

    category: str
    colour: str
    size: str
    position: tuple[float, float, float]
    yaw: float = 0.0


class Pose(Record):
    x: float
    y: float
    z: float
    yaw: float


class EpisodeRecord(Record):
    id: str
    split: Split
    scene: str
    target: ObjectRecord
    distractors: tuple[ObjectRecord, ...] = ()
    start: Pose
    instruction: str
    reference_path: tuple[tuple[float, float, float], ...] = Field(min_length=2)
    reference_length: float = Field(ge=0)
    difficulty: Literal["easy", "hard"]
    expert_actions: tuple[tuple[float, float, float, int], ...] = Field(
        description="per-step (dx, dz, dpsi, land) commands of the expert"
    )

    @property
    def goal(self) -> tuple[float, float, float]:
        """Where NE is measured: the last point of the reference path (TravelUAV's convention)."""
        return self.reference_path[-1]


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
