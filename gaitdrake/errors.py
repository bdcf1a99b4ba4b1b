"""Exceptions the CLI turns into one clear line and a non-zero exit (no traceback)."""


class GaitdrakeError(Exception):
    """Base class: a user-facing error whose message names the file, field or element at fault."""


class DataError(GaitdrakeError):
    """Unreadable, inconsistent or unusable input data (file, marker or field named)."""


class DivergenceError(GaitdrakeError):
    """The simulation left physical bounds or produced a non-finite value (step and element named)."""


class ConfigError(GaitdrakeError):
    """A configuration file or option is invalid (key named)."""
