"""`recoverfly pretrain`: behaviour cloning of the expert -> the initial policy (AerialVLA analogue).

The simulator renders the front and down views at every state of the expert's replayed
trajectory; the policy learns the expert's action tokens by cross-entropy over the grammar-
valid tokens (the same log-prob function RL uses). Optional corrective augmentation (the
TravelUAV-DA analogue) adds perturbed states labelled with the command that steers back onto
the reference path.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch

from recoverfly.config import RecoverflyConfig
from recoverfly.sim.records import Pose
from recoverfly.data.prepare import load_dataset
from recoverfly.errors import UserError
from recoverfly.io import make_output_dir, output_lock
from recoverfly.policy.checkpoint import save_policy
from recoverfly.policy.decode import evaluate_actions
from recoverfly.policy.device import check_device
from recoverfly.policy.inputs import build_inputs
from recoverfly.policy.model import build_policy, enable_lora, merge_lora
from recoverfly.progress import Bars
from recoverfly.rl.guard import check_weights
from recoverfly.rl.loop import (TrainLoop, check_not_finished_elsewise, check_resumable, check_state_readable,
                                configure_torch, print_memory_report, seed_everything, state_meta)
from recoverfly.rl.optim import split_params
from recoverfly.rl.rollout import POLICY_KEYS, policy_obs
from recoverfly.rl.run_dir import (META_FILE, POLICY_DIR, STATE_FILE, is_complete, mark_pretrained, pretrain_dir,
                                   pretrain_hash)
from recoverfly.sim.kinematics import wrap_angle
from recoverfly.sim.objects import COLOURS, SIZES, TRAIN_CATEGORIES, UNSEEN_CATEGORIES
from recoverfly.sim.prompt import DIRECTION_PHRASES, format_prompt
from recoverfly.sim.vector import VectorEnv


def tokenizer_corpus(cfg: RecoverflyConfig, train_episodes) -> list[str]:
    """Prompt texts the tokenizer is trained on: train instructions, direction phrases, and the
    object catalogue's words (the world's vocabulary, as a pretrained LM would know it)."""
    texts = [format_prompt(d, ep.instruction, cfg.prompt) for ep in train_episodes for d in DIRECTION_PHRASES[:1]]
    texts += [format_prompt(d, "", cfg.prompt) for d in DIRECTION_PHRASES]
    words = list(TRAIN_CATEGORIES) + list(UNSEEN_CATEGORIES) + list(COLOURS) + list(SIZES)
    texts += [" ".join(words), "Action:"]
    return texts


def build_initial_policy(cfg: RecoverflyConfig, train_episodes):
    """A fresh policy (or one over `policy.backbone.path`, with that checkpoint's tokenizer)."""
    return build_policy(cfg, tokenizer_corpus(cfg, train_episodes)).to(check_device(cfg.run.device))


def _recovery_command(ep, k: int, pose, cfg: RecoverflyConfig) -> tuple[float, float, float]:
    """From a perturbed pose, head for the reference point two steps ahead."""
    path = np.asarray(ep.reference_path)
    target = path[min(k + 2, len(path) - 1)]
    x, y, z, yaw = pose
    heading = math.atan2(target[1] - y, target[0] - x)
    dpsi = wrap_angle(heading - yaw)
    a = cfg.sim.actions
    dx = float(np.clip(math.hypot(target[0] - x, target[1] - y), *a.forward))
    dz = float(np.clip(target[2] - z, *a.vertical))
    return dx, dz, float(np.clip(dpsi, *a.yaw))


def _expert_commands(ep) -> list[dict]:
    """The env actions of the expert's replay: its commands up to (not including) LAND."""
    out = []
    for dx, dz, dpsi, land in ep.expert_actions:
        if land:
            break
        out.append({"command": np.array([dx, dz, dpsi], np.float32), "land": 0, "invalid": 0})
    return out


def demonstration_env(cfg: RecoverflyConfig, scene_lookup=None, object_builder=None):
    """The env slots demonstrations are rendered in: one per worker (`run.num_workers`), or one
    in-process slot. Rendering does not depend on this choice."""
    workers = cfg.run.num_workers
    return VectorEnv(cfg, num_envs=max(1, workers), num_workers=workers, episode_source=lambda slot: None,
                     scene_lookup=scene_lookup, object_builder=object_builder)


def render_demonstrations(cfg: RecoverflyConfig, episodes, grammar, pad_id: int, rng: np.random.Generator,
                          venv=None, progress=None) -> list[tuple[dict, list[int], list[bool]]]:
    """(observation, expert tokens, decision mask) for every expert state (+ augmented states).

    Three phases, so the env work runs in the workers while the result stays that of one env
    replaying the episodes in order: the expert replays are rendered (any slot, any order),
    then `rng` decides, state by state in episode order, which states are perturbed and how
    (the draws of a sequential replay), then the perturbed starts are rendered (each a fresh
    reset, in a world apart from the expert's trajectory). `progress(n)`: n episodes done."""
    own = venv is None
    venv = venv or demonstration_env(cfg)
    keys = POLICY_KEYS + ("pose",)
    try:
        jobs = [(ep, _expert_commands(ep)) for ep in episodes]
        traces = venv.trace(jobs, keys, progress=progress)
        plan: list[tuple[int, list[int], list[bool]]] = []  # (index of its observation, tokens, mask)
        observations: list[dict] = []
        aug_jobs: list[tuple] = []
        for ep, trace in zip(episodes, traces):
            for k, (dx, dz, dpsi, land) in enumerate(ep.expert_actions[:len(trace)]):
                obs = trace[k]
                tokens, mask = grammar.encode_padded((dx, dz, dpsi), bool(land), pad_id)
                observations.append(policy_obs(obs))
                plan.append((len(observations) - 1, tokens, mask))
                if cfg.bc.augment and not land and rng.random() < cfg.bc.augment_fraction:
                    pose = tuple(float(v) for v in obs["pose"])
                    offset = rng.uniform(-2.0, 2.0, size=2)
                    yaw = pose[3] + rng.choice([-1, 1]) * rng.uniform(math.radians(15), math.radians(45))
                    start = Pose(x=pose[0] + offset[0], y=pose[1] + offset[1], z=pose[2], yaw=yaw)
                    cmd = _recovery_command(ep, k, (start.x, start.y, start.z, start.yaw), cfg)
                    a_tokens, a_mask = grammar.encode_padded(cmd, False, pad_id)
                    aug_jobs.append((ep.model_copy(update={"start": start}), []))
                    plan.append((-len(aug_jobs), a_tokens, a_mask))
                if land:
                    break
        augmented = [policy_obs(t[0]) for t in venv.trace(aug_jobs, POLICY_KEYS, per_slot=16)] if aug_jobs else []
    finally:
        if own:
            venv.close()
    return [(observations[i] if i >= 0 else augmented[-i - 1], tokens, mask) for i, tokens, mask in plan]


def _batches(n: int, batch_size: int, gen: torch.Generator):
    order = torch.randperm(n, generator=gen).tolist()
    for i in range(0, n, batch_size):
        yield order[i:i + batch_size]


def bc_epoch(policy, samples, loop: TrainLoop, batch_size: int, gen: torch.Generator, on_step=None):
    """One pass over the samples in the generator's order, one optimiser step per batch:
    (losses, token accuracies, the last step's grad norm)."""
    losses, accs, grad_norm = [], [], 0.0
    policy.eval()  # every forward runs in eval mode (`decode.eval_mode`): set once, not at every step
    for idx in _batches(len(samples), batch_size, gen):
        loss, acc = _bc_step(policy, samples, idx, grad=True)
        grad_norm = loop.step(loss)
        loop.schedule_step()
        losses.append(loss.item())
        accs.append(acc)
        if on_step:
            on_step(losses[-1], acc)
    return losses, accs, grad_norm


def _bc_step(policy, samples, idx, grad: bool):
    """Cross-entropy over the valid decision tokens and token accuracy on one batch."""
    inputs = build_inputs(policy, [samples[i][0] for i in idx])
    tokens = torch.tensor([samples[i][1] for i in idx], dtype=torch.long, device=policy.device)
    mask = torch.tensor([samples[i][2] for i in idx], dtype=torch.bool, device=policy.device)
    with torch.set_grad_enabled(grad):
        out = evaluate_actions(policy, inputs, tokens, mask, temperature=1.0)
    loss = -(out.logprobs * mask).sum() / mask.sum().clamp(min=1)
    index = policy.grammar.action_index(tokens)  # vocabulary ids -> action-vocabulary index
    pred = out.log_dists.argmax(-1)
    acc = ((pred == index) & mask).sum().float() / mask.sum().clamp(min=1)
    return loss, float(acc)


def pretrain(cfg: RecoverflyConfig, out: Path | None = None, resume: bool = False, progress: bool = True,
             restart_stale: bool = False, must_resume: bool = False) -> Path:
    """Behaviour-clone the expert; returns the directory holding `policy/` and the BC log.

    `must_resume` (the CLI's --resume) refuses to start afresh where there is nothing to resume."""
    out = make_output_dir(pretrain_dir(cfg, out))
    with output_lock(out, "pretrain"):
        return _pretrain(cfg, out, resume or must_resume, progress, restart_stale, must_resume)


def _pretrain(cfg: RecoverflyConfig, out: Path, resume: bool, progress: bool, restart_stale: bool,
              must_resume: bool) -> Path:
    """`pretrain` with its output directory locked."""
    meta = {"stage": 0, "config": pretrain_hash(cfg)}
    if is_complete(out, meta):
        return out
    if restart_stale and state_meta(out) not in (None, meta):
        (out / STATE_FILE).unlink()
    if not restart_stale:
        check_not_finished_elsewise(out, meta, "pretrain", META_FILE)
    if must_resume:
        check_resumable(out, "pretrain")
    if not restart_stale:
        check_state_readable(out)
    configure_torch(cfg.run.threads)
    seed_everything(cfg.run.seed)
    dataset = load_dataset(cfg)
    train_eps = dataset.split("train")
    if cfg.bc.max_episodes:
        train_eps = train_eps[: cfg.bc.max_episodes]
    rng = np.random.default_rng(cfg.run.seed)
    n_val = int(round(len(train_eps) * cfg.bc.val_fraction)) if len(train_eps) > 1 else 0
    order = rng.permutation(len(train_eps))
    val_eps = [train_eps[i] for i in order[:n_val]]
    fit_eps = [train_eps[i] for i in order[n_val:]]

    policy = build_initial_policy(cfg, dataset.split("train"))
    if cfg.bc.train == "lora":
        enable_lora(policy, cfg.policy.lora)
    print_memory_report(policy, cfg.run.device)
    grammar, pad_id = policy.grammar, policy.tokenizer.pad_token_id
    cfg.save(out)

    with Bars(progress) as bar:
        task = bar.add("render demonstrations", len(fit_eps) + len(val_eps))
        advance = lambda n: [bar.advance(task) for _ in range(n)]
        with demonstration_env(cfg) as venv:
            fit = render_demonstrations(cfg, fit_eps, grammar, pad_id, rng, venv=venv, progress=advance)
            val = render_demonstrations(cfg, val_eps, grammar, pad_id, np.random.default_rng(cfg.run.seed + 1),
                                        venv=venv, progress=advance)
        if not fit:
            raise UserError("no expert demonstrations to clone: the train split is empty")
        steps_per_epoch = math.ceil(len(fit) / cfg.bc.batch_size)
        loop = TrainLoop(policy, out, {"policy": split_params(policy)["policy"], "value": []}, {"policy": cfg.bc.lr, "value": 0.0},
                         cfg.bc.weight_decay, cfg.bc.grad_clip, cfg.bc.warmup_steps,
                         cfg.bc.epochs * steps_per_epoch, cfg.bc.schedule_decay,
                         tensorboard=cfg.run.tensorboard)
        gen = torch.Generator().manual_seed(cfg.run.seed)
        start_epoch = 0
        extra = loop.resume_or_start(resume, meta, "pretrain")
        if extra is not None:
            start_epoch = extra["epoch"]
            gen.set_state(extra["gen"])
        train_task = bar.add("behaviour cloning", cfg.bc.epochs * steps_per_epoch, start_epoch * steps_per_epoch)
        for epoch in range(start_epoch, cfg.bc.epochs):
            t0 = time.perf_counter()
            losses, accs, grad_norm = bc_epoch(policy, fit, loop, cfg.bc.batch_size, gen, on_step=lambda loss, acc:
                                               bar.advance(train_task, info=f"loss {loss:.3f} acc {acc:.2f}"))
            check_weights(policy, f"in BC epoch {epoch + 1}")  # before this epoch's state is saved
            val_loss, val_acc = _evaluate(policy, val, cfg.bc.batch_size)
            record = {"epoch": epoch + 1, "loss": float(np.mean(losses)), "token_acc": float(np.mean(accs)),
                      "val_loss": val_loss, "val_token_acc": val_acc, "grad_norm": grad_norm,
                      "samples": len(fit), "steps_per_s": len(losses) / (time.perf_counter() - t0), **loop.lrs()}
            loop.log(record)
            loop.save_state({"epoch": epoch + 1, "gen": gen.get_state(), "meta": meta})
    if policy.has_adapter:
        merge_lora(policy)
    save_policy(policy, out / POLICY_DIR, extra={"stage": 0}, config=cfg)
    mark_pretrained(out, meta)
    return out


@torch.inference_mode()
def _evaluate(policy, samples, batch_size: int) -> tuple[float | None, float | None]:
    if not samples:
        return None, None
    losses, accs, sizes = [], [], []
    for i in range(0, len(samples), batch_size):
        idx = list(range(i, min(i + batch_size, len(samples))))
        loss, acc = _bc_step(policy, samples, idx, grad=False)
        losses.append(loss.item())
        accs.append(acc)
        sizes.append(len(idx))
    return float(np.average(losses, weights=sizes)), float(np.average(accs, weights=sizes))

