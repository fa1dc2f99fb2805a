"""The episode record: one task of the benchmark, what the simulator plays and the dataset holds.

A record holds everything a closed-loop episode needs: the scene, the target and distractor
objects, the start pose, the instruction, the expert's reference path and per-step commands.
Its file IO (validated JSONL) is the data layer's (`data/episodes.py`).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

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
