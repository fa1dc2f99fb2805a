"""The training machinery shared by behaviour cloning and both RL stages.

Optimiser (AdamW, separate policy / value-head learning rates), warm-up + cosine schedule,
gradient clipping with a NaN/Inf guard, all-reduce under torchrun, a JSONL log, and atomic
resume checkpoints holding everything that changes: trainable weights, optimiser, scheduler,
RNG states and whatever the caller adds (replay pool, sampler state).
"""

from __future__ import annotations

import json
import random
import sys
from pathlib import Path

import numpy as np
import torch

from recoverfly.errors import UserError
from recoverfly.io import append_line, atomic_path, write_text
from recoverfly.policy.device import format_memory_report, memory_report
from recoverfly.rl.distributed import DistContext
from recoverfly.rl.optim import NonFiniteError, build_optimizer, clip_and_check
from recoverfly.rl.run_dir import LOG_FILE, STATE_FILE
from recoverfly.rl.schedule import build_scheduler

UNREADABLE = {"unreadable": True}  # state_meta of a damaged train_state.pt


class TrainingDiverged(UserError):
    """A loss or gradient became NaN/Inf; the last good checkpoint is kept."""


def configure_torch(threads: int | None) -> None:
    """Apply `run.threads`: one thread per process avoids spin-waiting when jobs share cores."""
    if threads:
        torch.set_num_threads(threads)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def print_memory_report(policy, device) -> None:
    """Parameter count, trainable share and peak memory, on stderr at the start of a run."""
    print(format_memory_report(memory_report(policy, device)), file=sys.stderr)


class TrainLoop:
    def __init__(self, module: torch.nn.Module, out_dir: Path, groups: dict[str, list], lrs: dict[str, float],
                 weight_decay: float, grad_clip: float, warmup: int, total_steps: int, decay: float,
                 dist: DistContext | None = None, tensorboard: bool = False) -> None:
        self.module = module
        self.out_dir = Path(out_dir)
        self.dist = dist or DistContext()
        self.grad_clip = grad_clip
        self.params = [p for ps in groups.values() for p in ps]
        self.optimizer = build_optimizer(groups, lrs.get("policy", 0.0), lrs.get("value", 0.0), weight_decay)
        self.scheduler = build_scheduler(self.optimizer, total_steps, warmup, decay)
        self.log_lines = 0
        # TensorBoard: the package is checked now (one clear error before any work); the writer
        # opens at the first record, once resume or restart has fixed the step it starts from.
        self._tb_class = _summary_writer_class() if tensorboard and self.dist.is_main else None
        self._tb = None

    # -- one optimiser step -------------------------------------------------------------
    def step(self, loss: torch.Tensor) -> float:
        """backward -> all-reduce -> clip (NaN/Inf guard) -> step; returns the pre-clip grad norm."""
        self.optimizer.zero_grad(set_to_none=True)
        self.accumulate(loss)
        return self.apply()

    def accumulate(self, loss: torch.Tensor) -> None:
        """Add one micro-batch's gradient (its loss already weighted by its share of the step)."""
        # Under torchrun a NaN loss must still reach the all-reduce (no rank may skip a
        # collective); the NaN gradients it spreads then stop every rank in clip_and_check.
        if not self.dist.enabled and not torch.isfinite(loss):
            self.optimizer.zero_grad(set_to_none=True)
            raise TrainingDiverged(f"loss became {loss.item()}; stopped before the update, last checkpoint kept")
        loss.backward()

    def apply(self, frozen: tuple[torch.nn.Parameter, ...] | list = ()) -> float:
        """all-reduce -> clip (NaN/Inf guard) -> step on the accumulated gradients, then clear
        them; `frozen` parameters get no update (their gradients are dropped first)."""
        for p in frozen:
            p.grad = None
        self.dist.all_reduce_grads(self.params)
        try:
            norm = clip_and_check(self.params, self.grad_clip)
        except NonFiniteError as exc:
            self.optimizer.zero_grad(set_to_none=True)
            raise TrainingDiverged(f"{exc}; stopped before the update, last checkpoint kept") from None
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        return float(norm)

    def schedule_step(self) -> None:
        self.scheduler.step()

    def lrs(self) -> dict[str, float]:
        return {f"lr_{g.get('name', i)}": g["lr"] for i, g in enumerate(self.optimizer.param_groups)}

    # -- log ----------------------------------------------------------------------------
    def log(self, record: dict) -> None:
        if not self.dist.is_main:
            return
        with (self.out_dir / LOG_FILE).open("a") as fh:
            append_line(fh, json.dumps(record, sort_keys=True) + "\n")
        self.log_lines += 1
        if self._tb_class is not None:
            step = self.log_lines  # the record's line number in log.jsonl
            if self._tb is None:
                # purge_step: events an earlier run wrote here from this step on (an interrupted
                # run past its checkpoint, or a run restarted afresh) are hidden, so every step
                # shows the values of the run that log.jsonl holds, once.
                self._tb = self._tb_class(log_dir=str(self.out_dir / "tensorboard"), purge_step=step)
            for tag, value in _scalars(record):
                self._tb.add_scalar(tag, value, step)
            self._tb.flush()

    def truncate_log(self, lines: int = 0) -> None:
        """Keep the first `lines` log lines (those of the checkpoint being resumed); 0 starts afresh."""
        path = self.out_dir / LOG_FILE
        kept = path.read_text().splitlines(keepends=True)[:lines] if path.is_file() else []
        self.log_lines = len(kept)
        if self.dist.is_main:
            write_text(path, "".join(kept))

    # -- checkpoints --------------------------------------------------------------------
    def trainable_state(self) -> dict[str, torch.Tensor]:
        return {n: p.detach().clone() for n, p in self.module.named_parameters() if p.requires_grad}

    def save_state(self, extra: dict) -> None:
        """Atomically write everything needed to continue exactly from here."""
        if not self.dist.is_main:
            return
        state = {
            "weights": self.trainable_state(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "python_rng": random.getstate(),
            "numpy_rng": np.random.get_state(),
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            "log_lines": self.log_lines,
            "extra": extra,
        }
        with atomic_path(self.out_dir / STATE_FILE) as tmp:
            torch.save(state, tmp)

    def has_state(self) -> bool:
        return (self.out_dir / STATE_FILE).is_file()

    def resume_or_start(self, resume: bool, meta: dict, what: str) -> dict | None:
        """The saved extra state of an interrupted run (None: a fresh start, log cleared).

        An interrupted run is continued only with --resume and only if it was started with
        the same meta (config and start policy); otherwise one clear error says what to do.
        """
        if not self.has_state():
            self.truncate_log(0)
            return None
        check_state_readable(self.out_dir)
        saved = state_meta(self.out_dir)
        if not resume:
            raise UserError(f"{self.out_dir} holds an interrupted {what}: pass --resume to continue it, or delete it")
        if saved != meta:
            raise UserError(f"{self.out_dir}: the interrupted {what} used another config or start policy; "
                            "delete it to restart")
        return self.load_state()

    def load_state(self) -> dict:
        path = self.out_dir / STATE_FILE
        try:
            state = torch.load(path, weights_only=False)
        except Exception as exc:  # a torn or foreign file
            raise UserError(f"{path}: cannot read the resume checkpoint ({exc.__class__.__name__}); delete it to restart") from None
        params = dict(self.module.named_parameters())
        missing = [n for n in state["weights"] if n not in params]
        if missing:
            raise UserError(f"{path}: resume checkpoint does not match this model (unknown weight {missing[0]!r})")
        with torch.no_grad():
            for name, value in state["weights"].items():
                params[name].copy_(value)
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        random.setstate(state["python_rng"])
        np.random.set_state(state["numpy_rng"])
        torch.set_rng_state(state["torch_rng"])
        if state.get("cuda_rng") and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["cuda_rng"])
        self.truncate_log(state["log_lines"])
        return state["extra"]


