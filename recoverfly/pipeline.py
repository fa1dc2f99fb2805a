"""Whole studies: `recoverfly pipeline`, `recoverfly study` and `recoverfly report`.

Every step is skipped when its output exists with the same config hash (each command checks
its own), so an interrupted pipeline resumes and a changed config re-runs only what depends
on it.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import yaml

from recoverfly.config import PRESETS_DIR, RecoverflyConfig
from recoverfly.errors import ConfigError, MissingPrerequisite, UserError
from recoverfly.io import atomic_dir, make_output_dir, output_errors, output_lock, waiting_for_locks, write_json
from recoverfly.experiments import experiment, mark_experiment, same_experiment, share, write_seed_listing
from recoverfly.jobs import run_at_once

STUDIES_DIR = PRESETS_DIR / "studies"
BASELINES = ("expert", "random", "fixed")


def evaluate_fresh(cfg: RecoverflyConfig, policy: str, out: Path, progress: bool = True) -> dict:
    """Evaluate, replacing results that another config or policy left in `out`."""
    from recoverfly.eval.evaluate import evaluate

    try:
        return evaluate(cfg, policy=policy, out=out, progress=progress).metrics
    except UserError as exc:
        if "holds results of another evaluation" not in str(exc):
            raise
        shutil.rmtree(out)
        return evaluate(cfg, policy=policy, out=out, progress=progress).metrics


def add_to_card(stage_dir: Path, metrics: dict) -> None:
    """The policy's model card (and its metrics.json) shows this evaluation."""
    from recoverfly.policy.card import add_evaluation
    from recoverfly.rl.run_dir import resolve_checkpoint

    add_evaluation(resolve_checkpoint(stage_dir, "recoverfly pipeline"), metrics)


def train_stages(cfg: RecoverflyConfig, run_dir: Path, init: Path, progress: bool = True) -> Path:
    """Stage 1 (and stage 2 unless the config is single-stage); returns the final stage dir."""
    from recoverfly.rl.trainer import train_stage

    final = train_stage(cfg, 1, init=init, out=run_dir / "stage1", resume=True, restart_stale=True, progress=progress)
    if cfg.curriculum.stage2 is not None:
        final = train_stage(cfg, 2, init=final, out=run_dir / "stage2", resume=True, restart_stale=True,
                            progress=progress)
    return final


def seed_dir(cfg: RecoverflyConfig, run_dir: Path, seed: int) -> Path:
    """Where training seed `seed` of a run lives: the run's own directory for `run.seed` (so
    single-seed runs keep their paths and stay valid), `RUN/seed<S>/` for any other."""
    return Path(run_dir) if seed == cfg.run.seed else Path(run_dir) / f"seed{seed}"


@dataclass(frozen=True)
class SeedRun:
    """One training seed of one variant: trained from `init` into `run_dir`, then evaluated."""

    cfg: RecoverflyConfig  # run.seed is the training seed
    run_dir: Path
    init: Path


def train_seed(job: SeedRun, progress: bool = True) -> None:
    """Train a seed's stages and evaluate its final policy (a `run_at_once` job)."""
    final = train_stages(job.cfg, job.run_dir, job.init, progress)
    add_to_card(final, evaluate_fresh(job.cfg, str(final), job.run_dir / "eval" / "final", progress))


def train_and_evaluate(variants: list[tuple[RecoverflyConfig, Path]], init: Path, root: Path, jobs: int = 1) -> None:
    """Every training seed of every RL variant `(cfg, run_dir)` from the same initial policy,
    each trained and evaluated into its own directory (skipped when up to date, resumed when
    interrupted), `jobs` of them at once (`run.jobs`); `train_seeds.json` lists each variant's
    seeds for the report. A variant whose experiment the run directory `root` already holds
    finished, or that an earlier variant of `variants` is, trains nothing: its
    `train_seeds.json` lists that one's seeds (`recoverfly.experiments`)."""
    if jobs > 1 and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise ConfigError("run.jobs > 1 under torchrun: the ranks train one run together; set run.jobs=1")
    own: dict[str, tuple[RecoverflyConfig, Path]] = {}  # key -> the variant that trains it
    shared = []
    for cfg, run_dir in variants:
        exp = experiment(cfg)
        source = same_experiment(exp, run_dir, root)
        if source is not None:
            share(exp, run_dir, source)
        elif exp.key in own:
            shared.append((exp, run_dir, own[exp.key][1]))  # shared once that one is trained
        else:
            mark_experiment(exp, run_dir, None)
            own[exp.key] = (cfg, run_dir)
    runs = [SeedRun(cfg if seed == cfg.run.seed else cfg.with_overrides({"run.seed": seed}),
                    seed_dir(cfg, run_dir, seed), init)
            for cfg, run_dir in own.values() for seed in cfg.run.training_seeds]
    run_at_once(train_seed, runs, jobs, [os.path.relpath(job.run_dir, root) for job in runs])
    for cfg, run_dir in own.values():
        write_seed_listing(run_dir, {str(s): seed_dir(cfg, run_dir, s) for s in cfg.run.training_seeds})
    for exp, run_dir, source in shared:
        share(exp, run_dir, source)


