"""MicroBatcher: routing, batch bounds, the window, failures and shutdown."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
from goalvlm.backends.batching import BatcherClosed, MicroBatcher


def test_results_are_routed_to_their_callers_and_concurrent_items_share_a_batch():
    seen_batches: list[list[int]] = []

    def square_all(items: list[int]) -> list[int]:
        seen_batches.append(list(items))
        return [i * i for i in items]

    with MicroBatcher(square_all, window_ms=50.0, max_batch=64) as batcher:
        start = threading.Barrier(16)

        def call(i: int) -> int:
            start.wait()
            return batcher(i, timeout=5.0)

        with ThreadPoolExecutor(16) as pool:
            results = list(pool.map(call, range(16)))
    assert results == [i * i for i in range(16)]
    assert sorted(i for batch in seen_batches for i in batch) == list(range(16))
    # 16 callers released together inside a 50 ms window cannot need 16 separate passes
    assert len(seen_batches) < 16
    assert batcher.stats.items == 16


def test_batch_size_is_bounded_by_max_batch():
    sizes: list[int] = []
    gate = threading.Event()

    def slow_identity(items: list[int]) -> list[int]:
        gate.wait(5.0)
        sizes.append(len(items))
        return items

    batcher = MicroBatcher(slow_identity, window_ms=300.0, max_batch=3)
    try:
        futures = [batcher.submit(i) for i in range(10)]
        gate.set()
        assert [f.result(timeout=5.0) for f in futures] == list(range(10))
    finally:
        batcher.close()
    assert max(sizes) <= 3
    assert sum(sizes) == 10
    assert batcher.stats.largest_batch == 3  # the first 3 were queued before the window closed


def test_window_is_respected():
    window_ms = 300.0
    started: list[float] = []

    def record(items: list[float]) -> list[float]:
        started.append(time.monotonic())
        return items

    with MicroBatcher(record, window_ms=window_ms, max_batch=8) as batcher:
        t0 = time.monotonic()
        first = batcher.submit(t0)
        time.sleep(0.02)
        second = batcher.submit(time.monotonic())  # arrives inside the window: same batch
        first.result(timeout=5.0)
        second.result(timeout=5.0)
    assert len(started) == 1
    assert started[0] - t0 >= window_ms / 1000.0 * 0.95
    assert batcher.stats.batches == 1 and batcher.stats.items == 2


def test_full_batch_does_not_wait_for_the_window():
    with MicroBatcher(lambda items: items, window_ms=10_000.0, max_batch=2) as batcher:
        t0 = time.monotonic()
        futures = [batcher.submit(i) for i in range(2)]
        assert [f.result(timeout=5.0) for f in futures] == [0, 1]
        assert time.monotonic() - t0 < 5.0


def test_an_exception_in_the_batch_function_reaches_every_caller_and_the_batcher_survives():
    calls = {"n": 0}

    def flaky(items: list[int]) -> list[int]:
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("model exploded")
        return items

    with MicroBatcher(flaky, window_ms=50.0, max_batch=8) as batcher:
        futures = [batcher.submit(i) for i in range(4)]
        for f in futures:
            with pytest.raises(RuntimeError, match="model exploded"):
                f.result(timeout=5.0)
        assert batcher(7, timeout=5.0) == 7
    assert batcher.stats.failed_batches == 1


def test_per_item_exception_fails_only_that_caller():
    def reject_odd(items: list[int]) -> list[int | Exception]:
        return [ValueError(f"odd {i}") if i % 2 else i for i in items]

    with MicroBatcher(reject_odd, window_ms=30.0, max_batch=8) as batcher:
        futures = [batcher.submit(i) for i in range(4)]
        assert futures[0].result(timeout=5.0) == 0
        assert futures[2].result(timeout=5.0) == 2
        with pytest.raises(ValueError, match="odd 1"):
            futures[1].result(timeout=5.0)


def test_wrong_number_of_results_is_an_error_not_a_hang():
    with MicroBatcher(lambda items: items[:-1], window_ms=30.0, max_batch=8) as batcher:
        futures = [batcher.submit(i) for i in range(3)]
        for f in futures:
            with pytest.raises(RuntimeError, match="2 results for 3 items"):
                f.result(timeout=5.0)


def test_shutdown_does_not_hang_and_resolves_every_future():
    release = threading.Event()

    def stuck(items: list[int]) -> list[int]:
        release.wait(10.0)
        return items

    batcher = MicroBatcher(stuck, window_ms=0.0, max_batch=1)
    futures = [batcher.submit(i) for i in range(5)]
    time.sleep(0.05)  # the first item is now inside the stuck batch function
    t0 = time.monotonic()
    batcher.close(timeout=0.3)
    assert time.monotonic() - t0 < 2.0
    with pytest.raises(BatcherClosed):
        batcher.submit(99)
    # queued items were failed, not left waiting
    for f in futures[1:]:
        with pytest.raises(BatcherClosed):
            f.result(timeout=1.0)
    release.set()
    assert futures[0].result(timeout=5.0) == 0


def test_close_drains_queued_items_when_the_function_is_quick():
    with MicroBatcher(lambda items: [i + 1 for i in items], window_ms=1000.0, max_batch=8) as batcher:
        futures = [batcher.submit(i) for i in range(3)]
    # leaving the context closed it; the window was cut short and the items still ran
    assert [f.result(timeout=1.0) for f in futures] == [1, 2, 3]


def test_timed_out_caller_is_cancelled_and_skipped():
    release = threading.Event()
    ran: list[int] = []

    def blocking(items: list[int]) -> list[int]:
        ran.extend(items)
        release.wait(5.0)
        return items

    with MicroBatcher(blocking, window_ms=0.0, max_batch=1) as batcher:
        first = batcher.submit(1)
        time.sleep(0.05)
        with pytest.raises(TimeoutError):
            batcher(2, timeout=0.05)
        release.set()
        assert first.result(timeout=5.0) == 1
        assert batcher(3, timeout=5.0) == 3
    assert ran == [1, 3]


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError):
        MicroBatcher(lambda items: items, max_batch=0)
    with pytest.raises(ValueError):
        MicroBatcher(lambda items: items, window_ms=-1.0)
