"""Where outputs may be written: what ``--force`` may replace, and single-file outputs (``eval --json FILE``, ``init-density --out FILE``).

A step's folder output is guarded by the step engine (:func:`ss3dctl.engine.pipeline.writing`: its
lock, the --force rule of :func:`check_replaceable`, rollback). A single file needs its own guard
(:func:`file_output`): its lock, and it never replaces an existing file unless asked to (``--force``)
and never lands inside a dataset or step folder, whose manifest lists exactly what the step wrote
(``eval --json sp/manifest.json`` once replaced a dataset's manifest).
"""

from __future__ import annotations

import json
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from ss3dctl.errors import InputError

STEP_FILES = ("_step.json", "manifest.json")


def step_folder_of(path: Path) -> Path | None:
    """The nearest folder holding ``path`` (or ``path`` itself) that is an ss3dctl step's output, or None."""
    path = Path(path).resolve()
    for folder in (path, *path.parents):
        if is_step_folder(folder):
            return folder
    return None


def is_step_folder(folder: Path) -> bool:
    """True for a folder an ss3dctl step made: it holds the step's stamp or its manifest."""
    return (Path(folder) / "_step.json").is_file() or _is_manifest(Path(folder) / "manifest.json")


def check_replaceable(folder: Path) -> None:
    """Refuse (InputError, one line) to let ``--force`` remove ``folder`` unless ss3dctl made it (its
    stamp or manifest) or it is empty; never the working directory or a folder holding it, however
    it is spelled (``..``, a symbolic link)."""
    folder = Path(folder)
    if folder.is_symlink():
        raise InputError(f"{folder}: is a symbolic link; --force replaces only a folder itself, so choose another --out")
    try:
        cwd = Path.cwd().resolve()
    except OSError:  # the working directory is gone: nothing to protect
        cwd = None
    if cwd is not None and (cwd == folder.resolve() or folder.resolve() in cwd.parents):
        raise InputError(f"{folder}: is the working directory or holds it; --force never removes that, so choose another --out")
    if not is_step_folder(folder) and any(folder.iterdir()):
        raise InputError(f"{folder}: holds files ss3dctl did not make (no step stamp or manifest); --force replaces only an "
                         "ss3dctl output or an empty folder, so choose another --out")


def _is_manifest(path: Path) -> bool:
    """True for a manifest.json that ss3dctl wrote (another tool's manifest.json is no dataset)."""
    if not path.is_file():
        return False
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return isinstance(data, dict) and "step" in data and "files" in data


def check_file_output(path: Path, force: bool = False) -> Path:
    """Refuse (InputError, one line) a single-file output that would land in a step folder, replace a
    folder, or replace an existing file without ``force``; returns ``path``."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a folder; give the file to write")
    folder = step_folder_of(path.parent)
    if folder is not None:
        raise InputError(f"{path}: is inside {folder}, the output folder of an ss3dctl step; write it elsewhere")
    if path.exists() and not force:
        raise InputError(f"{path}: exists; pass --force to replace it")
    return path


@contextmanager
def file_output(path: Path, force: bool = False) -> Iterator[Path]:
    """Hold the lock of the single-file output ``path`` (:mod:`ss3dctl.engine.lock`) for the block,
    after checking it under the lock (:func:`check_file_output`): a second writer of the same file
    is refused before it starts, and one that started later cannot replace it without ``force``."""
    from ss3dctl.engine.lock import OutputLock

    with OutputLock(path):
        yield check_file_output(path, force)
