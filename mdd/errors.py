"""Errors that users cause. The CLI turns these into one line on stderr and exit code 2."""


class MddError(Exception):
    """A problem with the user's input (task, dataset, schedule, config, checkpoint)."""


class ScheduleError(MddError, ValueError):
    """An invalid jump schedule."""


class DatasetError(MddError):
    """A missing or malformed dataset."""


class ConfigError(MddError):
    """An unknown profile, key or malformed override."""


class CheckpointError(MddError):
    """A checkpoint that is missing, corrupt or belongs to another task or schedule."""
