"""The one clock of a daemon: live on the monotonic wall clock, headless and in tests on virtual time.

Every component that reads the time for behaviour (stamps, deadlines, the deadman, rates) asks its `Clock`:
`now()` (monotonic seconds) and `sleep(dt)`. `MonotonicClock` is the live one. `VirtualClock` keeps virtual
seconds; the event loop it makes (`VirtualClock.run(coro)`, `new_loop()`) reads its `time()` from that clock,
so `asyncio.sleep`, `loop.call_later`, `asyncio.timeout` and `asyncio.wait(timeout=)` all follow virtual time
without any call site knowing. When nothing is ready to run the loop jumps virtual time to its next timer:
a simulated minute takes as long as the CPU needs for the work in it, not a minute.

Real I/O still works on the virtual loop (the simulated Arduino's pseudo-terminal, the phone's WebSocket, the
HTTP API): before each jump the selector is polled without waiting (and for `real_poll_s` of real time, when
set), so data already delivered is read at the virtual instant it was sent. Loopback sockets deliver within the
send call. A pty does not: it hands bytes over through the kernel's workqueue, within 0.1 ms on an idle machine
but 5-10 ms later on a loaded one, and a real wait before every jump would cost that much each time. So the
two ends of a pty in this process count what they move: the writer calls `note_sent(n)`, the reader
`note_received(n)` (the Arduino link and the simulated Arduino do), and while bytes are in flight the loop
waits for them in real time (up to `FLIGHT_TIMEOUT_S`, after which the count is dropped: a reader that went
away) instead of jumping. Every frame is therefore read before virtual time moves on, however loaded
the machine.

While a job runs in an executor thread (`asyncio.to_thread`, `getaddrinfo`) virtual time does not jump at all:
the loop waits in real time, so a thread's work never looks like a timeout. Child processes are not followed
(HIL follows simavr's own clock instead). With nothing scheduled and no job out, the loop blocks on real I/O
as an ordinary loop does.

On a virtual loop asyncio's debug-mode slow-callback check measures virtual time, which callbacks never
advance: a blocking call is not reported there.
"""

from __future__ import annotations

import asyncio
import selectors
import time
from collections.abc import Callable, Coroutine
from concurrent.futures import Executor
from typing import Any, Protocol, TypeVar, TypeVarTuple

T = TypeVar("T")
Ts = TypeVarTuple("Ts")

REAL_POLL_S = 0.0  # real wait before each jump (epoll rounds it up to whole ms); 0: only what has arrived
FLIGHT_TIMEOUT_S = 0.1  # most real time to wait for bytes counted in flight before giving up on them
EXECUTOR_POLL_S = 0.002  # real wait per loop pass while an executor job is out (virtual time stands still)


class Clock(Protocol):
    """Monotonic seconds and a sleep on the same time base."""

    def now(self) -> float:
        """Monotonic time, s."""
        ...

    async def sleep(self, dt_s: float) -> None:
        """Wait dt_s seconds of this clock's time."""
        ...


class MonotonicClock:
    """The live clock: `time.monotonic()`, which is also what a standard asyncio loop's `time()` reads."""

    def now(self) -> float:
        """time.monotonic(), s."""
        return time.monotonic()

    async def sleep(self, dt_s: float) -> None:
        """asyncio.sleep(dt_s)."""
        await asyncio.sleep(dt_s)

    def __repr__(self) -> str:
        return "MonotonicClock()"


MONOTONIC = MonotonicClock()


