"""The `recoverfly` command line: parse options, load the config, call one function.

Heavy libraries (torch, transformers, pybullet) are imported inside the commands, so that
`--help` and `config show` stay instant. User errors (`UserError`) become one line on stderr
and exit code 2; nothing here prints a traceback for bad input.
"""

from __future__ import annotations

import functools
import json
import sys
import time
from pathlib import Path
from typing import Callable, Optional

import typer

from recoverfly.errors import UserError

app = typer.Typer(
    help="Failure-aware RL post-training of UAV vision-language-action policies (RecoverFly).",
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
    add_completion=False,
)
config_app = typer.Typer(help="Inspect the resolved configuration.", no_args_is_help=True)
bench_app = typer.Typer(help="Speed benchmarks that print measured figures.", no_args_is_help=True)
app.add_typer(config_app, name="config")
app.add_typer(bench_app, name="bench")

def _version(value: bool) -> None:
    if value:
        from recoverfly import __version__

        typer.echo(f"recoverfly {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="print the version and exit"),
) -> None:
    """Failure-aware RL post-training of UAV vision-language-action policies (RecoverFly)."""


PRESETS = sorted(p.stem for p in (Path(__file__).parent / "presets").glob("*.yaml"))  # without importing config
STUDY_NAMES = sorted(p.stem for p in (Path(__file__).parent / "presets" / "studies").glob("*.yaml"))
ConfigOpt = typer.Option(None, "-c", "--config", metavar=f"[{'|'.join(PRESETS)}|PATH]",
                         help="preset name or YAML path (default: default)")
SetOpt = typer.Option(None, "--set", help="override: section.key=value (repeatable)")
SPLIT_METAVAR = "[seen|unseen-map|unseen-object|all|val]"
PolicyOpt = typer.Option(None, "--policy", metavar="[expert|random|fixed|DIR]",
                         help="a baseline or a policy checkpoint directory (default: newest of stage2, stage1, init)")


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code=2)


