"""One writer per output: a lock beside each output folder or file, held for the writer's whole life.

``OUT`` is guarded by ``PARENT/.OUT.lock`` (beside it, not inside: a writer that is refused, or
that fails and rolls back, never removes anything in ``OUT``, and ``--force`` replacing ``OUT``
cannot take the lock with it). The lock is taken before the writer looks at ``OUT`` at all (its
``--force`` check, its stamp, its rollback list) and released when it ends, whether it finished or
failed. A second writer of the same output gets :class:`~ss3dctl.errors.OutputBusyError` (one
line: which process on which host holds it) and touches nothing.

The exclusion is the kernel's ``flock`` on the lock file, so a writer that is killed (even with
SIGKILL) or crashes releases it with its process; the file it leaves records its pid and host,
and the next writer simply takes it over. Where the file system has no ``flock``, the recorded pid
decides instead: a lock of this host whose process is gone is taken over, any other is refused.

Ranks of one step (``--rank R --world-size W``, W > 1) write disjoint shards of one folder, so each
rank has its own lock (``.OUT.rank-R.lock``): two runs of one rank exclude each other, different
ranks do not.
"""

from __future__ import annotations

import errno
import json
import os
import socket
import sys
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Iterator, Sequence

from ss3dctl.engine.files import pid_alive, umask_mode
from ss3dctl.errors import InputError, OutputBusyError

_NO_FLOCK = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL}


def lock_path(target: Path, rank: int = 0, world_size: int = 1) -> Path:
    target = Path(target).resolve()  # two spellings (or symlinks) of one output share its lock
    return target.parent / (f".{target.name}" + (f".rank-{rank}" if world_size > 1 else "") + ".lock")


class OutputLock:
    """The lock of one output (module docstring). Use as a context manager."""

    def __init__(self, target: Path, rank: int = 0, world_size: int = 1):
        self.target = Path(target)
        self.path = lock_path(target, rank, world_size)
        self.fd: int | None = None
        self.made_parents: list[Path] = []

    def __enter__(self) -> "OutputLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> bool:
        self.release()
        return False

    def acquire(self) -> None:
        missing = [p for p in (self.path.parent, *self.path.parent.parents) if not p.exists()]
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"{self.target}: cannot create its folder ({exc.strerror or exc})") from None
        self.made_parents = missing  # innermost first: removed again on release if still empty
        try:
            while self.fd is None:
                self._try_once()
        except BaseException:
            self._remove_made_parents()
            raise

    def _try_once(self) -> None:
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, umask_mode())
        except OSError as exc:
            raise InputError(f"{self.target}: cannot create the lock file {self.path} ({exc.strerror or exc})") from None
        try:
            import fcntl

            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(fd)
            os.close(fd)
            raise self.busy(holder) from None
        except (ImportError, OSError) as exc:
            os.close(fd)
            if isinstance(exc, OSError) and exc.errno not in _NO_FLOCK:
                raise
            self._acquire_by_pid()
            return
        try:  # the file we locked must still be the lock (a releasing holder unlinks it)
            same = os.path.samestat(os.fstat(fd), os.stat(self.path))
        except FileNotFoundError:
            same = False
        if not same:
            os.close(fd)
            return
        _write_holder(fd)
        self.fd = fd

    def _acquire_by_pid(self) -> None:
        """No flock here: an O_EXCL lock file; one of this host whose pid is gone is taken over."""
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, umask_mode())
            except FileExistsError:
                fd = os.open(self.path, os.O_RDONLY)
                holder = _read_holder(fd)
                os.close(fd)
                if holder.get("host") == socket.gethostname() and not pid_alive(int(holder.get("pid", -1))):
                    self.path.unlink(missing_ok=True)  # stale: its writer is gone
                    continue
                raise self.busy(holder) from None
            _write_holder(fd)
            self.fd = fd
            return
        raise self.busy({})

    def busy(self, holder: dict) -> OutputBusyError:
        who = f"pid {holder.get('pid', '?')} on {holder.get('host', '?')}, since {holder.get('since', '?')}" if holder else "another process"
        return OutputBusyError(f"{self.target}: another ss3dctl run is writing it ({who}); wait for it to end or choose another "
                               f"output (the lock is {self.path})")

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            if os.path.samestat(os.fstat(self.fd), os.stat(self.path)):
                self.path.unlink()  # while still holding it: a waiting writer then re-creates it
        except OSError:
            pass
        os.close(self.fd)
        self.fd = None
        self._remove_made_parents()

    def _remove_made_parents(self) -> None:
        for folder in self.made_parents:
            try:
                folder.rmdir()  # only if empty: the writer failed before anything stayed there
            except OSError:
                break


def _write_holder(fd: int) -> None:
    info = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "command": " ".join(sys.argv)[:300]}
    os.ftruncate(fd, 0)
    os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)


def _read_holder(fd: int) -> dict:
    try:
        data = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
    except (OSError, ValueError, UnicodeDecodeError):
        return {}
    return data if isinstance(data, dict) else {}


@contextmanager
def hold(targets: Sequence[Path], rank: int = 0, world_size: int = 1) -> Iterator[None]:
    """Hold the locks of every output in ``targets`` (taken in path order) for the block."""
    with ExitStack() as stack:
        unique = {Path(t).resolve(): Path(t) for t in targets}  # the given spelling names it in a refusal
        for resolved in sorted(unique):
            stack.enter_context(OutputLock(unique[resolved], rank, world_size))
        yield
