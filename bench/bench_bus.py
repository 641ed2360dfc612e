"""Bus throughput (1 publisher -> 10 subscribers) and publish latency."""

from __future__ import annotations

import asyncio
import statistics
import time

from roverd.bus import Bus
from roverd.messages import EncoderTicks
from roverd.topics import ARDUINO_ENCODERS


async def _fanout(n_msgs: int, n_subs: int) -> float:
    """Messages/s delivered end to end: publish n_msgs while n_subs consumer tasks read them all."""
    topic = Bus().get(ARDUINO_ENCODERS)
    subs = [topic.subscribe(f"s{i}", policy="all", maxlen=n_msgs) for i in range(n_subs)]
    received = [0] * n_subs

    async def consume(i: int) -> None:
        async for _ in subs[i]:
            received[i] += 1
            if received[i] == n_msgs:
                return

    msg = EncoderTicks(t=0.0, device_ms=0, left_ticks=1, right_ticks=2)
    start = time.perf_counter()
    tasks = [asyncio.create_task(consume(i)) for i in range(n_subs)]
    batch = 100
    for _ in range(0, n_msgs, batch):
        for _ in range(batch):
            topic.publish(msg)
        await asyncio.sleep(0)  # let consumers run, as a real link yields between reads
    await asyncio.gather(*tasks)
    elapsed = time.perf_counter() - start
    assert received == [n_msgs] * n_subs
    return n_msgs / elapsed


def _publish_latency_us(n: int, n_subs: int) -> tuple[float, float]:
    """Median and p99 time of one publish() call with n_subs latest-subscribers, microseconds."""
    topic = Bus().get(ARDUINO_ENCODERS)
    for i in range(n_subs):
        topic.subscribe(f"s{i}", policy="latest", maxlen=8)
    msg = EncoderTicks(t=0.0, device_ms=0, left_ticks=1, right_ticks=2)
    samples = []
    clock = time.perf_counter_ns
    for _ in range(n):
        t0 = clock()
        topic.publish(msg)
        samples.append((clock() - t0) / 1000)
    samples.sort()
    return statistics.median(samples), samples[int(0.99 * (len(samples) - 1))]


def run(quick: bool = False) -> dict[str, float | int | str]:
    """Bus benchmark numbers."""
    n = 2_000 if quick else 50_000
    rates = [asyncio.run(_fanout(n, 10)) for _ in range(1 if quick else 5)]
    p50, p99 = _publish_latency_us(n, 10)
    return {
        "fanout_1_to_10_msgs_per_s (median, per subscriber)": statistics.median(rates),
        "fanout_1_to_10_deliveries_per_s": statistics.median(rates) * 10,
        "publish_latency_10_subs_us_p50": p50,
        "publish_latency_10_subs_us_p99": p99,
    }
