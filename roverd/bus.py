"""The in-process message bus: typed topics, bounded per-subscriber queues, publish never blocks.

A `Topic[T]` fans each message out to its subscribers. Each subscription has its own bounded queue and a
policy chosen by the subscriber:

- ``latest``: when the queue is full the oldest message is dropped (and counted). For sensor streams and state
  going to the UI, where only the newest value matters.
- ``all``: nothing is ever dropped silently. For commands and the recorder. A full queue is an error: the
  message is still refused (publish must not block or grow without bound), counted as an overflow and logged,
  so a slow consumer shows up on /metrics instead of stalling the control loop.

Publishing is a plain function call (no await): it appends to each queue and wakes the waiting reader, so a
sensor link can never be slowed by a consumer. Callbacks registered with `listen()` run synchronously inside
publish; an exception in one is logged and counted, and the others still receive the message.
"""

from __future__ import annotations

import asyncio
import collections
import logging
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Generic, Literal, TypeVar

if TYPE_CHECKING:
    from roverd.topics import TopicName

T = TypeVar("T")
Policy = Literal["latest", "all"]

log = logging.getLogger(__name__)
YIELD_EVERY = 32  # backlog messages delivered before an async consumer is made to yield once


def _resolve(waiter: asyncio.Future[None]) -> None:
    if not waiter.done():
        waiter.set_result(None)


@dataclass
class SubscriberStats:
    """Counters of one subscription (exported on /metrics)."""

    name: str
    policy: Policy
    delivered: int = 0
    dropped: int = 0
    errors: int = 0


class Subscription(Generic[T]):
    """An async iterator over a topic's messages; `close()` (or leaving `async with`) unsubscribes."""

    def __init__(self, topic: Topic[T], name: str, policy: Policy, maxlen: int) -> None:
        if maxlen < 1:
            raise ValueError(f"subscription queue length must be >= 1, got {maxlen}")
        self.topic = topic
        self.stats = SubscriberStats(name=name, policy=policy)
        self._queue: collections.deque[T] = collections.deque()
        self._maxlen = maxlen
        self._waiter: asyncio.Future[None] | None = None
        self._closed = False
        self._unbroken = 0  # messages delivered since the consumer last suspended

    # -- producer side (called by Topic.publish) --

    def _offer(self, msg: T) -> None:
        if len(self._queue) >= self._maxlen:
            self.stats.dropped += 1
            if self.stats.policy == "latest":
                self._queue.popleft()
            else:
                # An `all` queue that fills is a bug or an overload: refuse, count and say so loudly.
                if self.stats.dropped == 1 or self.stats.dropped % 1000 == 0:
                    log.error(
                        "event=bus_overflow topic=%s subscriber=%s dropped=%d",
                        self.topic.name,
                        self.stats.name,
                        self.stats.dropped,
                    )
                return
        self._queue.append(msg)
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    # -- consumer side --

    def __aiter__(self) -> Subscription[T]:
        return self

    async def __anext__(self) -> T:
        if self._queue:
            # A consumer working through a backlog would otherwise never suspend (the queue is not empty, so
            # nothing is awaited) and could hold the loop, and the control loop with it, for the whole backlog.
            self._unbroken += 1
            if self._unbroken >= YIELD_EVERY:
                self._unbroken = 0
                await asyncio.sleep(0)
        while not self._queue:
            self._unbroken = 0
            if self._closed:
                raise StopAsyncIteration
            self._waiter = asyncio.get_running_loop().create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        self.stats.delivered += 1
        return self._queue.popleft()

    async def wait(self, timeout_s: float | None = None) -> bool:
        """Return once a message is queued (or the subscription is closed), without taking it; with timeout_s,
        at the latest after that many seconds of the loop's time. True when a message is queued (or closed).

        The timeout is one timer that resolves the waiter, not an asyncio.timeout (which cancels the task and
        turns the CancelledError into a TimeoutError): a control loop waits like this every period.
        """
        if timeout_s is None:
            while not self._queue and not self._closed:
                self._waiter = asyncio.get_running_loop().create_future()
                try:
                    await self._waiter
                finally:
                    self._waiter = None
            return True
        if not self._queue and not self._closed:
            loop = asyncio.get_running_loop()
            waiter = self._waiter = loop.create_future()
            timer = loop.call_later(timeout_s, _resolve, waiter)
            try:
                await waiter
            finally:
                self._waiter = None
                timer.cancel()
        return bool(self._queue) or self._closed

    def get_nowait(self) -> T | None:
        """The oldest queued message, or None when the queue is empty."""
        if not self._queue:
            return None
        self.stats.delivered += 1
        return self._queue.popleft()

    def drain(self) -> list[T]:
        """Every queued message, oldest first, emptying the queue."""
        items = list(self._queue)
        self._queue.clear()
        self.stats.delivered += len(items)
        return items

    def __len__(self) -> int:
        return len(self._queue)

    def close(self) -> None:
        """Unsubscribe: no further messages are queued; a waiting reader finishes its iteration."""
        if self._closed:
            return
        self._closed = True
        self.topic._remove(self)
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    async def __aenter__(self) -> Subscription[T]:
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()


