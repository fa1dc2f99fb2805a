"""`prepare-data`: generate the dataset (manifest + one JSONL per split) and load it validated.

Counts follow the paper's long tail scaled by `data.scale` (`split_counts`, a pure function).
A validation split (`val`, `VAL_FRACTION` of train, over the training scenes) has an RNG
stream of its own, so adding it left every other split's file byte for byte as it was; a
dataset written before it loads without it.
Generation is deterministic (each episode has its own seed), written to a temporary directory
and renamed into place; the manifest records a hash of every config value that changes the
data, each file's sha256 and per-line hashes, so `load_dataset` refuses a stale, missing,
truncated or edited file before any work starts, naming the file, the line and the problem.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from recoverfly.config.data import DataConfig
from recoverfly.sim.records import EVAL_SPLITS, SPLITS, EpisodeRecord, Split
from recoverfly.data.episodes import read_episodes, write_jsonl
from recoverfly.data.sampling import SceneSampler
from recoverfly.errors import DataError, MissingPrerequisite
from recoverfly.io import atomic_dir, make_output_dir, output_errors, output_lock, write_text
from recoverfly.progress import stderr_console
from recoverfly.sim.objects import COLOURS, SIZES, TRAIN_CATEGORIES, UNSEEN_CATEGORIES
from recoverfly.sim.scene import scene_catalogue, get_scene

# 2: the expert faces the target before landing; 3: distractors beyond the success radius,
# unseen-map scenes in styles of their own.
GENERATOR_VERSION = 3
MANIFEST = "manifest.json"
VAL_FRACTION = 0.05  # val tasks per training task, at every scale
NO_VAL = "dataset has no val split; rerun prepare-data --force"


# -- counts ----------------------------------------------------------------------------------

def scaled(count: int, scale: float) -> int:
    """A count shrunk by `scale`, never below 1."""
    return max(1, int(round(count * scale)))


def split_counts(data: DataConfig) -> dict[Split, dict[str, int]]:
    """Episodes per split and scene, without planning anything.

    Train: every training scene gets its long-tail count (common then rare) scaled. Test-seen
    and test-unseen-object spread over the training scenes, test-unseen-map over the unseen-map
    scenes, as evenly as possible (earlier scenes take the remainder); val, `VAL_FRACTION` of
    the training episodes, spreads over the training scenes as test-seen does.
    """
    scenes = scene_catalogue(data)
    train = [s.scene_id for s in scenes if s.role == "train"]
    unseen = [s.scene_id for s in scenes if s.role == "unseen-map"]
    tail = (*data.common_counts, *data.rare_counts)
    out: dict[Split, dict[str, int]] = {"train": {sid: scaled(c, data.scale) for sid, c in zip(train, tail)}}
    n_val = scaled(sum(out["train"].values()), VAL_FRACTION)
    for split, n, ids in (("test-seen", scaled(data.test_seen, data.scale), train),
                          ("test-unseen-map", scaled(data.test_unseen_map, data.scale), unseen),
                          ("test-unseen-object", scaled(data.test_unseen_object, data.scale), train),
                          ("val", n_val, train)):
        q, r = divmod(n, len(ids))
        out[split] = {sid: q + (i < r) for i, sid in enumerate(ids) if q + (i < r) > 0}
    return out


def _easy_flags(n: int, fraction: float, seed: int, split_index: int) -> np.ndarray:
    """Exactly round(fraction * n) easy episodes, spread over the split by a seeded permutation."""
    flags = np.zeros(n, dtype=bool)
    flags[: int(round(fraction * n))] = True
    rng = np.random.default_rng(np.random.SeedSequence([seed, split_index, 0xEA5]))
    return flags[rng.permutation(n)]


# -- config hash -------------------------------------------------------------------------------

def data_config(cfg) -> dict[str, Any]:
    """Every config value that changes the generated data."""
    data = cfg.data.model_dump(mode="json")
    data.pop("dir", None)
    sim = cfg.sim
    ev = cfg.events
    return {
        "generator": GENERATOR_VERSION,
        "data": data,
        "sim": {"actions": sim.actions.model_dump(mode="json"), "drone_radius": sim.drone_radius,
                "min_altitude": sim.min_altitude, "max_altitude": sim.max_altitude},
        "events": {"success_radius": ev.success_radius, "max_steps": ev.max_steps, "away_steps": ev.away_steps,
                   "still_steps": ev.still_steps, "near_zero_move": ev.near_zero_move},
    }


def config_hash(cfg) -> str:
    return hashlib.sha256(json.dumps(data_config(cfg), sort_keys=True).encode()).hexdigest()[:16]


# -- generation --------------------------------------------------------------------------------

def task_key(rec: EpisodeRecord) -> tuple:
    """What makes two tasks the same task: the scene and where the target stands."""
    return rec.scene, rec.target.position


def generate_split(cfg, split: Split, progress=None, task=None, exclude: frozenset = frozenset()) -> list[EpisodeRecord]:
    """All episodes of one split, in scene order; an episode whose `task_key` is in `exclude`
    (val: the training tasks) is drawn again from a stream of its own."""
    data = cfg.data
    counts = split_counts(data)[split]
    split_index = SPLITS.index(split)
    categories = UNSEEN_CATEGORIES if split == "test-unseen-object" else TRAIN_CATEGORIES
    easy_share = data.easy_fraction[SPLITS.index("test-seen") if split == "val" else split_index]
    want_easy = _easy_flags(sum(counts.values()), easy_share, data.seed, split_index)
    scene_index = {s.scene_id: i for i, s in enumerate(scene_catalogue(data))}
    out: list[EpisodeRecord] = []
    for sid, n in counts.items():
        sampler = SceneSampler(get_scene(sid, data), data, cfg.sim, cfg.events)
        for k in range(n):
            seq = [data.seed, split_index, scene_index[sid], k]
            want = "easy" if want_easy[len(out)] else "hard"
            rec = sampler.sample(np.random.default_rng(np.random.SeedSequence(seq)), f"{split}-{sid}-{k:05d}",
                                 split, categories, want)
            redraw = 0
            while task_key(rec) in exclude:
                redraw += 1
                rec = sampler.sample(np.random.default_rng(np.random.SeedSequence([*seq, redraw])), rec.id,
                                     split, categories, want)
            out.append(rec)
            if progress is not None:
                progress.advance(task)
    return out


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _line_hashes(path: Path) -> list[str]:
    return [hashlib.sha256(line).hexdigest()[:12] for line in path.read_bytes().splitlines()]


def _manifest(cfg, tmp: Path, episodes: dict[Split, list[EpisodeRecord]]) -> dict[str, Any]:
    splits: dict[str, Any] = {}
    for split, recs in episodes.items():
        path = tmp / f"{split}.jsonl"
        per_scene: dict[str, int] = {}
        for r in recs:
            per_scene[r.scene] = per_scene.get(r.scene, 0) + 1
        easy = sum(r.difficulty == "easy" for r in recs)
        splits[split] = {"file": path.name, "count": len(recs), "easy": easy, "hard": len(recs) - easy,
                         "per_scene": per_scene, "sha256": _sha256(path), "line_sha256": _line_hashes(path)}
    return {
        "config_hash": config_hash(cfg),
        "config": data_config(cfg),
        "splits": splits,
        "scenes": [{"scene_id": s.scene_id, "style": s.style, "seed": s.seed, "role": s.role}
                   for s in scene_catalogue(cfg.data)],
        "objects": {"train_categories": list(TRAIN_CATEGORIES), "unseen_categories": list(UNSEEN_CATEGORIES),
                    "colours": list(COLOURS), "sizes": list(SIZES)},
    }


def _up_to_date(out: Path, cfg) -> bool:
    try:
        manifest = json.loads((out / MANIFEST).read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(manifest, dict) or manifest.get("config_hash") != config_hash(cfg):
        return False
    splits = manifest.get("splits")
    if not isinstance(splits, dict) or any(split not in splits for split in SPLITS):  # written before val existed: add it
        return False
    return all(isinstance(s, dict) and (out / str(s.get("file"))).is_file() for s in splits.values())


def _exclude(split: Split, done: dict[Split, list[EpisodeRecord]]) -> frozenset:
    """The tasks a split must not repeat: val none of train's."""
    return frozenset(task_key(r) for r in done["train"]) if split == "val" else frozenset()


