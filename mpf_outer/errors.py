"""One exception root for the project.

Every error raised on bad input (a config, a path, a message, a CLI argument)
derives from :class:`MpfError`, so a caller can catch the project's errors
without catching programming mistakes.
"""


class MpfError(Exception):
    """Root of every error mpf-outer raises on purpose."""


class ConfigError(MpfError, ValueError):
    """A configuration value is missing, of the wrong type or out of range.

    The message names the field (dotted path where nested) and the reason.
    """


class PathError(ConfigError):
    """A path cannot be built, e.g. it violates Assumption 3.2 (vanishing gradient)."""


class RankDeficientError(ConfigError):
    """Delta in (8) is rank-deficient for the chosen epsilon (the law is undefined)."""
