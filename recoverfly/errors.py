"""User-facing errors: the CLI prints their message on one line and exits with code 2."""


class UserError(Exception):
    """Bad input from the user (config, CLI argument, dataset file, checkpoint)."""


class ConfigError(UserError):
    """A config key or value is not allowed."""


class DataError(UserError):
    """A dataset file is missing, truncated or edited."""


class CheckpointError(UserError):
    """A checkpoint is missing, incomplete or does not match the run."""


class MissingPrerequisite(UserError):
    """An input that an earlier command produces is not there yet."""
