"""recoverfly: failure-aware RL post-training of UAV VLA policies."""

__version__ = "0.1.0"