def dataset_files() -> set[str]:
    """The names prepare-data writes into a dataset directory (and nothing else)."""
    from recoverfly.config import CONFIG_FILE

    return {MANIFEST, CONFIG_FILE, *(f"{split}.jsonl" for split in SPLITS)}


def check_replaceable(out: Path) -> None:
    """Refuse an --out that prepare-data must not replace: a file, or a directory holding
    anything it did not write (never deleted, even with --force)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise DataError(f"{out} is a file, not a dataset directory: choose another --out")
    foreign = sorted(p.name for p in out.iterdir() if p.name not in dataset_files())
    if foreign:
        shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        raise DataError(f"{out} is not a recoverfly dataset (it holds {shown}); prepare-data never deletes "
                        "files it did not write, even with --force: choose another --out or empty it")


def prepare_data(cfg, out: Path | None = None, force: bool = False, progress: bool = True) -> Path:
    """Generate the dataset into `out` (default cfg.data_dir); a no-op when it is up to date."""
    out = Path(out) if out is not None else Path(cfg.data_dir)
    check_replaceable(out)
    make_output_dir(out.parent)
    with output_lock(out, "prepare-data"):
        if not force and _up_to_date(out, cfg):
            return out
        check_replaceable(out)  # again under the lock: another process may have written it
        with atomic_dir(out) as tmp:
            _generate(cfg, tmp, progress)
    return out


def _generate(cfg, tmp: Path, progress: bool) -> None:
    """Every split's JSONL and the manifest, written into `tmp`."""
    total = sum(sum(c.values()) for c in split_counts(cfg.data).values())
    episodes: dict[Split, list[EpisodeRecord]] = {}
    if progress:
        console = stderr_console()
        with Progress(TextColumn("prepare-data"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                      console=console, disable=not console.is_terminal) as bar:
            task = bar.add_task("episodes", total=total)
            for split in SPLITS:
                episodes[split] = generate_split(cfg, split, bar, task, _exclude(split, episodes))
    else:
        for split in SPLITS:
            episodes[split] = generate_split(cfg, split, exclude=_exclude(split, episodes))
    with output_errors(tmp):
        for split, recs in episodes.items():
            write_jsonl(tmp / f"{split}.jsonl", recs)
    write_text(tmp / MANIFEST, json.dumps(_manifest(cfg, tmp, episodes), indent=1, sort_keys=True) + "\n")
    cfg.save(tmp)


# -- loading -----------------------------------------------------------------------------------

@dataclass
class Dataset:
    """The validated dataset: the manifest and the episodes of every split."""

    path: Path
    manifest: dict[str, Any]
    episodes: dict[str, list[EpisodeRecord]] = field(default_factory=dict)

    def split(self, name: str) -> list[EpisodeRecord]:
        """Episodes of a split; accepts file names (test-seen) and CLI names (seen)."""
        key = EVAL_SPLITS.get(name, name)
        if key == "val" and key not in self.episodes:
            raise DataError(f"{self.path}: {NO_VAL}")
        if key not in self.episodes:
            raise DataError(f"unknown split {name!r}; splits: {', '.join(self.episodes)}")
        return self.episodes[key]

    def scene_counts(self, split: str = "train") -> dict[str, int]:
        counts: dict[str, int] = {}
        for r in self.split(split):
            counts[r.scene] = counts.get(r.scene, 0) + 1
        return counts

    def difficulty_counts(self, split: str) -> dict[str, int]:
        recs = self.split(split)
        easy = sum(r.difficulty == "easy" for r in recs)
        return {"easy": easy, "hard": len(recs) - easy}

    def scene_roles(self) -> dict[str, str]:
        return {s["scene_id"]: s["role"] for s in self.manifest["scenes"]}


def load_dataset(cfg, path: Path | None = None) -> Dataset:
    """Load and check the dataset: config hash, every file's sha256, then every line."""
    path = Path(path) if path is not None else Path(cfg.data_dir)
    manifest = read_manifest(path)
    built_with, want = manifest["config_hash"], config_hash(cfg)
    if built_with != want:
        raise DataError(f"{path} was built with another config (data hash {built_with}, this config {want}); "
                        "run `recoverfly prepare-data --force` to rebuild it for this config")
    # a dataset written before val existed: everything else still loads
    return Dataset(path, manifest, {split: read_split(path, manifest, split) for split in SPLITS
                                    if split != "val" or split in manifest["splits"]})


def read_manifest(path: Path) -> dict[str, Any]:
    """The manifest of the dataset at `path`, its shape checked."""
    mpath = Path(path) / MANIFEST
    if not mpath.is_file():
        raise MissingPrerequisite(f"no dataset at {path} ({MANIFEST} is missing): run `recoverfly prepare-data` first")
    try:
        manifest = json.loads(mpath.read_bytes().decode("utf-8"))
        splits = manifest["splits"]
        manifest["config_hash"]
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{mpath}: not a valid manifest ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(splits, dict):
        raise DataError(f"{mpath}: not a valid manifest ('splits' is a {type(splits).__name__}, not a mapping); "
                        "run `recoverfly prepare-data --force`")
    return manifest


def read_split(path: Path, manifest: dict[str, Any], split: str) -> list[EpisodeRecord]:
    """One split's episodes, checked against the manifest (sha256, count, every line)."""
    mpath = Path(path) / MANIFEST
    if split not in manifest["splits"]:
        raise DataError(f"{mpath}: split {split!r} is missing from the manifest")
    entry = manifest["splits"][split]
    _check_entry(mpath, split, entry)
    fpath = Path(path) / entry["file"]
    if not fpath.is_file():
        raise DataError(f"{fpath}: dataset file is missing; run `recoverfly prepare-data --force`")
    if _sha256(fpath) != entry["sha256"]:
        _explain_mismatch(fpath, entry)
    recs = read_episodes(fpath)
    if len(recs) != entry["count"]:
        raise DataError(f"{fpath}: {len(recs)} episodes, the manifest lists {entry['count']}")
    for lineno, r in enumerate(recs, start=1):
        if r.split != split:
            raise DataError(f"{fpath}: line {lineno}: split {r.split!r} in the {split} file")
    return recs


def verify_dataset(path: Path) -> list[str]:
    """Every problem of the dataset at `path` (manifest, checksums, lines), one line each;
    the config hash is not checked (`recoverfly doctor` has no config to compare with)."""
    try:
        manifest = read_manifest(path)
    except DataError as exc:
        return [str(exc)]
    problems = []
    for split in SPLITS:
        if split == "val" and split not in manifest["splits"]:
            continue  # a dataset written before val existed
        try:
            read_split(path, manifest, split)
        except DataError as exc:
            problems.append(str(exc))
    return problems


MANIFEST_ENTRY = {"file": str, "count": int, "sha256": str, "line_sha256": list}


def _check_entry(mpath: Path, split: str, entry) -> None:
    """A manifest entry has every field load_dataset reads, of the right type."""
    if not isinstance(entry, dict):
        raise DataError(f"{mpath}: split {split!r}: not a mapping; run `recoverfly prepare-data --force`")
    for key, kind in MANIFEST_ENTRY.items():
        if not isinstance(entry.get(key), kind):
            what = "missing" if key not in entry else f"not a {kind.__name__}"
            raise DataError(f"{mpath}: split {split!r}: field {key!r} is {what}; run `recoverfly prepare-data --force`")


def _explain_mismatch(fpath: Path, entry: dict[str, Any]) -> None:
    """Raise a DataError naming the first bad line of a file whose hash does not match."""
    read_episodes(fpath)  # truncated or invalid lines: names the line and the schema problem
    expected = entry.get("line_sha256", [])
    actual = _line_hashes(fpath)
    for lineno, (a, b) in enumerate(zip(actual, expected), start=1):
        if a != b:
            raise DataError(f"{fpath}: line {lineno}: edited after prepare-data (does not match the manifest); "
                            "run `recoverfly prepare-data --force`")
    if len(actual) < len(expected):
        raise DataError(f"{fpath}: line {len(actual) + 1}: truncated, the manifest lists {len(expected)} lines")
    if len(actual) > len(expected):
        raise DataError(f"{fpath}: line {len(expected) + 1}: extra lines not in the manifest")
    raise DataError(f"{fpath}: sha256 does not match the manifest")