def user_errors(fn: Callable) -> Callable:
    """Turn UserError into one clear line and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except UserError as exc:
            _fail(str(exc))
        except OSError as exc:  # a write the file system refused: full disk, read-only, a file in the way
            from recoverfly.io import OUTPUT_ERRNOS, describe_os_error

            if exc.errno not in OUTPUT_ERRNOS:
                raise
            _fail(describe_os_error(exc))
        except KeyboardInterrupt:
            typer.echo("interrupted; re-run the same command to resume", err=True)
            raise typer.Exit(code=130)

    return wrapper


def _load(config: Optional[str], overrides: Optional[list[str]], extra: dict | None = None):
    from recoverfly.config import load_config

    cfg = load_config(config, overrides)
    if extra:
        cfg = cfg.with_overrides({k: v for k, v in extra.items() if v is not None})
    return cfg


def _seeds(text: Optional[str], option: str = "--seeds", example: str = "1,42,12345") -> Optional[list[int]]:
    if text is None:
        return None
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise UserError(f"{option} {text!r}: expected comma-separated integers, e.g. {example}") from None
    if not seeds:
        raise UserError(f"{option}: give at least one seed")
    if len(set(seeds)) != len(seeds):
        raise UserError(f"{option} {text!r}: a seed is repeated")
    return seeds


TrainSeedsOpt = typer.Option(None, "--train-seeds", help="RL training seeds, e.g. 0,1,2: every RL variant trained "
                             "once per seed from the same initial policy (= --set run.train_seeds=[...]; "
                             "default: the preset's, else run.seed)")


def _train_seeds(text: Optional[str]) -> Optional[list[int]]:
    return _seeds(text, "--train-seeds", "0,1,2")


# -- config ----------------------------------------------------------------------------

@config_app.command("show")
@user_errors
def config_show(config: Optional[str] = ConfigOpt, set_: Optional[list[str]] = SetOpt) -> None:
    """Print the resolved, validated config as YAML."""
    typer.echo(_load(config, set_).to_yaml(), nl=False)


# -- data ------------------------------------------------------------------------------

@app.command("prepare-data")
@user_errors
def prepare_data_cmd(
    config: Optional[str] = ConfigOpt,
    set_: Optional[list[str]] = SetOpt,
    out: Optional[Path] = typer.Option(None, "--out", help="dataset directory (same as --set data.dir=PATH)"),
    force: bool = typer.Option(False, "--force", help="rebuild even if the dataset is up to date"),
) -> None:
    """Generate the TravelUAV-like dataset (manifest + one JSONL per split)."""
    from recoverfly.data.prepare import prepare_data

    cfg = _load(config, set_, {"data.dir": str(out) if out else None})
    path = prepare_data(cfg, force=force)
    typer.echo(f"dataset ready: {path}")


# -- policy ----------------------------------------------------------------------------

@app.command("pretrain")
@user_errors
def pretrain_cmd(
    config: Optional[str] = ConfigOpt,
    set_: Optional[list[str]] = SetOpt,
    out: Optional[Path] = typer.Option(None, "--out", help="checkpoint directory (default RUN_DIR/init)"),
    resume: bool = typer.Option(False, "--resume", help="continue an interrupted run"),
) -> None:
    """Behaviour cloning on the expert demonstrations: the initial policy."""
    from recoverfly.rl.bc import pretrain

    cfg = _load(config, set_)
    t0 = time.perf_counter()
    path = pretrain(cfg, out=out, must_resume=resume)
    typer.echo(f"initial policy: {path}")
    typer.echo(f"wall time: {time.perf_counter() - t0:.0f} s")


def _train(stage: int, config, set_, init, out, resume) -> None:
    from recoverfly.rl.trainer import train_stage

    if stage not in (1, 2):
        raise UserError(f"--stage {stage}: allowed values are 1 and 2")
    cfg = _load(config, set_)
    path = train_stage(cfg, stage=stage, init=init, out=out, must_resume=resume)
    typer.echo(f"stage {stage} policy: {path}")


InitOpt = typer.Option(None, "--init", help="policy to start from (default: RUN_DIR/init or RUN_DIR/stage1)")
OutOpt = typer.Option(None, "--out", help="output directory (default RUN_DIR/stage1 or RUN_DIR/stage2)")
ResumeOpt = typer.Option(False, "--resume", help="continue an interrupted run from its last checkpoint")


@app.command("train")
@user_errors
def train_cmd(
    stage: int = typer.Option(..., "--stage", metavar="[1|2]", help="curriculum stage"),
    config: Optional[str] = ConfigOpt,
    set_: Optional[list[str]] = SetOpt,
    init: Optional[Path] = InitOpt,
    out: Optional[Path] = OutOpt,
    resume: bool = ResumeOpt,
) -> None:
    """RecoverFly RL post-training of one curriculum stage."""
    _train(stage, config, set_, init, out, resume)


def _stage_alias(stage: int) -> Callable:
    """`train-stage1` / `train-stage2`: `train --stage N` with the stage fixed."""

    def alias(
        config: Optional[str] = ConfigOpt,
        set_: Optional[list[str]] = SetOpt,
        init: Optional[Path] = InitOpt,
        out: Optional[Path] = OutOpt,
        resume: bool = ResumeOpt,
    ) -> None:
        _train(stage, config, set_, init, out, resume)

    alias.__doc__ = f"Alias of `train --stage {stage}`."
    return user_errors(alias)


app.command("train-stage1")(_stage_alias(1))
app.command("train-stage2")(_stage_alias(2))


# -- evaluation ------------------------------------------------------------------------

@app.command("critic")
@user_errors
def critic_cmd(
    policy: Path = typer.Option(..., "--policy", metavar="DIR", help="a policy checkpoint or a run/stage directory"),
    config: Optional[str] = ConfigOpt,
    set_: Optional[list[str]] = SetOpt,
    split: str = typer.Option("val", "--split", metavar="[val|seen|unseen-map|unseen-object]",
                              help="whose tasks to play (each once)"),
    max_episodes: Optional[int] = typer.Option(None, "--max-episodes", help="only the first N tasks of the split"),
    as_json: bool = typer.Option(False, "--json", help="print the figures as JSON"),
) -> None:
    """The value head's explained variance on a split's tasks, sampled as in training."""
    from recoverfly.rl.critic_fit import critic_fit

    fit = critic_fit(_load(config, set_), policy, split, max_episodes)
    if as_json:
        typer.echo(json.dumps(fit, indent=2))
    else:
        typer.echo(f"{split}: {fit['episodes']} episodes, {fit['transitions']} steps, SR {fit['success_rate']:.1f}% "
                   f"(sampled); explained variance {fit['explained_variance']:.3f} of the lambda-returns, "
                   f"{fit['explained_variance_discounted']:.3f} of the discounted returns")


@app.command("evaluate")
@user_errors
def evaluate_cmd(
    config: Optional[str] = ConfigOpt,
    set_: Optional[list[str]] = SetOpt,
    policy: Optional[str] = PolicyOpt,
    split: Optional[str] = typer.Option(None, "--split", metavar=SPLIT_METAVAR,
                                        help="split(s) to evaluate: all = the three test splits; val = the validation split"),
    seeds: Optional[str] = typer.Option(None, "--seeds", help="comma-separated evaluation seeds, e.g. 1,42,12345"),
    out: Optional[Path] = typer.Option(None, "--out", help="output directory (default RUN_DIR/eval/<policy>)"),
    as_json: bool = typer.Option(False, "--json", help="print metrics.json to stdout instead of a table"),
    record: int = typer.Option(0, "--record", metavar="N", help="also write the first N episodes of each split "
                                                                "as videos (OUT/videos/), front camera + map"),
    record_format: str = typer.Option("gif", "--record-format", metavar="[gif|mp4]",
                                      help="video format of --record (mp4 needs imageio-ffmpeg)"),
) -> None:
    """Closed-loop evaluation: NE, SR, OSR, SPL on Full / Easy / Hard, mean and std over seeds."""
    from recoverfly.eval.evaluate import evaluate

    cfg = _load(config, set_, {"eval.split": split, "eval.seeds": _seeds(seeds)})
    agent = None
    if record:
        from recoverfly.eval.agents import make_agent
        from recoverfly.eval.record import check_format

        check_format(record_format)  # before a long evaluation, not after it
        agent = make_agent(cfg, policy)
    result = evaluate(cfg, policy=policy, out=out, progress=not as_json, agent=agent)
    if result.played:
        p = result.played
        typer.echo(f"played {p['episodes']} episodes, {p['env_steps']} env steps in {p['seconds']:.1f} s: "
                   f"{p['env_steps'] / max(p['seconds'], 1e-9):.0f} env steps/s ({cfg.eval.num_envs} env slots, "
                   f"{cfg.run.num_workers} workers, {cfg.eval.pipeline_stages} pipeline stage(s))", err=True)
    if record:
        from recoverfly.eval.record import record_episodes

        for path in record_episodes(cfg, agent, result.out_dir, record, record_format):
            typer.echo(f"recorded: {path}", err=as_json)  # stdout holds only the JSON with --json
    if as_json:
        typer.echo(json.dumps(result.metrics, indent=2))
    else:
        from rich.console import Console

        from recoverfly.report.render import print_metrics

        print_metrics(result.metrics, result.name, Console())


# -- studies and reports ---------------------------------------------------------------

@app.command("pipeline")
@user_errors
def pipeline_cmd(
    config: Optional[str] = ConfigOpt,
    set_: Optional[list[str]] = SetOpt,
    out: Optional[Path] = typer.Option(None, "--out", help="run directory (default runs/<preset>)"),
    seeds: Optional[str] = typer.Option(None, "--seeds", help="evaluation seeds, e.g. 1,42,12345"),
    train_seeds: Optional[str] = TrainSeedsOpt,
) -> None:
    """prepare-data -> pretrain -> (train stage 1 -> stage 2 -> evaluate) per training seed ->
    evaluate the baselines and the initial policy -> report, resumable."""
    from recoverfly.pipeline import run_pipeline

    cfg = _load(config, set_, {"run.dir": str(out) if out else None, "eval.seeds": _seeds(seeds),
                               "run.train_seeds": _train_seeds(train_seeds)})
    t0 = time.perf_counter()
    report = run_pipeline(cfg)
    typer.echo(f"report: {report}")
    typer.echo(f"wall time: {time.perf_counter() - t0:.0f} s")  # the study cost the README quotes


@app.command("study")
@user_errors
def study_cmd(
    study: str = typer.Option(..., "--study", metavar=f"[{'|'.join(STUDY_NAMES)}]", help="which study (recoverfly/presets/studies)"),
    config: Optional[str] = ConfigOpt,
    set_: Optional[list[str]] = SetOpt,
    seeds: Optional[str] = typer.Option(None, "--seeds", help="evaluation seeds"),
    train_seeds: Optional[str] = TrainSeedsOpt,
) -> None:
    """Run every variant of a study (once per training seed) from one shared dataset and initial policy."""
    from recoverfly.pipeline import run_study

    cfg = _load(config, set_, {"eval.seeds": _seeds(seeds), "run.train_seeds": _train_seeds(train_seeds)})
    t0 = time.perf_counter()
    path = run_study(cfg, study)
    typer.echo(f"study written: {path}")
    typer.echo(f"wall time: {time.perf_counter() - t0:.0f} s")


@app.command("report")
@user_errors
def report_cmd(
    kind: str = typer.Argument(..., metavar="[main|ablations|sampling|replay|ppo|sweep|all]", help="which report"),
    run_dirs: Optional[list[Path]] = typer.Argument(None, help="run or study directories"),
    config: Optional[str] = ConfigOpt,
    set_: Optional[list[str]] = SetOpt,
    out: Optional[Path] = typer.Option(None, "--out", help="report directory (default RUN_DIR/report)"),
) -> None:
    """Tables in the paper's layouts (terminal, Markdown, LaTeX, CSV) and PNG figures."""
    from rich.console import Console

    from recoverfly.pipeline import build_report

    cfg = _load(config, set_)
    paths = build_report(cfg, kind, run_dirs or [], out, console=Console())
    for p in paths:
        typer.echo(str(p))


