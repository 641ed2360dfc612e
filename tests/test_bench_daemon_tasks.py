"""bench/daemon_tasks.py charges each callback's CPU to its task: a busy task gets what it burned, a sleeper
next to it little, and every WebSocket client's sender shares one row."""

from __future__ import annotations

import asyncio
import asyncio.events
import time

from bench import daemon_tasks


def test_each_task_is_charged_its_own_cpu() -> None:
    daemon_tasks._restart()
    original = asyncio.events.Handle._run
    asyncio.events.Handle._run = daemon_tasks._timed  # type: ignore[method-assign]

    async def busy() -> None:
        for _ in range(5):
            end = time.thread_time() + 0.01
            while time.thread_time() < end:
                pass
            await asyncio.sleep(0)

    async def sleeper() -> None:
        for _ in range(5):
            await asyncio.sleep(0.005)

    async def main() -> None:
        await asyncio.gather(asyncio.create_task(busy(), name="busy"), asyncio.create_task(sleeper(), name="nap"),
                             asyncio.create_task(sleeper(), name="ws_sender_127.0.0.1:7f39e3f074d0"),
                             asyncio.create_task(sleeper(), name="ws_sender_10.0.0.2:7f39e3f23610"))

    try:
        asyncio.run(main())
    finally:
        asyncio.events.Handle._run = original  # type: ignore[method-assign]
    rows = dict(daemon_tasks._counts)
    busy_cpu, busy_wakes = rows["task busy: test_each_task_is_charged_its_own_cpu.<locals>.busy"]
    assert 0.05 <= busy_cpu < 0.2 and busy_wakes >= 5
    nap_cpu, _ = rows["task nap: test_each_task_is_charged_its_own_cpu.<locals>.sleeper"]
    assert nap_cpu < 0.02
    _, sender_wakes = rows["task ws_sender: test_each_task_is_charged_its_own_cpu.<locals>.sleeper"]
    assert sender_wakes >= 12  # both clients' tasks in one row
