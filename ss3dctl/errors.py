"""Domain exceptions.

Every failure a user can cause (bad file, wrong table, out-of-order step) raises an ``SS3DError``
whose message is one line naming the file and the problem; the CLI prints it and exits with code 2.
"""


class SS3DError(Exception):
    """Base class of every error ss3dctl reports to a user."""


class InputError(SS3DError):
    """An input file or folder is missing, malformed or inconsistent."""


class SchemaError(InputError):
    """A Parquet file is of the wrong table, a newer schema version, or lacks columns."""


class ConfigError(SS3DError):
    """A configuration value is invalid."""


class StepOrderError(SS3DError):
    """A step was run before the step whose output it needs."""