@app.command("doctor")
@user_errors
def doctor_cmd(run_dir: Path = typer.Argument(..., help="run directory to check (e.g. runs/tiny)")) -> None:
    """Validate a run directory: dataset checksums, checkpoints load, evaluations complete.

    One line per problem on stdout; exit code 2 if there is any."""
    from recoverfly.doctor import doctor

    problems, checked = doctor(run_dir)
    for line in problems:
        typer.echo(line)
    if problems:
        raise typer.Exit(code=2)
    typer.echo(f"{run_dir}: ok ({checked} outputs checked)")


# -- benchmarks ------------------------------------------------------------------------

@bench_app.command("env")
@user_errors
def bench_env_cmd(config: Optional[str] = ConfigOpt, set_: Optional[list[str]] = SetOpt) -> None:
    """Env steps/s (1 process and 2 workers) and the bare camera render cost."""
    from recoverfly.bench import bench_env

    bench_env(_load(config, set_))


@bench_app.command("policy")
@user_errors
def bench_policy_cmd(config: Optional[str] = ConfigOpt, set_: Optional[list[str]] = SetOpt) -> None:
    """ms per policy step: our batched constrained decoder vs transformers' generate()."""
    from recoverfly.bench import bench_policy

    bench_policy(_load(config, set_))


