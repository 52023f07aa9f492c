"""Run a pure per-shard function over tasks: in this process, on a local process pool, or as Ray tasks.

The per-shard function takes a picklable task and returns a picklable result, with no shared state,
so any executor gives the same files. ``workers=1`` runs in this process (easy to debug, no pickling);
``workers>1`` uses a process pool whose workers each get ``max(1, cores // workers)`` torch, numba
and BLAS threads, so N workers never oversubscribe the machine. ``kind="ray"`` submits every task
to a Ray cluster (``ray_address``, or a local Ray started here); ``ray`` is an optional extra
(``pip install -e '.[ray]'``) imported only then. ``rank``/``world_size`` (for clusters without Ray)
are applied by the engine: ``tasks[rank::world_size]`` of the sorted task list run here.
"""

from __future__ import annotations

import os
import sys
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Callable, Iterator, Sequence, TypeVar

from ss3dctl.errors import ConfigError, optional_module
from ss3dctl.engine.progress import progress

Task = TypeVar("Task")
Result = TypeVar("Result")

EXECUTORS = ("local", "ray")
THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")


@dataclass(frozen=True)
class ExecutorConfig:
    """Where a step's shards run. Never part of a result's identity: every executor writes the same rows.
    A worker bounds torch to its share of the cores, and an fp32 network's sums then run in another
    order on some CPUs (bench/RESULTS.md, "Determinism across workers"), so its floats can differ by
    rounding."""

    workers: int = 1
    kind: str = "local"
    ray_address: str | None = None
    rank: int = 0
    world_size: int = 1

    def __post_init__(self) -> None:
        if int(self.workers) < 1:
            raise ConfigError(f"--workers must be >= 1, got {self.workers}")
        if self.kind not in EXECUTORS:
            raise ConfigError(f"--executor must be one of {', '.join(EXECUTORS)}, got '{self.kind}'")
        if int(self.world_size) < 1 or not 0 <= int(self.rank) < int(self.world_size):
            raise ConfigError(f"--rank {self.rank} is out of range for --world-size {self.world_size} (0 <= rank < world size)")
        if self.ray_address is not None and self.kind != "ray":
            raise ConfigError("--ray-address needs --executor ray")


def available_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def threads_per_worker(workers: int) -> int:
    return max(1, available_cores() // max(1, int(workers)))


def bound_threads(threads: int) -> None:
    """Bound this process's compute threads: environment first (read when torch/numba/BLAS load),
    then the libraries already loaded."""
    for name in THREAD_ENV:
        os.environ[name] = str(int(threads))
    bound_loaded_libraries(threads)


def bound_loaded_libraries(threads: int) -> None:
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(int(threads))
    if "numba" in sys.modules:
        numba = sys.modules["numba"]
        try:
            numba.set_num_threads(max(1, min(int(threads), int(numba.config.NUMBA_NUM_THREADS))))
        except (AttributeError, ValueError):  # pragma: no cover - numba without a threading layer
            pass


def _call_bounded(fn: Callable, task, threads: int):
    bound_loaded_libraries(threads)  # the task's unpickling may have loaded torch or numba just now
    return fn(task)


def execute(fn: Callable[[Task], Result], tasks: Sequence[Task], config: ExecutorConfig = ExecutorConfig(), desc: str = "",
            unit: str = "shard", keyed: bool = False) -> Iterator:
    """Yield ``fn(task)`` for every task as each finishes (any order), with a progress bar.

    ``keyed``: tasks are ``(key, task)`` pairs and ``(key, fn(task))`` pairs are yielded.
    """
    tasks = list(tasks)
    if not tasks:
        return iter(())
    if config.kind == "ray":
        it = _ray(fn, tasks, config, keyed)
    elif int(config.workers) <= 1 or len(tasks) == 1:
        it = ((t[0], fn(t[1])) if keyed else fn(t) for t in tasks)
    else:
        it = _pool(fn, tasks, int(config.workers), keyed)
    return progress(it, desc=desc, total=len(tasks), unit=unit)


def _pool(fn, tasks, workers: int, keyed: bool) -> Iterator:
    import multiprocessing as mp

    threads = threads_per_worker(workers)
    ctx = mp.get_context("forkserver")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=bound_threads, initargs=(threads,)) as pool:
        pending: dict = {}
        it = iter(tasks)
        # At most 2 * workers tasks in flight: results cannot pile up while earlier ones are consumed.
        for item in it:
            key, task = item if keyed else (None, item)
            pending[pool.submit(_call_bounded, fn, task, threads)] = key
            if len(pending) >= 2 * workers:
                break
        try:
            yield from _drain(pool, pending, it, fn, threads, keyed)
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)  # a failed shard stops the rest before rollback
            raise


def _drain(pool, pending: dict, it, fn, threads: int, keyed: bool) -> Iterator:
    while pending:
        done, _ = wait(pending, return_when=FIRST_COMPLETED)
        for future in done:
            key = pending.pop(future)
            result = future.result()
            yield (key, result) if keyed else result
            nxt = next(it, None)
            if nxt is not None:
                k2, t2 = nxt if keyed else (None, nxt)
                pending[pool.submit(_call_bounded, fn, t2, threads)] = k2


def require_ray():
    """The ``ray`` module, or a one-line ConfigError saying how to install it (checked before any work)."""
    return optional_module("ray", "--executor ray", "pip install 'ray>=2.9' (the ss3dctl[ray] extra)")


def _call_bounded_fresh(fn: Callable, task, threads: int):
    """A Ray worker's call: bound the environment too (numba and BLAS read it when ``fn`` first loads them)."""
    bound_threads(threads)
    return fn(task)


def _ray(fn, tasks, config: ExecutorConfig, keyed: bool) -> Iterator:
    ray = require_ray()
    if not ray.is_initialized():
        # No runtime_env (it makes Ray start a separate, slower worker pool) and no shutdown at the end:
        # the connection, and so the job's warm workers, serve every later phase of this step (mine
        # maps twice); Ray shuts down at interpreter exit on its own.
        try:
            ray.init(address=config.ray_address, log_to_driver=False, include_dashboard=False, configure_logging=False)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = config.ray_address or "a local Ray"
            raise ConfigError(f"could not start or reach {where}: {str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}") from None
    remote = ray.remote(num_cpus=1, max_retries=0)(_call_bounded_fresh)
    refs = {}
    for item in tasks:
        key, task = item if keyed else (None, item)
        refs[remote.remote(fn, task, 1)] = key
    while refs:
        done, _ = ray.wait(list(refs), num_returns=1)
        key = refs.pop(done[0])
        try:
            result = ray.get(done[0])
        except ray.exceptions.RayTaskError as exc:
            cause = getattr(exc, "cause", None)
            raise (cause if isinstance(cause, BaseException) else exc.as_instanceof_cause()) from None
        yield (key, result) if keyed else result
