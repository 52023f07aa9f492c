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


class StaleReferenceError(InputError):
    """A reference between folders (a table's ``_ref.json``, a bank's ``_base.json``, a run's run.json)
    records no content digest, or one that no longer matches the folder it names (ss3dctl.engine.refs)."""


class OutputBusyError(InputError):
    """Another run is writing the same output (it holds the output's lock, ss3dctl.engine.lock)."""


class ConfigError(SS3DError):
    """A configuration value is invalid."""


class StepOrderError(SS3DError):
    """A step was run before the step whose output it needs."""


def one_line(text) -> str:
    """``text`` with its line breaks escaped: a message naming a file whose name holds a newline stays one line."""
    return str(text).replace("\r", "\\r").replace("\n", "\\n")


def read_text_file(path, what: str, error: type[SS3DError] = InputError) -> str:
    """The text of ``path``; a missing or unreadable file is one ``error`` line naming it as ``what``."""
    from pathlib import Path

    path = Path(path)
    try:
        return path.read_text()
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: unreadable {what} ({type(exc).__name__})") from None


def optional_module(name: str, needed_for: str, install: str):
    """The module ``name`` from an optional extra, or a one-line ConfigError: ``needed_for`` needs it,
    ``install`` is the pip command that adds it (checked before any output is written)."""
    import importlib

    try:
        return importlib.import_module(name)
    except ImportError:
        raise ConfigError(f"{needed_for} needs the '{name}' package: {install}") from None
