"""Policy-step benchmark: our batched constrained decoder vs `generate()` with the same grammar.

A policy step = vision encoder + prefill over visual + prompt tokens + the action tokens.
Both paths run in the same process on the same inputs; the result also says whether their
greedy actions are identical. Targets (printed, never asserted): >= 2x faster than
`generate()` at batch 32 and no slower at batch 1.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from recoverfly.policy.decode import act, eval_mode, generate_tokens, prefill
from recoverfly.policy.inputs import build_inputs
from recoverfly.policy.model import build_policy
from recoverfly.sim.prompt import DIRECTION_PHRASES

_DESCRIPTIONS = ("The target is a large red bus.", "The target is a small white car.", "The target is a tall green tree.")


def _prompts() -> list[str]:
    return [f"Fly {d} and find the target. {x}".replace("  ", " ") for d in DIRECTION_PHRASES for x in _DESCRIPTIONS]


def _fake_obs(n: int, size: int, seed: int) -> list[dict[str, Any]]:
    rng = np.random.default_rng(seed)
    prompts = _prompts()
    return [
        {"front_rgb": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
         "down_rgb": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
         "prompt": prompts[i % len(prompts)]}
        for i in range(n)
    ]


def _time_ms(fn: Callable[[], Any], repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.min(times))  # min: the least disturbed run on a shared CPU


def _prefill_only(policy, inputs) -> None:
    with eval_mode(policy):
        prefill(policy, inputs)


def bench_policy(cfg: Any, batches: Sequence[int] = (1, 8, 16, 32), repeats: int = 10) -> dict[str, Any]:
    """ms per policy step for each batch size, ours vs generate(), and greedy agreement."""
    if cfg.run.threads:
        torch.set_num_threads(cfg.run.threads)
    from recoverfly.policy.device import check_device

    device = torch.device(check_device(cfg.run.device))
    policy = build_policy(cfg, _prompts(), seed=cfg.run.seed).to(device).eval()
    n_params = sum(p.numel() for p in policy.parameters())
    rows: dict[str, dict[str, Any]] = {}
    for b in batches:
        inputs = build_inputs(policy, _fake_obs(b, cfg.sim.image_size, seed=b), device=device)
        ours_tokens = act(policy, inputs, greedy=True).tokens
        theirs_tokens = generate_tokens(policy, inputs, greedy=True)
        ours = _time_ms(lambda: act(policy, inputs, greedy=True), repeats)
        theirs = _time_ms(lambda: generate_tokens(policy, inputs, greedy=True), repeats)
        shared = _time_ms(lambda: _prefill_only(policy, inputs), repeats)
        rows[str(b)] = {
            "ours_ms": round(ours, 3), "generate_ms": round(theirs, 3), "speedup": round(theirs / ours, 2),
            # vision + prefill, which any decoder pays: generate_ms / prefill_ms bounds the speedup
            "prefill_ms": round(shared, 3), "speedup_bound": round(theirs / shared, 2),
            "greedy_identical": bool(torch.equal(ours_tokens, theirs_tokens)),
        }
    targets = {}
    if "32" in rows:
        targets["2x_at_batch_32"] = rows["32"]["speedup"] >= 2.0
    if "1" in rows:
        targets["no_slower_at_batch_1"] = rows["1"]["speedup"] >= 1.0
    return {
        "device": str(device), "threads": torch.get_num_threads(), "parameters": n_params,
        "image_size": cfg.sim.image_size, "visual_tokens": policy.num_visual_tokens,
        "batches": rows, "targets": targets,
    }


def format_bench(result: dict[str, Any]) -> str:
    lines = [
        f"policy step on {result['device']} ({result['threads']} threads), {result['parameters']:,} parameters, "
        f"{result['image_size']} px, {result['visual_tokens']} visual tokens",
        f"{'batch':>5} {'ours ms':>9} {'generate ms':>12} {'speedup':>8} {'greedy same':>12} {'prefill ms':>11} "
        f"{'bound':>7}",
    ]
    for b, r in result["batches"].items():
        lines.append(f"{b:>5} {r['ours_ms']:>9.2f} {r['generate_ms']:>12.2f} {r['speedup']:>7.2f}x "
                     f"{str(r['greedy_identical']):>12} {r['prefill_ms']:>11.2f} {r['speedup_bound']:>6.2f}x")
    lines.append("bound = generate ms / prefill ms: the most any decoder that runs the same vision encoder "
                 "and prefill can gain")
    for name, ok in result["targets"].items():
        lines.append(f"target {name}: {'met' if ok else 'NOT met'}")
    return "\n".join(lines)


if __name__ == "__main__":  # python -m recoverfly.policy.bench [preset] [section.key=value ...]
    import sys

    from recoverfly.config import load_config

    args = sys.argv[1:]
    print(format_bench(bench_policy(load_config(args[0] if args else None, args[1:]))))
