"""Atomic file writes: temp file beside the target, the usual file mode, rename into place.

Every file ss3dctl writes (Parquet shards, JSON, checkpoints, KITTI text, pictures) goes through
:func:`atomic_path`: the bytes land in a temp file in the target's folder, named
``.NAME.<host tag>-<pid>.<random>.tmp``, which gets mode ``0o666 & ~umask`` (``mkstemp`` makes it
0600; a file written by ``open`` would have this mode) and is then renamed over ``NAME``. So a file
that exists is complete, and outputs are as readable as any other program's under the same umask.

A killed writer leaves its temp file behind. Such a file is removed only once its writer is known
to be gone (its host tag is this host's and its pid is no longer alive; a temp file of an older
release, without a tag, counts as gone): a second process never deletes the temp file a live
writer is about to rename, whichever of them runs the cleanup.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import socket
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np

_TEMP = re.compile(r"\.([0-9a-f]{8})-(\d+)\.[^.]*\.tmp$")


def host_tag() -> str:
    """8 hex digits naming this host in temp file names (a host name may hold any character)."""
    return hashlib.sha256(socket.gethostname().encode()).hexdigest()[:8]


def umask_mode() -> int:
    """``0o666 & ~umask``: the mode ``open`` gives a new file. Read from /proc where it can be (setting
    the umask to read it back changes it for every thread for a moment)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def temp_writer_gone(path: Path) -> bool:
    """True for a temp file whose writer is gone (see the module docstring); False while it may still write."""
    match = _TEMP.search(Path(path).name)
    if match is None:
        return True  # an older release's temp file (no writer tag)
    tag, pid = match.group(1), int(match.group(2))
    return tag == host_tag() and pid != os.getpid() and not pid_alive(pid)


def remove_dead_temps(paths) -> None:
    """Unlink those of ``paths`` (temp files) whose writers are gone."""
    for stale in paths:
        if temp_writer_gone(stale):
            Path(stale).unlink(missing_ok=True)


def remove_stale_temps(path: Path) -> None:
    """Delete the temp files that killed writers of ``path`` left (``.NAME.*.tmp``)."""
    path = Path(path)
    remove_dead_temps(path.parent.glob(f".{_glob_escape(path.name)}.*.tmp"))


def _glob_escape(name: str) -> str:
    return re.sub(r"([*?\[])", r"[\1]", name)


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temp path beside ``path`` to write; when the block ends without error it gets the umask's
    mode and replaces ``path``; on error it is removed and ``path`` is left as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{host_tag()}-{os.getpid()}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, umask_mode())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    remove_stale_temps(path)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())


def atomic_write_json(path: Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False, default=json_default) + "\n").encode())


def json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
