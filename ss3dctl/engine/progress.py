"""One place that decides whether progress bars are shown (``--quiet`` turns them off)."""

from __future__ import annotations

import os
import sys
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")

_QUIET = os.environ.get("SS3DCTL_QUIET", "") not in ("", "0")


def set_quiet(quiet: bool) -> None:
    global _QUIET
    _QUIET = bool(quiet)


def is_quiet() -> bool:
    return _QUIET


def progress(iterable: Iterable[T], desc: str = "", total: int | None = None, unit: str = "it") -> Iterator[T]:
    """A tqdm bar on stderr, or the bare iterable when quiet."""
    if _QUIET:
        return iter(iterable)
    from tqdm import tqdm

    return iter(tqdm(iterable, desc=desc, total=total, unit=unit, file=sys.stderr, leave=False, dynamic_ncols=True))


def echo(message: str) -> None:
    """Print a summary line (always shown: summaries are output, not progress)."""
    print(message, file=sys.stdout, flush=True)
