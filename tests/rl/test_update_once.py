"""Work the PPO update does once per rollout instead of once per micro-batch: the reference's
distributions (`ppo.reference_pass`) and the visual tokens (`ppo.visual_cache`)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_ppo_batches import PROMPTS, _cfg, _loop, _policy

from recoverfly.policy.decode import act
from recoverfly.policy.inputs import build_inputs
from recoverfly.rl import log_keys as K
from recoverfly.rl.buffer import RolloutBuffer
from recoverfly.rl.ppo import ppo_update
from recoverfly.rl.trainer import reference_fn


def _buffer(policy, n: int, seed: int = 0) -> RolloutBuffer:
    """n sampled steps, acted in chunks of 24 (not the update's batches), with their visual tokens."""
    rng = np.random.default_rng(seed)
    obs = [{"front_rgb": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
            "down_rgb": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8), "prompt": PROMPTS[i % 3]} for i in range(n)]
    buf = RolloutBuffer(8)
    gen = torch.Generator().manual_seed(seed)
    for start in range(0, n, 24):
        part = obs[start:start + 24]
        out = act(policy, build_inputs(policy, part), greedy=False, temperature=0.6, generator=gen)
        assert out.visual is not None  # LoRA: the vision encoder is frozen
        for j, o in enumerate(part):
            buf.add(o, out.tokens[j], out.mask[j], out.logprobs[j], float(out.values[j]), f"t{start + j}", False,
                    visual=out.visual[j])
    buf.rewards[:n] = torch.from_numpy(rng.normal(0, 1, n))
    segments = [list(range(s, min(s + 20, n))) for s in range(0, n, 20)]
    for seg in segments:
        buf.terminated[seg[-1]] = True
        buf.next_values[seg[:-1]] = buf.values[seg[1:]]
    buf.finish(segments, 0.995, 0.97)
    return buf


def _update(cfg, tmp_path, reference_wrapper=lambda ref: ref):
    policy = _policy(cfg)
    buf = _buffer(policy, 48)
    metrics = ppo_update(policy, buf, cfg, _loop(policy, cfg, tmp_path), torch.Generator().manual_seed(3),
                         reference_wrapper(reference_fn(policy, cfg)))
    return metrics, {k: v.detach().clone() for k, v in policy.state_dict().items()}


def test_the_visual_cache_is_bit_identical(tmp_path):
    kw = dict(update_epochs=2, rollout_batch=48, global_batch=16, micro_batch=8, reference_pass="micro_batch")
    with_cache, w1 = _update(_cfg(visual_cache=True, **kw), tmp_path)
    without, w2 = _update(_cfg(visual_cache=False, **kw), tmp_path)
    assert with_cache == without
    assert w1.keys() == w2.keys() and all(torch.equal(w1[k], w2[k]) for k in w1)


@pytest.mark.parametrize("mode, passes", [("rollout", 3), ("micro_batch", 3)])
def test_the_reference_runs_once_per_rollout(tmp_path, mode, passes):
    rows = []

    def counting(ref):
        def wrapped(inputs, tokens, mask, visual=None):
            rows.append(len(inputs))
            return ref(inputs, tokens, mask, visual=visual)
        return wrapped

    cfg = _cfg(update_epochs=passes, rollout_batch=48, global_batch=16, micro_batch=8, reference_pass=mode)
    metrics, _ = _update(cfg, tmp_path, counting)
    assert sum(rows) == 48 * (1 if mode == "rollout" else passes)
    other = _cfg(update_epochs=passes, rollout_batch=48, global_batch=16, micro_batch=8,
                 reference_pass="micro_batch" if mode == "rollout" else "rollout")
    again, _ = _update(other, tmp_path)
    # the same reference, rounded in other batches: the KL agrees to fp32 rounding
    assert metrics[K.KL_REF] == pytest.approx(again[K.KL_REF], rel=1e-4, abs=1e-9)
    assert metrics[K.KL_REF] > 0
