"""The harness's blocked-loop check (tests/conftest.py) tells a callback that blocks from one that lost its core:
what it measures of each handle it runs."""

from __future__ import annotations

import asyncio
import gc
import time

from tests import conftest


def _run_one(callback: object) -> tuple[float, bool]:
    loop = asyncio.new_event_loop()
    try:
        handle = asyncio.Handle(callback, (), loop)  # type: ignore[arg-type]
        handle._run()
    finally:
        loop.close()
    return conftest._last_run.cpu_s, conftest._last_run.preempted


def test_a_blocking_sleep_counts_as_blocking() -> None:
    # waited on its own (a voluntary switch): the check fails it, unless the thread was also preempted after
    # it woke (the other worker had the core then), which a loaded machine does now and then: a few tries
    runs = [_run_one(lambda: time.sleep(0.08)) for _ in range(5)]
    assert all(cpu_s < 0.02 for cpu_s, _ in runs)
    assert not all(preempted for _, preempted in runs), runs


def test_work_on_the_cpu_is_counted() -> None:
    def spin() -> None:
        end = time.thread_time() + 0.06
        while time.thread_time() < end:
            pass

    cpu_s, _ = _run_one(spin)
    assert cpu_s >= 0.06


def test_a_collection_of_the_test_processs_heap_is_not_the_callbacks() -> None:
    heap = [[i] for i in range(1_000_000)]  # a heap a collection takes tens of ms to walk

    def collect() -> None:
        gc.collect()

    start = time.thread_time()
    cpu_s, _ = _run_one(collect)
    spent = time.thread_time() - start
    del heap
    assert spent > 0.02 and cpu_s < 0.25 * spent
