"""recoverfly: failure-aware RL post-training of UAV VLA policies.

`import recoverfly` registers the gymnasium env `recoverfly/UavVln-v0`; `recoverfly.load_policy`
loads a policy directory (heavy libraries are imported on first use).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

__version__ = "0.1.0"


def _register_env() -> None:
    """`gym.make("recoverfly/UavVln-v0", config="tiny", split="train")` after `import recoverfly`."""
    from gymnasium.envs.registration import register, registry

    if "recoverfly/UavVln-v0" not in registry:
        # EventsConfig.max_steps's default (the paper's limit; a test checks they agree), without
        # importing the config layer here, so that `recoverfly --help` stays quick
        register(id="recoverfly/UavVln-v0", entry_point="recoverfly.data.task_env:make_env", max_episode_steps=200)


_register_env()


def load_policy(path: str | Path, device: str = "cpu", cfg: Any = None):
    """A trained policy from a policy directory or a stage directory holding `policy/`
    (`runs/tiny/stage2`, `runs/tiny/init/policy`, ...), with the config saved in it."""
    from recoverfly.policy.checkpoint import is_checkpoint
    from recoverfly.policy.checkpoint import load_policy as _load

    path = Path(path)
    if not is_checkpoint(path) and is_checkpoint(path / "policy"):
        path = path / "policy"
    return _load(path, cfg, device=device)