@dataclass
class _Listener(Generic[T]):
    name: str
    callback: Callable[[T], None]
    stats: SubscriberStats


@dataclass
class Topic(Generic[T]):
    """A named stream of messages of one type."""

    name: str
    msg_type: type[T]
    published: int = 0
    last: T | None = None
    _subs: list[Subscription[T]] = field(default_factory=list)
    _listeners: list[_Listener[T]] = field(default_factory=list)

    def publish(self, msg: T) -> None:
        """Deliver msg to every subscriber without blocking; never raises because of a subscriber."""
        if not isinstance(msg, self.msg_type):
            raise TypeError(f"topic {self.name} carries {self.msg_type.__name__}, not {type(msg).__name__}")
        self.published += 1
        self.last = msg
        for sub in self._subs:
            sub._offer(msg)
        for listener in self._listeners:
            try:
                listener.callback(msg)
            except Exception:
                listener.stats.errors += 1
                log.exception("event=listener_failed topic=%s listener=%s", self.name, listener.name)
            else:
                listener.stats.delivered += 1

    def subscribe(self, name: str, policy: Policy = "latest", maxlen: int = 64) -> Subscription[T]:
        """A new subscription with its own queue; iterate it with `async for`, close it to unsubscribe."""
        sub = Subscription(self, name, policy, maxlen)
        self._subs.append(sub)
        return sub

    def listen(self, name: str, callback: Callable[[T], None]) -> Callable[[], None]:
        """Call callback(msg) inside publish; returns the function that unsubscribes it."""
        listener = _Listener(name, callback, SubscriberStats(name=name, policy="all"))
        self._listeners.append(listener)

        def unsubscribe() -> None:
            if listener in self._listeners:
                self._listeners.remove(listener)

        return unsubscribe

    def _remove(self, sub: Subscription[T]) -> None:
        if sub in self._subs:
            self._subs.remove(sub)

    def subscriber_stats(self) -> list[SubscriberStats]:
        """Counters of every current subscriber and listener."""
        return [s.stats for s in self._subs] + [li.stats for li in self._listeners]


class Bus:
    """The set of topics of one daemon; a topic is created on first use and its type is then fixed."""

    def __init__(self) -> None:
        self._topics: dict[str, Topic[Any]] = {}

    def topic(self, name: str, msg_type: type[T]) -> Topic[T]:
        """The topic called name, created on first use; asking for it with another type is an error."""
        existing = self._topics.get(name)
        if existing is None:
            created: Topic[T] = Topic(name, msg_type)
            self._topics[name] = created
            return created
        if existing.msg_type is not msg_type:
            raise TypeError(f"topic {name} carries {existing.msg_type.__name__}, not {msg_type.__name__}")
        return existing

    def get(self, spec: TopicName[T]) -> Topic[T]:
        """The topic named by a `roverd.topics` constant."""
        return self.topic(spec.name, spec.msg_type)

    def topics(self) -> list[Topic[Any]]:
        """Every topic created so far."""
        return list(self._topics.values())

    async def stream(self, name: str, msg_type: type[T], sub_name: str) -> AsyncIterator[T]:
        """Convenience: iterate a topic with a `latest` subscription that closes when the iterator does."""
        sub = self.topic(name, msg_type).subscribe(sub_name)
        try:
            async for msg in sub:
                yield msg
        finally:
            sub.close()
