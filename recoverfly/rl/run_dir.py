"""The run directory's conventions for trained policies: names, fingerprints, completeness.

`init/` (behaviour cloning) and `stage1/`, `stage2/` (RL) each hold `policy/` once complete,
`train_meta.json` (the config hash they were trained with; `complete`), `log.jsonl` and, while
running, `train_state.pt` (resume) and `checkpoint/` (the last epoch's policy). A stage's
fingerprint chains its own config hash with that of the policy it started from, so retraining
anything upstream makes everything downstream stale. `--init` and `--policy` name either such
a directory or a policy directory itself (`resolve_checkpoint`).

Pretraining, training, evaluation and the CLI import these names from here, not from each other.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

from recoverfly.config import RecoverflyConfig
from recoverfly.errors import MissingPrerequisite
from recoverfly.io import write_json

INIT_DIR = "init"
POLICY_DIR = "policy"
CHECKPOINT_DIR = "checkpoint"  # the policy after the last saved epoch of a stage still running
META_FILE = "train_meta.json"
POOL_FILE = "replay_pool.json"
LOG_FILE = "log.jsonl"
STATE_FILE = "train_state.pt"
CHECKPOINT_ORDER = ("stage2", "stage1", INIT_DIR)  # newest first

PRETRAIN_SECTIONS = ("run", "data", "sim", "events", "prompt", "policy", "bc")
STAGE_SECTIONS = ("run", "data", "sim", "events", "reward", "prompt", "policy", "ppo", "replay", "curriculum", "kl")


def stage_name(stage: int) -> str:
    return f"stage{stage}"


def pretrain_dir(cfg: RecoverflyConfig, out: Path | None = None) -> Path:
    return Path(out) if out else cfg.run_dir / INIT_DIR


def stage_dirs(cfg: RecoverflyConfig, stage: int, init: Path | None, out: Path | None) -> tuple[Path, Path]:
    """(where the stage starts from, where it writes): `init/` -> stage1 -> stage2 by default."""
    default_init = cfg.run_dir / (INIT_DIR if stage == 1 else stage_name(1))
    return Path(init) if init else default_init, Path(out) if out else cfg.run_dir / stage_name(stage)


# Training reads the train split alone, whose episodes do not depend on the test splits'
# sizes (each split has its own per-episode seeds): runs that differ only in them (`claims`
# and `default`) share their initial policy and RL stages.
TEST_SIZE_KEYS = {"data": ("test_seen", "test_unseen_map", "test_unseen_object")}


def pretrain_hash(cfg: RecoverflyConfig) -> str:
    """Behaviour cloning of the full model places no adapter: `policy.lora.layers` (where RL's
    adapter goes) is then left out, so RL variants that differ in it share one initial policy."""
    without = dict(TEST_SIZE_KEYS)
    if cfg.bc.train == "full":
        without["policy"] = ("lora.layers",)
    return cfg.section_hash(*PRETRAIN_SECTIONS, without=without)


def stage_hash(cfg: RecoverflyConfig) -> str:
    return cfg.section_hash(*STAGE_SECTIONS, without=TEST_SIZE_KEYS)


def is_complete(out: Path, meta: dict) -> bool:
    """Whether `out` holds a finished policy trained with exactly this meta."""
    path = Path(out) / META_FILE
    if not path.is_file() or not (Path(out) / POLICY_DIR).is_dir():
        return False
    done = json.loads(path.read_text())
    return done.get("complete") is True and all(done.get(k) == v for k, v in meta.items())


def fingerprint(checkpoint: Path) -> str | None:
    """The config hash the checkpoint's stage was trained with (stale-output detection)."""
    for d in (Path(checkpoint), Path(checkpoint).parent):
        if (d / META_FILE).is_file():
            done = json.loads((d / META_FILE).read_text())
            return done.get("fingerprint", done.get("config"))
    return None


def mark_pretrained(out: Path, meta: dict) -> None:
    """Mark `init/` complete: its fingerprint is its config hash (it starts from nothing)."""
    write_json(Path(out) / META_FILE, {**meta, "complete": True})


def finish_meta(out: Path, meta: dict) -> None:
    """Mark a stage complete; its fingerprint covers its config *and* what it started from,
    so retraining anything upstream makes everything downstream stale."""
    chain = hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()[:16]
    write_json(Path(out) / META_FILE, {**meta, "complete": True, "fingerprint": chain})


def clear_stage(out: Path) -> None:
    """Remove what an interrupted stage of another config left (only the files a stage writes)."""
    for name in (STATE_FILE, LOG_FILE, POOL_FILE, META_FILE):
        (out / name).unlink(missing_ok=True)
    shutil.rmtree(out / CHECKPOINT_DIR, ignore_errors=True)


def resolve_checkpoint(path: Path, command: str) -> Path:
    """A stage directory (holding `policy/`) or a policy directory itself."""
    # Imported here: policy.checkpoint loads torch, which `evaluate --policy expert` never needs.
    from recoverfly.policy.checkpoint import is_checkpoint

    path = Path(path)
    for candidate in (path / POLICY_DIR, path):
        if is_checkpoint(candidate):
            return candidate
    raise MissingPrerequisite(f"no policy checkpoint at {path}: run `{command}` first")


def newest_checkpoint(cfg: RecoverflyConfig) -> Path:
    """The newest of RUN_DIR/stage2, stage1, init."""
    for name in CHECKPOINT_ORDER:
        try:
            return resolve_checkpoint(cfg.run_dir / name, "")
        except MissingPrerequisite:
            continue
    raise MissingPrerequisite(
        f"no policy checkpoint in {cfg.run_dir} (looked for stage2, stage1, init): run `recoverfly pretrain` first"
    )


def policy_name(checkpoint: Path) -> str:
    """What a checkpoint is called in `eval/`: RUN/stage1/policy -> stage1."""
    checkpoint = Path(checkpoint)
    return checkpoint.parent.name if checkpoint.name == POLICY_DIR else checkpoint.name
