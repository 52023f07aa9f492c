"""Batches made by a background thread ahead of the model (``TrainConfig.prefetch``)."""

from __future__ import annotations

__all__ = ["Prefetch"]


class Prefetch:
    """Iterate ``make(k)`` for k in range(n) with a background thread ``depth`` batches ahead, so the
    numpy/numba data preparation (which releases the GIL) overlaps the model's step. The batches
    come in order, so training is exactly what it is without it; an exception raised while making
    a batch is raised again here, and ``close`` stops the thread. ``cpu_seconds``: the CPU time the
    thread spent making batches (its work, however the cores were shared)."""

    def __init__(self, make, n: int, depth: int):
        import queue
        import threading

        self._queue: "queue.Queue" = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        self._n = n
        self.cpu_seconds = 0.0
        self._thread = threading.Thread(target=self._run, args=(make,), name="ss3dctl-batches", daemon=True)
        self._thread.start()

    def _run(self, make) -> None:
        import queue
        import time

        for k in range(self._n):
            t0 = time.thread_time()
            try:
                item = (True, make(k))
            except BaseException as exc:  # handed to the consumer, which raises it
                item = (False, exc)
            self.cpu_seconds += time.thread_time() - t0
            while not self._stop.is_set():
                try:
                    self._queue.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if self._stop.is_set() or not item[0]:
                return

    def __iter__(self):
        for _ in range(self._n):
            ok, value = self._queue.get()
            if not ok:
                self.close()
                raise value
            yield value

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
