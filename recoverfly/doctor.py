"""`recoverfly doctor RUN_DIR`: validate a run directory, one line per problem.

It walks the run (and its studies) and checks what each output must hold: a dataset's manifest,
checksums and lines; a training directory's finished state and a policy checkpoint that loads,
with finite weights; an evaluation's files, that metrics.json is what episodes.jsonl gives, and
that every requested episode was played (from the evaluation's own config.yaml). Read-only.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from recoverfly.errors import MissingPrerequisite, UserError

SKIP = {"policy", "checkpoint", "tokenizer", "report", "tensorboard", "figures"}  # checked with their parent


def doctor(run_dir: Path) -> tuple[list[str], int]:
    """(problems, number of directories checked) of the run directory."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise MissingPrerequisite(f"{run_dir} is not a directory: give a run directory (e.g. runs/tiny)")
    problems: list[str] = []
    checked = 0
    for d in [run_dir, *sorted(p for p in run_dir.rglob("*") if p.is_dir() and not SKIP & set(p.relative_to(run_dir).parts))]:
        found = _check_dir(d)
        if found is not None:
            checked += 1
            problems += found
    if checked == 0:
        problems.append(f"{run_dir}: holds no dataset, training or evaluation output of recoverfly")
    return problems, checked


def _check_dir(d: Path) -> list[str] | None:
    """The problems of one output directory, or None if it is none of the project's outputs."""
    from recoverfly.rl.run_dir import META_FILE, STATE_FILE

    if (d / "manifest.json").is_file() and any(d.glob("*.jsonl")):
        from recoverfly.data.prepare import verify_dataset

        return verify_dataset(d)
    if (d / META_FILE).is_file() or (d / STATE_FILE).is_file():
        return check_training(d)
    if (d / "eval_meta.json").is_file() or (d / "episodes.jsonl").is_file():
        return check_evaluation(d)
    return None


def _own_config(d: Path):
    """The config an output directory was made with (its config.yaml), or None."""
    from recoverfly.config import CONFIG_FILE, load_config

    path = d / CONFIG_FILE
    if not path.is_file():
        return None
    return load_config(str(path))


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, ValueError):
        raise UserError(f"{path}: damaged (not valid JSON)") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: damaged (not a JSON object)")
    return data


# -- training directories (init/, stage1/, stage2/) -----------------------------------------------

def check_training(d: Path) -> list[str]:
    from recoverfly.rl.loop import UNREADABLE, state_meta
    from recoverfly.rl.run_dir import CHECKPOINT_DIR, META_FILE, POLICY_DIR, STATE_FILE

    problems: list[str] = []
    complete = False
    if (d / META_FILE).is_file():
        try:
            complete = _read_json(d / META_FILE).get("complete") is True
        except UserError as exc:
            problems.append(str(exc))
    if (d / STATE_FILE).is_file() and state_meta(d) == UNREADABLE:
        problems.append(f"{d / STATE_FILE}: cannot read the resume checkpoint (damaged)")
    if not complete:
        problems.append(f"{d}: unfinished (no finished {META_FILE}); re-run its command with --resume")
    try:
        cfg = _own_config(d)
    except UserError as exc:
        problems.append(str(exc))
        cfg = None
    for sub in (POLICY_DIR, CHECKPOINT_DIR):
        if (d / sub).exists() or (sub == POLICY_DIR and complete):
            problems += check_checkpoint(d / sub, cfg)
    return problems


def check_checkpoint(path: Path, cfg) -> list[str]:
    """A policy directory loads (with the config its run saved) and its weights are finite."""
    from recoverfly.policy.checkpoint import is_checkpoint, load_policy

    if not is_checkpoint(path):
        return [f"{path}: missing or incomplete policy checkpoint"]
    try:
        if cfg is not None:
            policy = load_policy(path, cfg)
            tensors = policy.state_dict().items()
        else:  # no config saved beside it: the weights alone
            from safetensors.torch import load_file

            tensors = {k: v for f in sorted(path.glob("*.safetensors")) for k, v in load_file(str(f)).items()}.items()
    except UserError as exc:
        return [str(exc)]
    except Exception as exc:  # a library's error on a damaged file
        return [f"{path}: does not load ({exc.__class__.__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"]
    bad = [name for name, t in tensors if t.is_floating_point() and not bool(t.isfinite().all())]
    if bad:
        return [f"{path}: non-finite weights ({', '.join(bad[:3])}{' ...' if len(bad) > 3 else ''})"]
    return []


# -- evaluation directories (eval/<policy>/) --------------------------------------------------------

def check_evaluation(d: Path) -> list[str]:
    from recoverfly.eval.metrics import aggregate, check_results, read_jsonl, read_metrics

    problems: list[str] = []
    if (d / "eval_meta.json").is_file():
        try:
            _read_json(d / "eval_meta.json")
        except UserError as exc:
            problems.append(str(exc))
    else:
        problems.append(f"{d / 'eval_meta.json'}: missing")
    try:
        rows = read_jsonl(d / "episodes.jsonl")
    except UserError as exc:
        return problems + [str(exc)]
    try:
        check_results(rows)
    except UserError as exc:
        return problems + [f"{d / 'episodes.jsonl'}: {exc}"]
    try:
        metrics = read_metrics(d / "metrics.json")
    except UserError as exc:
        return problems + [f"{exc}; re-run the same evaluate to rebuild it"]
    seeds = sorted({int(s) for entry in metrics.values() if isinstance(entry, dict)
                    for s in entry.get("per_seed", {})})
    rows_in = [r for r in rows if _split_name(r["split"]) in metrics]
    if _normalised(aggregate(rows_in, seeds)) != _normalised(metrics):
        problems.append(f"{d / 'metrics.json'}: does not match episodes.jsonl; re-run the same evaluate to rebuild it")
    problems += _missing_episodes(d, rows)
    return problems


def _split_name(split: str) -> str:
    from recoverfly.eval.metrics import canonical_split

    try:
        return canonical_split(split)
    except UserError:
        return split


def _normalised(value):
    """JSON round trip, NaN-safe comparison of metrics dicts."""
    if isinstance(value, float) and math.isnan(value):
        return "nan"
    if isinstance(value, dict):
        return {str(k): _normalised(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_normalised(v) for v in value]
    return value


def _missing_episodes(d: Path, rows: list[dict]) -> list[str]:
    """Requested (episode, seed) pairs without a result, from the evaluation's config.yaml."""
    from recoverfly.sim.records import EVAL_SPLITS
    from recoverfly.data.prepare import load_dataset
    from recoverfly.eval.evaluate import eval_splits

    try:
        cfg = _own_config(d)
    except UserError as exc:
        return [str(exc)]
    if cfg is None:
        return []
    try:
        dataset = load_dataset(cfg)
    except UserError:
        return []  # the dataset is checked on its own; nothing to count against here
    want = set()
    for split in eval_splits(cfg):
        episodes = dataset.split(EVAL_SPLITS[split])
        if cfg.eval.max_episodes:
            episodes = episodes[: cfg.eval.max_episodes]
        want |= {(ep.id, seed) for seed in cfg.eval.seeds for ep in episodes}
    missing = want - {(r["episode_id"], int(r["seed"])) for r in rows}
    if missing:
        return [f"{d}: incomplete evaluation, {len(missing)} of {len(want)} episodes missing; "
                "re-run the same evaluate to finish it"]
    return []
