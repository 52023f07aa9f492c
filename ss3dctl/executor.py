"""Run a pure per-shard function over tasks, locally.

The per-shard function is the unit a distributed executor would schedule: it takes a picklable task
(shard in) and returns a picklable result (shard out), with no shared state. ``workers=1`` runs in
this process (easier to debug, no pickling); ``workers>1`` uses a process pool.
"""

from __future__ import annotations

from collections import deque
from concurrent.futures import ProcessPoolExecutor
from typing import Callable, Iterator, Sequence, TypeVar

from ss3dctl.progress import progress

Task = TypeVar("Task")
Result = TypeVar("Result")


def shard_slice(items: Sequence, rank: int, world_size: int) -> list:
    """The items this rank owns: ``sorted(items)[rank::world_size]``."""
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} out of range for world size {world_size}")
    return list(sorted(items))[rank::world_size]


def run_tasks(fn: Callable[[Task], Result], tasks: Sequence[Task], workers: int = 1, desc: str = "", unit: str = "shard") -> Iterator[Result]:
    """Yield ``fn(task)`` for each task, in task order, with a progress bar.

    At most ``2 * workers`` tasks are in flight, so finished results cannot pile up in memory
    while the caller is still writing earlier ones.
    """
    if workers <= 1 or len(tasks) <= 1:
        for task in progress(tasks, desc=desc, total=len(tasks), unit=unit):
            yield fn(task)
        return
    import multiprocessing as mp

    def ordered() -> Iterator[Result]:
        ctx = mp.get_context("forkserver")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            pending: deque = deque()
            it = iter(tasks)
            for task in it:
                pending.append(pool.submit(fn, task))
                if len(pending) >= 2 * workers:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()

    yield from progress(ordered(), desc=desc, total=len(tasks), unit=unit)