@bench_app.command("evaluate")
@user_errors
def bench_evaluate_cmd(
    config: Optional[str] = ConfigOpt,
    set_: Optional[list[str]] = SetOpt,
    policy: Optional[str] = PolicyOpt,
    split: str = typer.Option("seen", "--split", metavar=SPLIT_METAVAR,
                              help="split(s) to play"),
    episodes: int = typer.Option(96, "--episodes", min=0, help="the first N episodes of each split (0: all)"),
    turns: int = typer.Option(2, "--turns", min=1, help="policy / replay turn pairs, alternated"),
) -> None:
    """evaluate's env steps/s with the policy in the loop against the same episodes replayed without it."""
    from recoverfly.bench import bench_evaluate

    cfg = _load(config, set_, {"eval.split": split, "eval.max_episodes": episodes or None})
    bench_evaluate(cfg, policy, turns=turns)


@bench_app.command("train")
@user_errors
def bench_train_cmd(config: Optional[str] = ConfigOpt, set_: Optional[list[str]] = SetOpt,
                    tasks: str = typer.Option("all", "--tasks", metavar="[all|first]",
                                              help="all: the train split's tasks in a seeded shuffle, over all its "
                                                   "scenes, as a stage draws them; first: its first 64 (one scene)"),
                    policy: Optional[str] = typer.Option(None, "--policy", metavar="DIR",
                                                         help="a policy checkpoint to start from, as train --init "
                                                              "(its episodes last as a stage's); default: a fresh, "
                                                              "untrained policy")) -> None:
    """Rollout env-steps/s, PPO update tokens/s and where the time goes."""
    from recoverfly.bench import BENCH_TRAIN_TASKS, bench_train

    if tasks not in BENCH_TRAIN_TASKS:
        raise UserError(f"--tasks {tasks!r}: expected one of {', '.join(BENCH_TRAIN_TASKS)}")
    bench_train(_load(config, set_), tasks=tasks, policy_dir=policy)


@bench_app.command("pretrain")
@user_errors
def bench_pretrain_cmd(config: Optional[str] = ConfigOpt, set_: Optional[list[str]] = SetOpt,
                       episodes: int = typer.Option(16, "--episodes", min=1, help="train episodes to render and clone")) -> None:
    """Demonstration rendering and BC step speed, FLOP/s against the matmul peak, time shares."""
    from recoverfly.bench import bench_pretrain

    bench_pretrain(_load(config, set_), episodes=episodes)


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
