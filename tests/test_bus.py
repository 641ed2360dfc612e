"""The bus: policies, counters, isolation of failing subscribers, unsubscribe."""

from __future__ import annotations

import asyncio
import inspect
import logging

import pytest

from roverd.bus import Bus
from roverd.messages import CmdVel, EncoderTicks
from roverd.topics import ARDUINO_ENCODERS, CMD_VEL


def enc(i: int) -> EncoderTicks:
    return EncoderTicks(t=float(i), device_ms=i, left_ticks=i, right_ticks=-i)


def test_latest_drops_oldest_and_counts() -> None:
    topic = Bus().get(ARDUINO_ENCODERS)
    sub = topic.subscribe("ui", policy="latest", maxlen=3)
    for i in range(10):
        topic.publish(enc(i))
    assert [m.device_ms for m in sub.drain()] == [7, 8, 9]
    assert sub.stats.dropped == 7
    assert topic.published == 10


def test_all_never_drops_within_capacity() -> None:
    topic = Bus().get(CMD_VEL)
    sub = topic.subscribe("drive", policy="all", maxlen=10_000)
    for i in range(10_000):
        topic.publish(CmdVel(t=i, linear_mps=0.1, angular_rps=0.0))
    got = sub.drain()
    assert len(got) == 10_000 and sub.stats.dropped == 0
    assert [m.t for m in got] == list(range(10_000))


def test_all_overflow_is_counted_and_logged_not_blocking(caplog: pytest.LogCaptureFixture) -> None:
    topic = Bus().get(CMD_VEL)
    sub = topic.subscribe("recorder", policy="all", maxlen=2)
    with caplog.at_level(logging.ERROR):
        for i in range(5):
            topic.publish(CmdVel(t=i, linear_mps=0, angular_rps=0))
    # The oldest are kept (nothing already queued is lost); the overflow is an error on the log and counters.
    assert [m.t for m in sub.drain()] == [0, 1]
    assert sub.stats.dropped == 3
    assert "bus_overflow" in caplog.text


def test_publish_is_not_a_coroutine() -> None:
    topic = Bus().get(ARDUINO_ENCODERS)
    assert not inspect.iscoroutinefunction(topic.publish)
    assert topic.publish(enc(1)) is None


async def test_async_iteration_and_unsubscribe() -> None:
    topic = Bus().get(ARDUINO_ENCODERS)
    sub = topic.subscribe("odometry", policy="all")
    received: list[int] = []

    async def consume() -> None:
        async for msg in sub:
            received.append(msg.device_ms)

    task = asyncio.create_task(consume())
    for i in range(3):
        topic.publish(enc(i))
        await asyncio.sleep(0)
    await asyncio.sleep(0)
    sub.close()
    await asyncio.wait_for(task, 1.0)  # closing ends the iteration
    topic.publish(enc(99))
    assert received == [0, 1, 2]
    assert topic.subscriber_stats() == []


async def test_raising_listener_does_not_disturb_others(caplog: pytest.LogCaptureFixture) -> None:
    topic = Bus().get(ARDUINO_ENCODERS)
    good: list[int] = []

    def bad(msg: EncoderTicks) -> None:
        raise RuntimeError("boom")

    topic.listen("bad", bad)
    topic.listen("good", lambda m: good.append(m.device_ms))
    sub = topic.subscribe("queue", policy="all")
    with caplog.at_level(logging.ERROR):
        for i in range(4):
            topic.publish(enc(i))
    assert good == [0, 1, 2, 3]
    assert [m.device_ms for m in sub.drain()] == [0, 1, 2, 3]
    stats = {s.name: s for s in topic.subscriber_stats()}
    assert stats["bad"].errors == 4 and stats["good"].delivered == 4
    assert "listener_failed" in caplog.text


def test_listener_unsubscribe() -> None:
    topic = Bus().get(ARDUINO_ENCODERS)
    got: list[int] = []
    unsubscribe = topic.listen("x", lambda m: got.append(m.device_ms))
    topic.publish(enc(1))
    unsubscribe()
    unsubscribe()  # safe twice
    topic.publish(enc(2))
    assert got == [1]


def test_topic_type_is_enforced() -> None:
    bus = Bus()
    topic = bus.get(ARDUINO_ENCODERS)
    with pytest.raises(TypeError):
        topic.publish(CmdVel(t=0, linear_mps=0, angular_rps=0))  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        bus.topic("arduino/encoders", CmdVel)
    assert bus.get(ARDUINO_ENCODERS) is topic


async def test_slow_subscriber_does_not_slow_fast_one() -> None:
    topic = Bus().get(ARDUINO_ENCODERS)
    slow = topic.subscribe("slow", policy="latest", maxlen=1)
    fast = topic.subscribe("fast", policy="all", maxlen=1000)
    for i in range(500):
        topic.publish(enc(i))
    assert len(fast) == 500 and len(slow) == 1
    assert slow.get_nowait() == enc(499)


@pytest.mark.allow_blocking
async def test_blocked_loop_is_detected_by_the_debug_loop() -> None:
    # The conftest fixture relies on the debug loop reporting slow callbacks; prove that it does.
    loop = asyncio.get_running_loop()
    assert loop.get_debug() and loop.slow_callback_duration <= 0.05
    import time

    seen: list[str] = []
    handler = logging.Handler()
    handler.emit = lambda record: seen.append(record.getMessage())  # type: ignore[method-assign]
    logging.getLogger("asyncio").addHandler(handler)
    try:
        loop.call_soon(time.sleep, 0.08)
        await asyncio.sleep(0.01)
    finally:
        logging.getLogger("asyncio").removeHandler(handler)
    assert any("took" in m for m in seen)


async def test_wait_with_timeout_wakes_on_a_message_or_after_the_timeout() -> None:
    """A control loop's wait: returns True as soon as a command is queued, False after timeout_s without one,
    and leaves no timer behind either way."""
    loop = asyncio.get_running_loop()
    topic = Bus().get(CMD_VEL)
    sub = topic.subscribe("drive", policy="all")
    t0 = loop.time()
    assert await sub.wait(0.05) is False
    assert 0.05 <= loop.time() - t0 < 0.15
    loop.call_later(0.02, topic.publish, CmdVel(t=0.0, linear_mps=0.2, angular_rps=0.0))
    t0 = loop.time()
    assert await sub.wait(1.0) is True
    assert loop.time() - t0 < 0.5  # woken by the message, not the 1 s timeout
    assert await sub.wait(0.0) is True  # already queued: no wait at all
    assert [m.linear_mps for m in sub.drain()] == [0.2]
    timers = [h for h in loop._scheduled if not h.cancelled()]  # type: ignore[attr-defined]
    assert not any(getattr(h._callback, "__name__", "") == "_resolve" for h in timers)  # type: ignore[attr-defined]
    sub.close()
    assert await sub.wait(1.0) is True  # closed: returns at once
