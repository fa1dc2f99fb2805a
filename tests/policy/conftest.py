"""Fixtures of the policy tests (tiny sizes, so every test runs in about a second)."""

from __future__ import annotations

import pytest
import torch
from policy_fixtures import TEXTS, TINY, make_obs, spread_init

from recoverfly.config import load_config
from recoverfly.policy.inputs import build_inputs
from recoverfly.policy.model import build_policy


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture
def cfg():
    return load_config("default", TINY)


@pytest.fixture
def policy(cfg):
    return spread_init(build_policy(cfg, TEXTS, seed=0))


@pytest.fixture
def obs():
    return make_obs(4)


@pytest.fixture
def inputs(policy, obs):
    return build_inputs(policy, obs)