def check_state_readable(out_dir: Path) -> None:
    """A damaged train_state.pt is named as such (not as "another config")."""
    if state_meta(out_dir) == UNREADABLE:
        raise UserError(f"{Path(out_dir) / STATE_FILE}: cannot read the resume checkpoint (damaged or not "
                        "written by recoverfly); delete it to restart")


def check_resumable(out_dir: Path, what: str) -> None:
    """`--resume` asks to continue a run: refuse it where there is none to continue."""
    if not (Path(out_dir) / STATE_FILE).is_file():
        raise UserError(f"{out_dir}: nothing to resume (no interrupted {what} there, no {STATE_FILE}); "
                        "run without --resume to start it")


def check_not_finished_elsewise(out_dir: Path, meta: dict, what: str, meta_file: str) -> None:
    """A finished run made with another config or start policy is not "interrupted": say so."""
    path = Path(out_dir) / meta_file
    try:
        done = json.loads(path.read_text())
    except (OSError, ValueError):
        return
    if isinstance(done, dict) and done.get("complete") is True and any(done.get(k) != v for k, v in meta.items()):
        raise UserError(f"{out_dir} holds a finished {what} made with another config or start policy: "
                        "delete it or choose another --out")


def state_meta(out_dir: Path) -> dict | None:
    """The meta of an interrupted run in `out_dir`, or None (UNREADABLE if damaged)."""
    path = Path(out_dir) / STATE_FILE
    if not path.is_file():
        return None
    try:
        return torch.load(path, weights_only=False)["extra"]["meta"]
    except Exception:
        return UNREADABLE


def _summary_writer_class():
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise UserError("run.tensorboard=true needs the tensorboard package: pip install tensorboard") from None
    return SummaryWriter


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _scalars(record: dict):
    """(tag, value) of a log record's numbers; a dict of numbers gives `key/sub` tags."""
    for key, value in record.items():
        if _is_number(value):
            yield key, value
        elif isinstance(value, dict):
            for sub, v in value.items():
                if _is_number(v):
                    yield f"{key}/{sub}", v


