"""recoverfly: failure-aware RL post-training of UAV VLA policies.

`recoverfly.load_policy`
loads a policy directory (heavy libraries are imported on first use).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

__version__ = "0.1.0"



def load_policy(path: str | Path, device: str = "cpu", cfg: Any = None):
    """A trained policy from a policy directory or a stage directory holding `policy/`
    (`runs/tiny/stage2`, `runs/tiny/init/policy`, ...), with the config saved in it."""
    from recoverfly.policy.checkpoint import is_checkpoint
    from recoverfly.policy.checkpoint import load_policy as _load

    path = Path(path)
    if not is_checkpoint(path) and is_checkpoint(path / "policy"):
        path = path / "policy"
    return _load(path, cfg, device=device)
