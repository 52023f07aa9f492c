"""Single-file outputs (``eval --json FILE``, ``init-density --out FILE``): where they may be written.

A step's folder output is guarded by :class:`ss3dctl.engine.shards.StepOutput`; a single file needs its own
guard: it never replaces an existing file unless asked to (``--force``), and never lands inside a
dataset or step folder, whose manifest lists exactly what the step wrote (``eval --json
sp/manifest.json`` once replaced a dataset's manifest).
"""

from __future__ import annotations

import json
from pathlib import Path

from ss3dctl.errors import InputError

STEP_FILES = ("_step.json", "manifest.json")


def step_folder_of(path: Path) -> Path | None:
    """The nearest folder holding ``path`` (or ``path`` itself) that is an ss3dctl step's output, or None."""
    path = Path(path).resolve()
    for folder in (path, *path.parents):
        if (folder / "_step.json").is_file() or _is_manifest(folder / "manifest.json"):
            return folder
    return None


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
