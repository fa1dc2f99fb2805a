"""`recoverfly evaluate`: closed-loop evaluation with TravelUAV metrics, resumable.

Results are appended to `episodes.jsonl` one line per finished episode, so an interrupted run
skips what is already there; `metrics.json` is recomputed from all lines at the end.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from recoverfly.config import RecoverflyConfig
from recoverfly.sim.records import EVAL_SPLITS, TEST_SPLITS
from recoverfly.data.prepare import load_dataset
from recoverfly.errors import DataError, UserError
from recoverfly.eval.agents import BASELINES, Agent, make_agent
from recoverfly.eval.metrics import aggregate, check_results, metrics_bytes, write_metrics
from recoverfly.eval.runner import Job, episode_rules, longest_first, run_jobs
from recoverfly.io import append_line, make_output_dir, output_errors, output_lock, write_json, write_text
from recoverfly.progress import Bars
from recoverfly.sim.events import PAPER_RULES


@dataclass
class EvalResult:
    metrics: dict
    out_dir: Path
    name: str  # the evaluated policy's name (a baseline's, or its checkpoint directory's)
    played: dict | None = None  # {"episodes", "env_steps", "seconds"} of the episodes this call played


def eval_splits(cfg: RecoverflyConfig) -> list[str]:
    """`all` is the three test splits (the paper's tables); `val` is asked for by name."""
    return list(TEST_SPLITS) if cfg.eval.split == "all" else [cfg.eval.split]


def protocol_hash(cfg: RecoverflyConfig) -> str:
    """What changes an episode's outcome: the world, the events, the prompt and the decoding.
    Seeds, splits, caps and batch sizes only choose *which* episodes run, so adding a seed
    extends an evaluation instead of invalidating it."""
    e = cfg.eval
    outcome = {"osr_mode": e.osr_mode, "greedy": e.greedy, "temperature": e.temperature,
               "fixed_command": e.fixed_command, "start_jitter_m": e.start_jitter_m,
               "base": cfg.section_hash("sim", "events", "prompt")}
    # The episode rules enter only where they differ from the paper's, so that evaluations made
    # before they were options (all with the paper's rules) keep their hash.
    paper = asdict(PAPER_RULES)
    outcome.update({k: v for k, v in asdict(episode_rules(cfg)).items() if k != "oracle" and v != paper[k]})
    return hashlib.sha256(json.dumps(outcome, sort_keys=True).encode()).hexdigest()[:16]


def _read_done(path: Path) -> list[dict]:
    """Lines already written; a torn last line (killed mid-write) is dropped and rewritten."""
    if not path.is_file():
        return []
    lines = path.read_bytes().splitlines(keepends=True)
    done: list[dict] = []
    for lineno, line in enumerate(lines, start=1):
        try:
            record = json.loads(line.decode("utf-8"))
        except ValueError:  # JSON or UTF-8
            if lineno == len(lines):
                break
            raise DataError(f"{path}: line {lineno}: not valid JSON; delete the file to re-run") from None
        if not isinstance(record, dict):
            raise DataError(f"{path}: line {lineno}: not an episode result; delete the file to re-run")
        done.append(record)
    if len(done) != len(lines) or (lines and not lines[-1].endswith(b"\n")):
        write_text(path, "".join(json.dumps(d, sort_keys=True) + "\n" for d in done))
    return done


def _resolved(policy: str) -> str:
    """A checkpoint directory by its resolved path; a baseline name (or a path not there) as is."""
    return str(Path(policy).resolve()) if policy not in BASELINES and Path(policy).exists() else policy


def policy_key(policy: str | None, agent: Agent) -> str:
    """How eval_meta.json names the policy: a baseline by name, a checkpoint directory by its
    resolved path, so `--out /tmp/x` and, from /tmp, `--out x` are the same evaluation."""
    return _resolved(str(policy)) if policy else agent.name


def _same_meta(old: dict, meta: dict) -> bool:
    """Equal, or equal once a relative policy path that an older version stored is resolved
    (from the current directory), so existing evaluations are not played again."""
    policy = old.get("policy")
    return old == meta or (isinstance(policy, str) and {**old, "policy": _resolved(policy)} == meta)


def _check_meta(out_dir: Path, meta: dict) -> None:
    """Refuse to mix results of another policy or protocol into one directory."""
    path = out_dir / "eval_meta.json"
    if path.is_file():
        old = _read_meta(path)
        if not _same_meta(old, meta):
            changed = sorted(k for k in set(old) | set(meta) if old.get(k) != meta.get(k))
            raise UserError(
                f"{out_dir} holds results of another evaluation ({', '.join(changed)} differ): "
                "use another --out or delete that directory"
            )
        if old == meta:
            return
    write_json(path, meta)


def _read_meta(path: Path) -> dict:
    try:
        old = json.loads(path.read_bytes().decode("utf-8"))
    except ValueError:
        raise DataError(f"{path}: damaged (not valid JSON); delete {path.parent} to re-run the evaluation") from None
    if not isinstance(old, dict):
        raise DataError(f"{path}: damaged (not a JSON object); delete {path.parent} to re-run the evaluation")
    return old


def eval_jobs(cfg: RecoverflyConfig, dataset) -> list[Job]:
    """(episode, seed) for every configured split and evaluation seed (the first
    `eval.max_episodes` episodes of each split, when set)."""
    jobs = []
    for split in eval_splits(cfg):
        episodes = dataset.split(EVAL_SPLITS[split])
        if cfg.eval.max_episodes:
            episodes = episodes[: cfg.eval.max_episodes]
        jobs += [(ep, seed) for seed in cfg.eval.seeds for ep in episodes]
    return jobs


def evaluate(
    cfg: RecoverflyConfig,
    policy: str | None = None,
    out: Path | None = None,
    agent: Agent | None = None,
    progress: bool = True,
) -> EvalResult:
    """Evaluate one policy on the configured splits and seeds; write episodes.jsonl and metrics.json."""
    dataset = load_dataset(cfg)
    splits = eval_splits(cfg)
    for split in splits:  # a split the dataset lacks (val of an older one) fails before anything is written
        dataset.split(EVAL_SPLITS[split])
    agent = agent or make_agent(cfg, policy)
    out_dir = make_output_dir(Path(out) if out else cfg.run_dir / "eval" / agent.name)
    with output_lock(out_dir, "evaluate"):
        cfg.save(out_dir)
        return _evaluate_into(cfg, policy, out_dir, agent, progress, dataset)


def _evaluate_into(cfg: RecoverflyConfig, policy: str | None, out_dir: Path, agent: Agent, progress: bool,
                   dataset) -> EvalResult:
    """`evaluate` with the output directory locked."""
    seeds = list(cfg.eval.seeds)
    _check_meta(
        out_dir,
        {
            "policy": policy_key(policy, agent),
            "policy_config": getattr(agent, "fingerprint", None),
            "data": cfg.section_hash("data"),
            "protocol": protocol_hash(cfg),
            # results without trajectories cannot serve a run that wants them (the key only when on,
            # so evaluations made before the option keep their meta)
            **({"trajectories": True} if cfg.eval.save_trajectories else {}),
        },
    )

    jobs = eval_jobs(cfg, dataset)
    wanted = {(ep.id, seed) for ep, seed in jobs}

    episodes_path = out_dir / "episodes.jsonl"
    done = _read_done(episodes_path)
    try:
        check_results(done)
    except DataError as exc:
        raise DataError(f"{episodes_path}: {exc}; delete the file to re-run") from None
    done = [d for d in done if (d["episode_id"], d["seed"]) in wanted]
    have = {(d["episode_id"], d["seed"]) for d in done}
    todo = [job for job in jobs if (job[0].id, job[1]) not in have]

    metrics_path = out_dir / "metrics.json"
    played = None
    if todo:
        with output_errors(episodes_path), episodes_path.open("a") as fh, Bars(progress) as bars:
            bar = bars.add(f"evaluate {out_dir.name}", len(jobs), len(have))  # the directory the results land in

            def on_result(line: dict) -> None:
                append_line(fh, json.dumps(line, sort_keys=True) + "\n")
                done.append(line)
                bars.advance(bar)

            start, before = time.perf_counter(), len(done)
            run_jobs(cfg, agent, longest_first(todo), on_result)
            played = {"episodes": len(done) - before, "env_steps": sum(d["steps"] for d in done[before:]),
                      "seconds": time.perf_counter() - start}

    # The requested splits, seeds and episodes only, even where the directory holds more;
    # metrics.json is rewritten only when it differs (an up-to-date evaluation writes nothing).
    metrics = aggregate(done, seeds)
    if not metrics_path.is_file() or metrics_path.read_bytes() != metrics_bytes(metrics):
        write_metrics(metrics_path, metrics)
    return EvalResult(metrics, out_dir, agent.name, played)
