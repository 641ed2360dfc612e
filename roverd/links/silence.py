"""A silence timeout for a stream's reads: one timer per stream instead of a timeout around every read.

The phone link's sockets and the Arduino link's serial port each read in a loop and call a stream lost when no
read completes within a silence; a timeout around every read would build and cancel a timer per frame (50 to
150 a second per stream), where `SilenceWatchdog` stores a time per read and wakes at most once per silence.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator

from roverd.clock import MONOTONIC, Clock


class SilenceWatchdog:
    """Times a read out `silence_s` after it began, through `deadline`: call `restart()` just
    before each read.

    The same rule as a timeout around every read, at a fraction of its cost: `restart()` only stores the time,
    and one timer per stream wakes at most once per `silence_s` while frames flow. When it wakes and no read
    began since it was set, it expires `deadline` (the asyncio.timeout around the reads), so the reading task
    gets TimeoutError `silence_s` after its read began, as a per-read timeout would give it.
    """

    def __init__(self, deadline: asyncio.Timeout, silence_s: float, clock: Clock = MONOTONIC) -> None:
        """Start counting from now; use as a context manager (the timer is cancelled on exit). `clock` is the
        one the event loop runs on (the daemon's)."""
        self._loop = asyncio.get_running_loop()
        self._clock = clock
        self._deadline = deadline
        self.silence_s = silence_s
        self.last = clock.now()
        self._due = self.last + silence_s
        self._handle: asyncio.TimerHandle | None = self._loop.call_later(silence_s, self._check)

    def restart(self) -> None:
        """A read begins: the silence is counted from now."""
        self.last = self._clock.now()

    def _check(self) -> None:
        due = self.last + self.silence_s
        if due <= self._due:  # no read began since the timer was set for this moment
            self._handle = None
            self._deadline.reschedule(-math.inf)  # expires now: the reads end in TimeoutError
        else:
            self._due = due
            self._handle = self._loop.call_later(max(0.0, due - self._clock.now()), self._check)

    def __enter__(self) -> SilenceWatchdog:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None


@contextlib.asynccontextmanager
async def silence_limit(silence_s: float, clock: Clock = MONOTONIC) -> AsyncIterator[SilenceWatchdog]:
    """The reads' `asyncio.timeout` with its `SilenceWatchdog`: call `restart()` just before each read; a read
    that has not returned `silence_s` after it began ends the block with TimeoutError."""
    async with asyncio.timeout(None) as deadline:
        with SilenceWatchdog(deadline, silence_s, clock) as watchdog:
            yield watchdog
