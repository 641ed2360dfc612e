"""`roverd` with its event loop's CPU counted per task: what each link, node and client costs.

    python bench/daemon_tasks.py OUT.json run --serial ... --phone ...

Every callback the loop runs is timed on the thread's CPU clock and charged to its task (by the task's name,
a client's address left out, and its coroutine) or, for a plain callback (a transport's read, a future's
result), to the callback's name. SIGUSR1 starts the count afresh (after a warm-up); at exit OUT.json holds,
per row, the CPU seconds and the number of wake-ups, beside the window's wall time and the main thread's
whole CPU (the loop's own work, selecting and scheduling, is the difference). Timing a callback costs two
clock reads (~1 us), a few percent of the cheapest ones. `python -m bench.bench_daemon --tasks` runs it.
"""

from __future__ import annotations

import asyncio.events
import atexit
import json
import re
import signal
import sys
import time
from collections import defaultdict
from typing import Any

_counts: defaultdict[str, list[float]] = defaultdict(lambda: [0.0, 0])
_start = [time.monotonic(), time.thread_time()]
_run = asyncio.events.Handle._run


def _key(handle: asyncio.events.Handle) -> str:
    callback: Any = handle._callback
    owner = getattr(callback, "__self__", None)
    if isinstance(owner, asyncio.Task):
        name = re.sub(r"_\d+\.\d+\.\d+\.\d+:\S+$", "", owner.get_name())  # one row for every WebSocket client
        name = re.sub(r" \S+://\S+$", "", name)  # a phone stream's task named after its URL: its role alone
        name = re.sub(r"^Task-\d+$", "task", name)
        return f"task {name}: {getattr(owner.get_coro(), '__qualname__', '?')}"
    return f"callback {getattr(callback, '__qualname__', type(callback).__name__)}"


def _timed(self: asyncio.events.Handle) -> None:
    t0 = time.thread_time()
    _run(self)
    row = _counts[_key(self)]
    row[0] += time.thread_time() - t0
    row[1] += 1


def _restart(*_: object) -> None:
    _counts.clear()
    _start[:] = [time.monotonic(), time.thread_time()]


def _write(path: str) -> None:
    report = {"wall_s": time.monotonic() - _start[0], "thread_cpu_s": time.thread_time() - _start[1],
              "rows": {k: {"cpu_s": v[0], "wakes": int(v[1])} for k, v in _counts.items()}}
    with open(path, "w") as out:
        json.dump(report, out)


def main() -> int:
    out, argv = sys.argv[1], sys.argv[2:]
    asyncio.events.Handle._run = _timed  # type: ignore[method-assign]
    signal.signal(signal.SIGUSR1, _restart)
    atexit.register(_write, out)
    from roverd.cli import main as roverd_main

    return roverd_main(argv)


if __name__ == "__main__":
    sys.exit(main())