def run_pipeline(cfg: RecoverflyConfig) -> Path:
    """prepare-data -> pretrain -> (train 1 -> train 2 -> evaluate) per training seed ->
    evaluate the baselines and the initial policy -> report."""
    from recoverfly.data.prepare import prepare_data
    from recoverfly.rl.bc import pretrain

    run_dir = make_output_dir(cfg.run_dir)
    with output_lock(run_dir, "pipeline"):
        cfg.save(run_dir)
        prepare_data(cfg)
        init = pretrain(cfg, resume=True, restart_stale=True)
        train_and_evaluate([(cfg, run_dir)], init, run_dir, cfg.run.jobs)
        for name in BASELINES:
            evaluate_fresh(cfg, name, run_dir / "eval" / name)
        _start_from(_init_evaluations(run_dir), run_dir / "eval" / "init")
        add_to_card(init, evaluate_fresh(cfg, str(init), run_dir / "eval" / "init"))
        build_report(cfg, "all", [run_dir], run_dir / "report")
    return run_dir / "report" / "report.md"


def load_study(name: str) -> dict:
    path = STUDIES_DIR / f"{name}.yaml"
    if not path.is_file():
        names = sorted(p.stem for p in STUDIES_DIR.glob("*.yaml"))
        raise ConfigError(f"--study {name!r}: unknown study; studies: {', '.join(names)}")
    return yaml.safe_load(path.read_text())


def run_study(cfg: RecoverflyConfig, study: str) -> Path:
    """Every variant of a study from the run's shared dataset and initial policy."""
    spec = load_study(study)
    study_dir = make_output_dir(cfg.run_dir / "studies" / study)
    with output_lock(study_dir, f"study {study}"):
        return _run_study(cfg, study, spec, study_dir)


def _run_study(cfg: RecoverflyConfig, study: str, spec: dict, study_dir: Path) -> Path:
    """`run_study` with the study directory locked."""
    from recoverfly.data.prepare import prepare_data
    from recoverfly.rl.bc import pretrain

    with waiting_for_locks():  # shared with a pipeline that may be writing them now
        prepare_data(cfg)
        init = pretrain(cfg, resume=True, restart_stale=True)
    cfg.save(study_dir)
    variants = []
    for variant in spec["variants"]:
        vdir = study_dir / variant["name"]
        # A study's `set` holds what all its variants share (the sweep's training semantics)
        vcfg = cfg.with_overrides({**spec.get("set", {}), **variant["set"], "run.dir": str(vdir),
                                   "data.dir": str(cfg.data_dir)})
        variants.append((vcfg, make_output_dir(vdir)))
    train_and_evaluate(variants, init, cfg.run_dir, cfg.run.jobs)
    # Last, so that a pipeline running alongside has usually evaluated the same policy by then.
    init_eval = study_dir / "init" / "eval" / "init"
    _start_from(_init_evaluations(cfg.run_dir), init_eval)
    evaluate_fresh(cfg, str(init), init_eval)
    kind = spec.get("kind", study)  # a study's layout: its own name, or `kind` (val_sweep is a sweep)
    write_json(study_dir / "study.json", {"study": study, "kind": kind, "train_seeds": cfg.run.training_seeds,
                                          "variants": [{"name": v["name"], "label": v.get("label", v["name"]),
                                                        "components": v.get("components", {})}
                                                       for v in spec["variants"]]})
    build_report(cfg, kind, [study_dir], study_dir / "report")
    return study_dir


def _init_evaluations(root: Path) -> list[Path]:
    """Where a run directory's evaluations of its initial policy live: the pipeline's, then
    each study's."""
    return [Path(root) / "eval" / "init", *sorted((Path(root) / "studies").glob("*/init/eval/init"))]


def _start_from(done: list[Path], out: Path) -> None:
    """Seed `out` with the first evaluation of the same initial policy already done (the
    pipeline's or another study's): `evaluate` then plays only what is missing, or starts over
    if its protocol differs."""
    ready = [d for d in done if d != out and (d / "eval_meta.json").is_file()]
    if not out.exists() and ready:
        with atomic_dir(out) as tmp:  # a kill leaves no half copy that evaluate would take for done
            shutil.copytree(ready[0], tmp, dirs_exist_ok=True)


def build_report(cfg: RecoverflyConfig, kind: str, run_dirs: list[Path], out: Path | None,
                 console=None) -> list[Path]:
    """Write the report; with no run directories, read the preset's default locations."""
    from recoverfly.report.build import REPORT_KINDS, report

    if kind not in REPORT_KINDS:
        raise UserError(f"report {kind!r}: allowed kinds are {', '.join(REPORT_KINDS)}")
    study = kind if kind in ("ablations", "sampling", "ppo", "sweep") else None
    if not run_dirs:
        if kind == "replay":
            study = "ablations"  # failure replay's own comparison: ablation IDs 1 -> 2
        run_dirs = [cfg.run_dir / "studies" / study] if study else [cfg.run_dir]
    for d in run_dirs:
        if not Path(d).is_dir():
            hint = f"recoverfly study --study {study}" if study else "recoverfly pipeline"
            raise MissingPrerequisite(f"{d} does not exist: run `{hint}` first")
    out_dir = make_output_dir(Path(out) if out else cfg.run_dir / "report")
    with output_lock(out_dir, "report"), output_errors(out_dir):
        cfg.save(out_dir)
        return report(kind, [Path(d) for d in run_dirs], out_dir, console=console,
                      seeds=[str(s) for s in cfg.eval.seeds], rare_threshold=cfg.curriculum.rare_threshold)