class VirtualClock:
    """Virtual seconds, advanced by its event loop (or by hand with `advance_to` when no loop runs)."""

    def __init__(self, start_s: float = 0.0, real_poll_s: float = REAL_POLL_S) -> None:
        self._now_s = start_s
        self.real_poll_s = real_poll_s
        self.jumps = 0  # how many times the loop jumped to its next timer

    def now(self) -> float:
        """The virtual time, s."""
        return self._now_s

    async def sleep(self, dt_s: float) -> None:
        """asyncio.sleep(dt_s) on the running loop, which must be this clock's."""
        loop = asyncio.get_running_loop()
        if not isinstance(loop, VirtualTimeLoop) or loop.clock is not self:
            raise RuntimeError("VirtualClock.sleep outside the loop of that clock")
        await asyncio.sleep(dt_s)

    def advance_to(self, t_s: float) -> None:
        """Move virtual time forward to t_s, s (a driver that steps time itself; never backwards)."""
        if t_s < self._now_s:
            raise ValueError(f"virtual time cannot go back from {self._now_s} to {t_s}")
        self._now_s = t_s

    def new_loop(self) -> VirtualTimeLoop:
        """An event loop that runs on this clock."""
        return VirtualTimeLoop(self)

    def run(self, main: Coroutine[Any, Any, T], debug: bool | None = None) -> T:
        """asyncio.run(main) on a loop of this clock."""
        with asyncio.Runner(debug=debug, loop_factory=self.new_loop) as runner:
            return runner.run(main)

    def __repr__(self) -> str:
        return f"VirtualClock(now={self._now_s:.6f})"


def note_sent(nbytes: int) -> None:
    """Tell the running loop that nbytes were written to a reader in this process (a pty peer) that will call
    note_received: a virtual loop does not jump while they are on their way. Elsewhere a no-op."""
    loop = asyncio.get_running_loop()
    if isinstance(loop, VirtualTimeLoop):
        loop.bytes_in_flight += nbytes


def note_received(nbytes: int) -> None:
    """Tell the running loop that nbytes noted by note_sent have been read."""
    loop = asyncio.get_running_loop()
    if isinstance(loop, VirtualTimeLoop):
        loop.bytes_in_flight = max(0, loop.bytes_in_flight - nbytes)


class _VirtualSelector(selectors.BaseSelector):
    """The loop's selector: real readiness first, then a jump of virtual time instead of a real wait."""

    def __init__(self, clock: VirtualClock, loop: VirtualTimeLoop) -> None:
        self._inner = selectors.DefaultSelector()
        self._clock = clock
        self._loop = loop

    def register(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        return self._inner.register(fileobj, events, data)

    def unregister(self, fileobj: Any) -> selectors.SelectorKey:
        return self._inner.unregister(fileobj)

    def modify(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        return self._inner.modify(fileobj, events, data)

    def get_key(self, fileobj: Any) -> selectors.SelectorKey:
        return self._inner.get_key(fileobj)

    def get_map(self) -> Any:
        return self._inner.get_map()

    def close(self) -> None:
        self._inner.close()

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        # timeout is how long asyncio would wait: 0 (work is ready), None (no timer), or until the next timer.
        events = self._inner.select(0)
        if events or timeout is not None and timeout <= 0:
            return events
        loop = self._loop
        if loop.executor_jobs:
            # A thread is working for the loop: wait for it in real time, virtual time stands still.
            return self._inner.select(EXECUTOR_POLL_S if timeout is None else min(timeout, EXECUTOR_POLL_S))
        if loop.bytes_in_flight:
            events = self._inner.select(FLIGHT_TIMEOUT_S)
            if not events:
                loop.bytes_in_flight = 0  # their reader is gone (a closed port): stop waiting for them
            return events
        if self._clock.real_poll_s > 0:
            events = self._inner.select(self._clock.real_poll_s)
            if events:
                return events
        if timeout is None:
            return self._inner.select(None)  # nothing will ever happen in virtual time: wait for real I/O
        self._clock.advance_to(self._clock.now() + timeout)
        self._clock.jumps += 1
        return []


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    """A selector event loop whose `time()` is a VirtualClock's, jumping to the next timer when idle."""

    def __init__(self, clock: VirtualClock) -> None:
        self.clock = clock
        self.executor_jobs = 0  # run_in_executor jobs not done yet
        self.bytes_in_flight = 0  # note_sent less note_received
        super().__init__(_VirtualSelector(clock, self))

    def time(self) -> float:
        """The virtual time, s."""
        return self.clock.now()

    def run_in_executor(self, executor: Executor | None, func: Callable[[*Ts], T],
                        *args: *Ts) -> asyncio.Future[T]:
        """As asyncio's, and virtual time does not jump until the job is done."""
        fut = super().run_in_executor(executor, func, *args)
        self.executor_jobs += 1

        def done(_: asyncio.Future[T]) -> None:
            self.executor_jobs -= 1

        fut.add_done_callback(done)
        return fut
