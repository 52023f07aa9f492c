"""Where outputs may be written: a step's output folders, what ``--force`` may replace, single-file outputs.

A step's output folders live through :func:`writing` (the step engine runs every step in it): the
folders' locks, the checks that they lie outside every input and hold only this step's files
(:func:`check_replaceable`: what ``--force`` may remove), the stamp, and the removal of what a
failed run wrote. A single file (``eval --json FILE``, ``init-density --out FILE``) needs its own guard
(:func:`file_output`): its lock, and it never replaces an existing file unless asked to (``--force``)
and never lands inside a dataset or step folder, whose manifest lists exactly what the step wrote
(``eval --json sp/manifest.json`` once replaced a dataset's manifest).
"""

from __future__ import annotations

import json
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Iterator, Sequence

from ss3dctl.engine.executor import ExecutorConfig
from ss3dctl.engine.lock import OutputLock, hold
from ss3dctl.engine.shards import STEP_STAMP, atomic_write_json, path_within
from ss3dctl.errors import InputError

if TYPE_CHECKING:
    from ss3dctl.engine.pipeline import PipelineStep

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
    check_file_output(path, force=True)  # one inside a step folder is refused before its lock is made there
    with OutputLock(path):
        yield check_file_output(path, force)


# ---------------------------------------------------------------- a step's output folders (the step engine's)


def check_apart(step: PipelineStep) -> None:
    """Refuse an --out inside (or around) an input, and output folders that overlap (reads nothing)."""
    for out in step.outs:
        for root in step.input_roots():
            if path_within(out, root) or path_within(root, out):
                raise InputError(f"{out}: --out lies inside the input {root} (or holds it); choose a folder outside every input")
    for i, out in enumerate(step.outs):
        for other in step.outs[i + 1:]:
            if path_within(out, other) or path_within(other, out):
                raise InputError(f"{out}: output folders overlap ({other}); choose separate folders")


def check_outputs(step: PipelineStep, force: bool) -> list[Path]:
    """Refuse an --out that is not a folder, or one holding files this step did not make unless
    ``force`` may replace it (:func:`check_replaceable`); returns the folders
    ``force`` replaces. Reads only: run under the outputs' locks, before anything is written."""
    check_apart(step)
    replace = []
    for out in step.outs:
        if not out.exists() and not out.is_symlink():
            continue
        if not out.is_dir():
            raise InputError(f"{out}: exists and is not a folder; choose another --out (--force replaces only folders ss3dctl made)")
        owner = _stamp_step(out)
        if owner != step.name and any(not p.name.startswith(".") for p in out.iterdir()):
            if force:
                check_replaceable(out)
                replace.append(out)
            elif is_step_folder(out):
                what = f"the output of step '{owner}'" if owner else "another ss3dctl output"
                raise InputError(f"{out}: holds {what}, not a '{step.name}' output; choose another --out or pass --force to replace it")
            else:
                raise InputError(f"{out}: holds files ss3dctl did not make, so it is no '{step.name}' output; choose another --out "
                                 "(--force replaces only ss3dctl outputs and empty folders)")
    return replace


def _stamp_step(out: Path) -> str | None:
    try:
        return json.loads((out / STEP_STAMP).read_text()).get("step")
    except (FileNotFoundError, ValueError, AttributeError, OSError):
        return None


def prepare_outputs(step: PipelineStep, force: bool) -> list[Path]:
    """Check the output folders, replace those ``force`` replaces and create the missing ones;
    returns the folders this run created (for rollback). Runs under the outputs' locks."""
    for out in check_outputs(step, force):
        shutil.rmtree(out)
    created = []
    for out in step.outs:
        if not out.exists():
            created.append(out)
        out.mkdir(parents=True, exist_ok=True)
        if _stamp_step(out) != step.name:
            atomic_write_json(out / STEP_STAMP, {"step": step.name, "round": step.round})
    return created


def rollback(created: Sequence[Path], written: Sequence[Path], world_size: int = 1) -> None:
    """Remove what this run wrote, and the folders it created. With other ranks writing into the same
    folder (``world_size`` > 1) a created folder stays: it may hold their shards."""
    for path in written:
        try:
            Path(path).unlink()
        except FileNotFoundError:
            pass
    if world_size == 1:
        for out in created:
            shutil.rmtree(out, ignore_errors=True)


@contextmanager
def writing(step: PipelineStep, config: ExecutorConfig, force: bool) -> Iterator[list[Path]]:
    """The life of a step's writes: hold its outputs' locks (:mod:`ss3dctl.engine.lock`), check and
    prepare the folders under them, and if the body fails remove what this run wrote (the list the
    body fills) and the folders it created; the locks go in every case. An --out inside an input is
    refused before its lock is made beside it."""
    check_apart(step)
    with hold(step.outs, config.rank, config.world_size):
        created = prepare_outputs(step, force)
        written: list[Path] = []
        try:
            yield written
        except Exception:
            rollback(created, written, config.world_size)
            raise


