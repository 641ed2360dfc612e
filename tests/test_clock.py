"""roverd.clock: the virtual-time loop follows asyncio's timers, keeps real I/O, and waits for threads."""

from __future__ import annotations

import asyncio
import os
import pty
import time
import tty

import pytest

from roverd.clock import FLIGHT_TIMEOUT_S, MONOTONIC, VirtualClock, note_received, note_sent


def test_monotonic_clock_is_the_standard_loops_time() -> None:
    async def main() -> tuple[float, float, float]:
        return MONOTONIC.now(), asyncio.get_running_loop().time(), MONOTONIC.now()

    a, loop_t, b = asyncio.run(main())
    assert a <= loop_t <= b


def test_a_virtual_hour_of_timers_takes_a_fraction_of_a_second() -> None:
    clock = VirtualClock(start_s=100.0)
    fired: list[float] = []

    async def main() -> None:
        loop = asyncio.get_running_loop()
        loop.call_later(1800.0, lambda: fired.append(loop.time()))
        for _ in range(3600):
            await clock.sleep(1.0)
        with pytest.raises(TimeoutError):
            async with asyncio.timeout(5.0):
                await asyncio.Event().wait()

    started = time.perf_counter()
    clock.run(main())
    wall = time.perf_counter() - started
    assert clock.now() == pytest.approx(100.0 + 3600.0 + 5.0, abs=1e-6)
    assert fired == [pytest.approx(1900.0, abs=1e-6)]
    assert clock.jumps >= 3601  # each timer was reached by a jump, not by waiting
    assert wall < 60.0  # an hour on the wall clock


def test_sleep_of_a_virtual_clock_refuses_another_loop() -> None:
    with pytest.raises(RuntimeError, match="outside the loop"):
        asyncio.run(VirtualClock().sleep(0.1))


def test_advance_by_hand_never_goes_back() -> None:
    clock = VirtualClock()
    clock.advance_to(2.5)
    assert clock.now() == 2.5
    with pytest.raises(ValueError, match="cannot go back"):
        clock.advance_to(1.0)


def test_pty_data_is_read_at_the_virtual_instant_it_was_written() -> None:
    clock = VirtualClock()
    master, slave = pty.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    seen: list[tuple[float, bytes]] = []

    async def main() -> None:
        loop = asyncio.get_running_loop()
        got = asyncio.Event()

        def on_readable() -> None:
            data = os.read(slave, 100)
            note_received(len(data))
            seen.extend((loop.time(), data[i:i + 2]) for i in range(0, len(data), 2))
            if len(seen) == 50:
                got.set()

        loop.add_reader(slave, on_readable)
        try:
            for i in range(50):
                note_sent(os.write(master, b"%02d" % i))
                await asyncio.sleep(0.02)  # a 50 Hz sender: each write is read before the next jump
            async with asyncio.timeout(1.0):
                await got.wait()
        finally:
            loop.remove_reader(slave)

    try:
        clock.run(main())
    finally:
        os.close(master)
        os.close(slave)
    assert [d for _, d in seen] == [b"%02d" % i for i in range(50)]
    lateness = [t - 0.02 * i for i, (t, _) in enumerate(seen)]
    assert max(lateness) < 1e-6


def test_bytes_noted_for_a_reader_that_went_away_hold_virtual_time_once_then_are_dropped() -> None:
    clock = VirtualClock()

    async def main() -> int:
        note_sent(20)  # nobody will ever read these
        loop = asyncio.get_running_loop()
        await asyncio.sleep(1.0)
        return loop.bytes_in_flight  # type: ignore[attr-defined]

    started = time.perf_counter()
    assert clock.run(main()) == 0
    assert clock.now() == pytest.approx(1.0)
    assert FLIGHT_TIMEOUT_S <= time.perf_counter() - started < FLIGHT_TIMEOUT_S + 5.0


def test_a_tcp_round_trip_on_the_loopback_costs_no_virtual_time() -> None:
    clock = VirtualClock()

    async def main() -> float:
        async def echo(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            writer.write(await reader.readline())
            await writer.drain()
            writer.close()

        server = await asyncio.start_server(echo, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        async with server:
            t0 = clock.now()
            async with asyncio.timeout(1.0):
                reader, writer = await asyncio.open_connection("127.0.0.1", port)
                writer.write(b"ping\n")
                assert await reader.readline() == b"ping\n"
                writer.close()
                await writer.wait_closed()
            return clock.now() - t0

    assert clock.run(main()) < 0.01


def test_virtual_time_waits_for_a_thread_instead_of_timing_it_out() -> None:
    clock = VirtualClock()

    async def main() -> float:
        t0 = clock.now()
        async with asyncio.timeout(1.0):  # 0.2 s of real work in a thread: no virtual timeout
            await asyncio.gather(asyncio.to_thread(time.sleep, 0.2), asyncio.sleep(0.5))
        return clock.now() - t0

    assert clock.run(main()) == pytest.approx(0.5, abs=1e-6)  # the sleep's timer, not the thread's real time
