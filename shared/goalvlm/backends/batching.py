"""Micro-batching: requests from many threads are collected for a short window and run as one batch.

A model server answers several agents at once; one forward pass over a batch of images is much cheaper
on a GPU than one pass per image. Callers block on a ``concurrent.futures.Future``; one worker thread
owns the batch function (and therefore the model), so the model is never entered from two threads.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Generic, TypeVar

ItemT = TypeVar("ItemT")
ResultT = TypeVar("ResultT")


class BatcherClosed(RuntimeError):
    """The batcher was closed before the item could run."""


@dataclass
class _Pending(Generic[ItemT, ResultT]):
    item: ItemT
    future: Future[ResultT]
    enqueued_at: float = field(default_factory=time.monotonic)


@dataclass
class BatcherStats:
    batches: int = 0
    items: int = 0
    largest_batch: int = 0
    failed_batches: int = 0


class MicroBatcher(Generic[ItemT, ResultT]):
    """Groups submitted items into batches of at most ``max_batch`` and runs ``fn_batch`` on each.

    A batch starts when the first item arrives and closes ``window_ms`` later, or as soon as it is full.
    ``fn_batch(items)`` must return one result per item, in order; a result that is an exception instance
    fails only that item's caller. If ``fn_batch`` raises, every caller in the batch gets the exception.
    """

    def __init__(
        self,
        fn_batch: Callable[[list[ItemT]], Sequence[ResultT | BaseException]],
        window_ms: float = 5.0,
        max_batch: int = 8,
        name: str = "microbatcher",
    ) -> None:
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        if window_ms < 0:
            raise ValueError(f"window_ms must be >= 0, got {window_ms}")
        self._fn_batch = fn_batch
        self.window_s = window_ms / 1000.0
        self.max_batch = int(max_batch)
        self.stats = BatcherStats()
        self._pending: deque[_Pending[ItemT, ResultT]] = deque()
        self._cond = threading.Condition()
        self._closed = False
        # daemon: a batch function stuck in a driver call must not keep the process alive at exit
        self._worker = threading.Thread(target=self._run, name=name, daemon=True)
        self._worker.start()

    # -- callers -----------------------------------------------------------------------------------------

    def submit(self, item: ItemT) -> Future[ResultT]:
        future: Future[ResultT] = Future()
        with self._cond:
            if self._closed:
                raise BatcherClosed("the batcher is closed")
            self._pending.append(_Pending(item, future))
            self._cond.notify_all()
        return future

    def __call__(self, item: ItemT, timeout: float | None = None) -> ResultT:
        """Submit and wait; ``TimeoutError`` after ``timeout`` seconds (the item is cancelled if not started)."""
        future = self.submit(item)
        try:
            return future.result(timeout=timeout)
        except TimeoutError:
            future.cancel()
            raise

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self, timeout: float = 5.0) -> None:
        """Stop accepting items, let the queued ones run, and wait at most ``timeout`` seconds for the worker.

        Whatever is still queued when the wait ends fails with ``BatcherClosed``; nothing is left waiting.
        """
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._worker.join(timeout=max(0.0, timeout))
        with self._cond:
            leftovers = list(self._pending)
            self._pending.clear()
        for pending in leftovers:
            if pending.future.set_running_or_notify_cancel():
                pending.future.set_exception(BatcherClosed("the batcher closed before this item ran"))

    def __enter__(self) -> MicroBatcher[ItemT, ResultT]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- worker ------------------------------------------------------------------------------------------

    def _next_batch(self) -> list[_Pending[ItemT, ResultT]] | None:
        with self._cond:
            while not self._pending:
                if self._closed:
                    return None
                self._cond.wait()
            deadline = self._pending[0].enqueued_at + self.window_s
            # when closing, run what is queued at once rather than waiting for stragglers
            while len(self._pending) < self.max_batch and not self._closed:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
            batch = []
            while self._pending and len(batch) < self.max_batch:
                batch.append(self._pending.popleft())
        # callers that gave up (cancelled) before the batch started are dropped here
        return [p for p in batch if p.future.set_running_or_notify_cancel()]

    def _run(self) -> None:
        while True:
            batch = self._next_batch()
            if batch is None:
                return
            if batch:
                self._run_batch(batch)

    def _run_batch(self, batch: list[_Pending[ItemT, ResultT]]) -> None:
        self.stats.batches += 1
        self.stats.items += len(batch)
        self.stats.largest_batch = max(self.stats.largest_batch, len(batch))
        try:
            results = list(self._fn_batch([p.item for p in batch]))
            if len(results) != len(batch):
                raise RuntimeError(f"batch function returned {len(results)} results for {len(batch)} items")
        except BaseException as exc:  # every caller must learn of the failure, whatever it is
            self.stats.failed_batches += 1
            for pending in batch:
                pending.future.set_exception(exc)
            return
        for pending, result in zip(batch, results, strict=True):
            if isinstance(result, BaseException):
                pending.future.set_exception(result)
            else:
                pending.future.set_result(result)
