"""`evaluate --record N`: the first N episodes of every evaluated split, as GIF or MP4.

Each frame is the front camera beside a top-down map of the flight so far (`sim.frames`). The
episodes are played again for the recording with the evaluation's first seed: decoding is
greedy or draws from a generator of its own per (episode, seed), so they fly exactly as in the
evaluation. Files: `OUT/videos/<split>/<episode id>-seed<seed>.gif|mp4` (written under a
temporary name, then renamed).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from recoverfly.config import RecoverflyConfig
from recoverfly.errors import UserError
from recoverfly.eval.agents import Agent
from recoverfly.eval.runner import Job, run_jobs
from recoverfly.io import atomic_path, make_output_dir

FORMATS = ("gif", "mp4")
FRAME_MS = 250  # 4 steps per second
VIDEO_DIR = "videos"


def check_format(fmt: str) -> None:
    if fmt not in FORMATS:
        raise UserError(f"--record-format {fmt!r}: allowed are {', '.join(FORMATS)}")
    if fmt == "mp4" and not any(importlib.util.find_spec(m) for m in ("imageio_ffmpeg", "av")):
        raise UserError("--record-format mp4 needs an encoder: `pip install imageio-ffmpeg` (gif needs none)")


class EpisodeRecorder:
    """A `run_jobs` watch: collects the frames of each job and writes one file when it ends."""

    def __init__(self, cfg: RecoverflyConfig, out_dir: Path, fmt: str = "gif", size: int = 256) -> None:
        self.cfg = cfg
        self.out_dir = Path(out_dir)
        self.fmt = fmt
        self.size = size
        self.frames: dict[tuple[str, int], list[np.ndarray]] = {}
        self.written: list[Path] = []
        self._scenes: dict[str, object] = {}

    def _scene(self, scene_id: str):
        if scene_id not in self._scenes:
            from recoverfly.sim.scene import get_scene

            self._scenes[scene_id] = get_scene(scene_id, self.cfg.data)
        return self._scenes[scene_id]

    def __call__(self, job: Job, obs: dict, path: list, done: bool) -> None:
        from recoverfly.sim.frames import episode_frame

        episode, seed = job
        key = (episode.id, seed)
        if len(path) == 1:  # the job starts (or restarts after a worker died)
            self.frames[key] = []
        frame = episode_frame(obs["front_rgb"], self._scene(episode.scene), path, episode.target.position,
                              [d.position for d in episode.distractors], episode.reference_path,
                              float(obs["pose"][3]), self.cfg.events.success_radius, self.size)
        self.frames[key].append(frame)
        if done:
            self.written.append(self._write(episode, seed, self.frames.pop(key)))

    def _write(self, episode, seed: int, frames: list[np.ndarray]) -> Path:
        import imageio.v3 as iio

        final = make_output_dir(self.out_dir / episode.split) / f"{episode.id}-seed{seed}.{self.fmt}"
        with atomic_path(final, keep_suffix=True) as tmp:  # ffmpeg picks the container by the name
            if self.fmt == "gif":
                iio.imwrite(tmp, np.stack(frames), extension=".gif", duration=FRAME_MS, loop=0)
            else:
                iio.imwrite(tmp, np.stack(frames), extension=".mp4", fps=1000 // FRAME_MS)
        return final


def record_episodes(cfg: RecoverflyConfig, agent: Agent, out_dir: Path, per_split: int, fmt: str = "gif") -> list[Path]:
    """Record the first `per_split` episodes of each evaluated split (first evaluation seed)."""
    from recoverfly.sim.records import EVAL_SPLITS
    from recoverfly.data.prepare import load_dataset
    from recoverfly.eval.evaluate import eval_splits

    check_format(fmt)
    if per_split < 1:
        raise UserError(f"--record {per_split}: give a number of episodes per split >= 1")
    dataset = load_dataset(cfg)
    seed = cfg.eval.seeds[0]
    jobs = [(ep, seed) for split in eval_splits(cfg) for ep in dataset.split(EVAL_SPLITS[split])[:per_split]]
    recorder = EpisodeRecorder(cfg, Path(out_dir) / VIDEO_DIR, fmt)
    run_jobs(cfg, agent, jobs, on_result=lambda line: None, watch=recorder)
    return sorted(recorder.written)
