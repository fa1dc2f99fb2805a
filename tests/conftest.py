"""Shared fixtures: one tiny dataset and one behaviour-cloned policy for the integration tests."""

from __future__ import annotations

import pytest
import torch

from recoverfly.config import load_config

# Small enough for seconds per command: few episodes, small batches, 2 env slots.
TINY_RUN = [
    "bc.max_episodes=3",
    "bc.epochs=1",
    "eval.max_episodes=2",
    "eval.num_envs=2",
    "ppo.num_envs=2",
    "ppo.rollout_batch=12",
    "ppo.global_batch=6",
    "ppo.micro_batch=6",
    "ppo.rollout_epochs=2",
    "replay.seed_episodes=2",
]


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """(overrides, cfg) of a run directory holding a prepared tiny dataset and init/ policy."""
    from recoverfly.data.prepare import prepare_data
    from recoverfly.rl.bc import pretrain

    torch.set_num_threads(1)
    run_dir = tmp_path_factory.mktemp("tiny-run")
    overrides = [f"run.dir={run_dir}", *TINY_RUN]
    cfg = load_config("tiny", overrides)
    prepare_data(cfg, progress=False)
    pretrain(cfg, progress=False)
    return overrides, cfg


@pytest.fixture(scope="session")
def tiny_vlms(tmp_path_factory):
    """{"llava": dir, "idefics3": dir}: tiny VLMs saved locally once per session (tests/vlm_fixtures.py)."""
    from vlm_fixtures import make_tiny_vlms

    return make_tiny_vlms(tmp_path_factory.mktemp("tiny-vlms"))
